"""The Gaussian particle model of lftrain.data.targets (issue 11, the tomographic-PIV truth)."""

import math

import numpy as np
import pytest

from lfsim.camera.grids import VoxelGrid
from lfsim.common.settings import ConfigError
from lftrain.data.targets import TRUTHS, TargetSettings, voxelize

GRID = VoxelGrid((2.5, 2.5, 7.1), 0.1)  # the small camera's 25 x 25 x 71 voxels


def one(x, y, z, intensity=2.0):
    return np.array([[x, y, z, 0.01, intensity]])


def moments(vol, axis):
    """Mean and variance (voxels) of a volume's profile along axis 0 = iz, 1 = iy, 2 = ix."""
    prof = vol.sum(axis=tuple(a for a in range(3) if a != axis))
    i = np.arange(prof.size)
    m = (prof * i).sum() / prof.sum()
    return m, (prof * (i - m) ** 2).sum() / prof.sum()


@pytest.mark.parametrize("sigma", [0.5, 0.75, 1.0, 1.5])
def test_gaussian_sums_to_the_intensity_and_keeps_the_position(sigma):
    x, y, z = 0.123, -0.317, 1.2345
    t = voxelize(one(x, y, z), GRID, spread="gaussian", sigma_vox=sigma)
    assert t.volume.sum() * t.scale == pytest.approx(2.0, rel=1e-6)
    # continuous voxel coordinates of the particle (voxel i's centre at i)
    want = [(z + 3.55) / 0.1 - 0.5, (y + 1.25) / 0.1 - 0.5, (x + 1.25) / 0.1 - 0.5]
    for axis in range(3):
        m, var = moments(t.volume.astype(np.float64), axis)
        # cell integrals of a Gaussian: the mean is exact and the variance sigma^2 + 1/12
        # (Sheppard's correction) up to aliasing, whose leading (Poisson-summation) term is
        # ~exp(-2 pi^2 sigma^2) / pi: 2.3e-3 voxel at sigma = 0.5, 2e-5 at 0.75
        alias = math.exp(-2 * math.pi**2 * sigma**2)
        assert m == pytest.approx(want[axis], abs=0.5 * alias + 1e-4)
        assert var == pytest.approx(sigma**2 + 1 / 12, abs=alias + 1e-4)


def test_gaussian_is_integrated_over_the_voxel_not_sampled():
    # a particle at a voxel centre: the centre voxel holds erf(1/(2 sqrt(2) sigma)) per axis
    sigma = 0.75
    t = voxelize(one(0.0, 0.0, 0.0, 1.0), GRID, spread="gaussian", sigma_vox=sigma)
    per_axis = math.erf(0.5 / (sigma * math.sqrt(2)))
    assert t.volume.max() * t.scale == pytest.approx(per_axis**3, rel=1e-5)  # float32, tails
    sampled = (1 / (math.sqrt(2 * math.pi) * sigma)) ** 3  # the density at the centre
    assert abs(t.volume.max() * t.scale - sampled) > 0.01


def test_gaussian_at_a_face_folds_onto_the_edge_voxel():
    t = voxelize(one(1.25, -1.25, 3.55), GRID, spread="gaussian", sigma_vox=1.0)
    assert t.volume.sum() * t.scale == pytest.approx(2.0, rel=1e-6)
    assert np.unravel_index(np.argmax(t.volume), t.volume.shape) == (70, 0, 24)


def test_bad_sigma_is_refused():
    with pytest.raises(ValueError, match="sigma_vox"):
        voxelize(one(0, 0, 0), GRID, spread="gaussian", sigma_vox=0.0)
    with pytest.raises(ValueError, match="sigma_vox"):
        voxelize(one(0, 0, 0), GRID, spread="gaussian", sigma_vox=float("nan"))
    with pytest.raises(ConfigError, match="fit.toml: target.sigma_vox: must be > 0"):
        TargetSettings("gaussian", -1.0).validate("fit.toml")
    with pytest.raises(ConfigError, match="applies to spread"):
        TargetSettings("trilinear", 0.75).validate("fit.toml")


def test_settings_voxelize_and_names():
    s = TargetSettings("gaussian", 0.75)
    a = s.voxelize(one(0, 0, 0), GRID).volume
    b = voxelize(one(0, 0, 0), GRID, spread="gaussian", sigma_vox=0.75).volume
    np.testing.assert_array_equal(a, b)
    assert s.name == "gaussian-0.75" and TargetSettings("box").name == "box"
    assert TRUTHS[0] == ("gaussian", 0.75)  # the headline truth of lftrain evaluate
