"""lftrain.data.targets: particle table -> voxel volume."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfsim.camera.grids import VoxelGrid, voxel_grid
from lfsim.fields.particles import generate_particles
from lftrain.data.targets import voxelize

H = 0.1  # voxel side (mm) of every config here


@pytest.fixture(scope="module")
def grid(paper_cfg):
    return VoxelGrid.from_config(paper_cfg)


def table(*rows):
    return np.array([[x, y, z, d, i] for x, y, z, d, i in rows], dtype=np.float64)


def voxel_of(grid, x, y, z):
    """The voxel containing a point: floor((x + size/2) / h), the far face in the last voxel."""
    idx = []
    for axis, v in enumerate((x, y, z)):
        n = grid.counts[axis]
        idx.append(min(int(math.floor((v + grid.size[axis] / 2) / grid.voxel)), n - 1))
    ix, iy, iz = idx
    return (iz, iy, ix)


def test_grid_is_the_configs(paper_cfg, grid):
    assert grid.counts == voxel_grid(paper_cfg) == (141, 141, 71)
    assert grid.shape == (71, 141, 141)
    np.testing.assert_allclose(grid.centres(0)[[0, 70, 140]], [-7.0, 0.0, 7.0], atol=1e-12)
    np.testing.assert_allclose(grid.centres(2)[[0, 35, 70]], [-3.5, 0.0, 3.5], atol=1e-12)


@pytest.mark.parametrize("spread", ["trilinear", "box"])
def test_interior_particle_peak_total_and_centroid(grid, spread):
    rng = np.random.default_rng(11)
    for _ in range(20):
        x, y = rng.uniform(-6.9, 6.9, 2)
        z = rng.uniform(-3.4, 3.4)
        t = voxelize(table((x, y, z, 0.01, 0.8)), grid, spread=spread)
        vol = t.volume
        assert vol.dtype == np.float32 and vol.shape == grid.shape and vol.max() == 1.0
        # the peak is the voxel containing the particle (the nearest centre has the largest
        # trilinear weight; a 10 um cube lies mostly in its own voxel)
        assert np.unravel_index(np.argmax(vol), vol.shape) == voxel_of(grid, x, y, z)
        # total intensity: every weight sums to 1
        assert float(vol.astype(np.float64).sum()) * t.scale == pytest.approx(0.8, rel=1e-6)
        if spread == "trilinear":
            # the intensity-weighted centroid of the voxel centres is the particle's position
            iz, iy, ix = np.nonzero(vol)
            w = vol[iz, iy, ix].astype(np.float64)
            c = [(w * grid.centres(a)[i]).sum() / w.sum() for a, i in ((0, ix), (1, iy), (2, iz))]
            np.testing.assert_allclose(c, [x, y, z], atol=1e-6)
            assert np.count_nonzero(vol) <= 8


def test_particle_on_a_voxel_border_splits_evenly(grid):
    """x exactly on the border between voxels 75 and 76 (x = 0.55 mm): the two voxels get the
    same weight, under both models; total kept. (Positions in mm are not exact binary
    fractions of the 0.1 mm voxel: weights are exact to ~1e-12, counted above 1e-9.)"""
    for spread in ("trilinear", "box"):
        x, y, z = 0.55, grid.centres(1)[40], grid.centres(2)[10]  # y and z on voxel centres
        t = voxelize(table((x, y, z, 0.01, 1.0)), grid, spread=spread)
        vol = t.volume
        assert vol[10, 40, 75] == pytest.approx(1.0, abs=1e-9)
        assert vol[10, 40, 76] == pytest.approx(1.0, abs=1e-9)
        assert np.count_nonzero(vol > 1e-9) == 2
        assert float(vol.sum()) * t.scale == pytest.approx(1.0)
    # trilinear on a corner of 8 voxels: 1/8 each
    t = voxelize(table((0.55, 0.55, 0.05, 0.0, 1.0)), grid)
    assert np.count_nonzero(t.volume > 1e-9) == 8 and t.scale == pytest.approx(1 / 8)


def test_box_spread_is_the_cube_overlap(grid):
    """A 10 um particle as a cube of its volume (side 8.06 um) 2 um from a border: the voxel
    across the border gets (4.03 - 2) / 8.06 of its light."""
    side = 0.01 * (math.pi / 6) ** (1 / 3)
    x = 0.55 - 0.002
    t = voxelize(table((x, grid.centres(1)[5], grid.centres(2)[5], 0.01, 1.0)), grid, spread="box")
    frac = (side / 2 - 0.002) / side
    total = float(t.volume.sum()) * t.scale
    assert t.volume[5, 5, 76] * t.scale == pytest.approx(frac, rel=1e-5)
    assert t.volume[5, 5, 75] * t.scale == pytest.approx(1 - frac, rel=1e-5)
    assert total == pytest.approx(1.0)
    # an ideal point goes to its voxel whole
    t = voxelize(table((x, 0.0, 0.0, 0.0, 1.0)), grid, spread="box")
    assert np.count_nonzero(t.volume) == 1


@pytest.mark.parametrize("spread", ["trilinear", "box"])
def test_particles_on_the_volume_faces_and_corners(grid, spread):
    """Faces are closed: a particle on a face or corner belongs to the edge voxel and keeps all
    its intensity (weight beyond the grid folds back); a float32-rounded position 2e-7 mm
    outside still counts; one far outside is dropped and counted."""
    hx, hy, hz = (s / 2 for s in grid.size)
    cases = [
        ((hx, 0.0, 0.0), (35, 70, 140)),
        ((-hx, -hy, -hz), (0, 0, 0)),
        ((hx, hy, hz), (70, 140, 140)),
        ((float(np.float32(hx)), 0.0, float(np.float32(-hz))), (0, 70, 140)),
        ((-hx + 0.01, 0.03, hz - 0.02), (70, 70, 0)),
    ]
    for (x, y, z), peak in cases:
        t = voxelize(table((x, y, z, 0.01, 1.0)), grid, spread=spread)
        assert t.outside == 0
        assert np.unravel_index(np.argmax(t.volume), grid.shape) == peak, (x, y, z)
        assert float(t.volume.astype(np.float64).sum()) * t.scale == pytest.approx(1.0, rel=1e-6)
    t = voxelize(table((hx + 0.05, 0.0, 0.0, 0.01, 1.0), (0.0, 0.0, 0.0, 0.01, 1.0)), grid)
    assert t.outside == 1 and float(t.volume.sum()) * t.scale == pytest.approx(1.0)


def test_empty_and_bad_tables(grid):
    t = voxelize(np.zeros((0, 5)), grid)
    assert t.volume.shape == grid.shape and t.volume.max() == 0 and t.scale == 1.0
    with pytest.raises(ValueError, match="NaN"):
        voxelize(table((np.nan, 0, 0, 0, 1)), grid)
    with pytest.raises(ValueError, match="spread"):
        voxelize(np.zeros((0, 5)), grid, spread="gauss")  # type: ignore[arg-type]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), c=st.sampled_from([0.2, 0.6, 1.0]))
def test_generated_fields_keep_their_total_intensity(tiny_cfg, seed, c):
    """Fields from lfsim.fields.particles (float32-rounded, as in a shard): nothing is lost, the
    volume is linear in the particles, and its max is 1."""
    grid = VoxelGrid.from_config(tiny_cfg)
    p = generate_particles(tiny_cfg, c, seed).astype(np.float32)
    t = voxelize(p, grid)
    assert t.outside == 0
    assert float(t.volume.astype(np.float64).sum()) * t.scale == pytest.approx(
        float(p[:, 4].astype(np.float64).sum()), rel=1e-5
    )
    assert t.volume.max() == 1.0
    parts = [voxelize(p[i : i + 1], grid) for i in range(len(p))]
    acc = sum(q.volume.astype(np.float64) * q.scale for q in parts)
    np.testing.assert_allclose(t.volume * t.scale, acc, rtol=1e-5, atol=1e-7)
