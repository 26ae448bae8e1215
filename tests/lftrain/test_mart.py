"""The weight matrix (paper Eq. 2) against the analytic tracer, and MART / PR-MART."""

import numpy as np
import pytest
import torch

from lfsim.camera.grids import VoxelGrid
from lfsim.renderers.analytic import render_image
from lftrain.methods.mart import MartOperator, MartSettings, reprojection_residual
from lftrain.methods.weights import build_weights, load_weights, pixel_views


@pytest.fixture(scope="module")
def W(tiny_cfg):
    return build_weights(tiny_cfg)


@pytest.fixture(scope="module")
def op(W):
    return MartOperator(W)


def _source(cfg, grid, iz, iy, ix, intensity=1.0):
    return [grid.centres(0)[ix], grid.centres(1)[iy], grid.centres(2)[iz],
            cfg.particles.diameter_um * 1e-3, intensity]  # fmt: skip


def test_columns_are_the_tracers_images_of_voxel_centre_particles(W, tiny_cfg, tiny_cam):
    grid = VoxelGrid.from_config(tiny_cfg)
    rng = np.random.default_rng(0)
    E = np.zeros(grid.shape, np.float32)
    table = []
    for _ in range(6):  # a sparse volume: W E is the image of particles at the voxel centres
        iz, iy, ix = (int(rng.integers(0, n)) for n in grid.shape)
        E[iz, iy, ix] += 0.5 + rng.random()
        table.append(_source(tiny_cfg, grid, iz, iy, ix, float(E[iz, iy, ix])))
    table = np.array(table)
    table = table[np.unique(table[:, :3], axis=0, return_index=True)[1]]
    img, _ = render_image(tiny_cam, table)
    # float32 storage: relative error ~1e-7 per entry
    assert np.abs(W.project(E) - img).sum() / img.sum() < 1e-6


def test_flux_is_conserved_and_rows_are_grouped_by_view(W, tiny_cam):
    colsum = np.asarray(W.csr().sum(axis=0)).ravel()
    # every tiny voxel images wholly onto the sensor (no vignetting): each column sums to 1
    assert np.allclose(colsum, 1.0, atol=1e-5)
    views = pixel_views(tiny_cam).reshape(-1)[W.pixel]
    assert np.all(np.diff(views) >= 0)
    for b in range(W.block_ptr.size - 1):
        assert np.all(views[W.block_ptr[b] : W.block_ptr[b + 1]] == b)
    assert W.indices.dtype == np.int32 and W.data.dtype == np.float32
    assert W.stats()["nnz"] == W.indptr[-1] == W.nnz


def test_the_central_view_is_the_sub_image_centre(tiny_cam):
    from lftrain.data.decode import SubimageGrid

    views = pixel_views(tiny_cam)
    g = SubimageGrid.from_camera(tiny_cam)
    half = int(np.ceil(max(g.pitch_px) / 2))
    cx = np.rint(g.centres_px(0)).astype(int)
    cy = np.rint(g.centres_px(1)).astype(int)
    assert np.all(views[np.ix_(cy, cx)] == half * (2 * half + 1) + half)


def test_build_does_not_depend_on_chunk_or_threads(W, tiny_cfg):
    other = build_weights(tiny_cfg, chunk=97, threads=1)
    for name in ("pixel", "block_ptr", "indptr", "indices", "data"):
        assert np.array_equal(getattr(other, name), getattr(W, name)), name


def test_box_basis_spreads_the_same_flux_wider(W, tiny_cfg):
    box = build_weights(tiny_cfg, basis="box")
    assert np.allclose(np.asarray(box.csr().sum(axis=0)).ravel(), 1.0, atol=1e-5)
    assert box.nnz > 2 * W.nnz
    with pytest.raises(ValueError, match="basis"):
        build_weights(tiny_cfg, basis="sphere")


def test_save_and_load_round_trip(W, tmp_path):
    W.save(tmp_path / "w.npz")
    back = load_weights(tmp_path / "w.npz")
    assert back.grid_shape == W.grid_shape and back.sensor == W.sensor
    assert back.build_seconds == W.build_seconds and back.loaded_from == str(tmp_path / "w.npz")
    assert np.array_equal(back.data, W.data) and np.array_equal(back.indices, W.indices)
    (tmp_path / "bad.npz").write_bytes(b"not a matrix")
    with pytest.raises(ValueError, match="bad.npz"):
        load_weights(tmp_path / "bad.npz")


def test_projection_and_backprojection_are_adjoint(op, W):
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.random(W.n_voxels, dtype=np.float32))
    y = torch.from_numpy(rng.random(W.pixel.size, dtype=np.float32))
    lhs = float((op.project(x).double() * y.double()).sum())
    rhs = float((x.double() * op.backproject(y).double()).sum())
    assert abs(lhs - rhs) < 1e-5 * abs(lhs)


@pytest.mark.parametrize("voxel", [(10, 1, 3), (60, 3, 1)])
def test_pr_mart_reconstructs_a_single_point_at_its_voxel(op, W, tiny_cfg, voxel):
    grid = VoxelGrid.from_config(tiny_cfg)
    E = np.zeros(grid.shape, np.float32)
    E[voxel] = 1.0
    img = W.project(E)
    r = op.reconstruct(img / img.max(), MartSettings(iterations=10, pre_recognition=True),
                       track_residual=True)  # fmt: skip
    assert np.unravel_index(np.argmax(r.volume), grid.shape) == voxel
    assert r.kept_voxels < W.n_voxels // 10  # the pre-recognition removed most of the volume
    # the forward projection approaches the image as the iterations grow
    assert r.residual[-1] < r.residual[0] and r.residual[-1] < 0.05


def test_mart_forward_projection_approaches_the_image(op, W, tiny_cfg):
    grid = VoxelGrid.from_config(tiny_cfg)
    E = np.zeros(grid.shape, np.float32)
    E[60, 3, 1] = 1.0
    E[12, 1, 2] = 0.7
    img = W.project(E)
    r = op.reconstruct(img / img.max(), MartSettings(iterations=8), track_residual=True)
    assert r.residual[-1] < r.residual[0]
    assert r.residual[-1] < 0.5  # from 1.0 for the empty volume
    top2 = set(map(tuple, np.argwhere(r.volume >= np.sort(r.volume.ravel())[-2])))
    assert (60, 3, 1) in top2


def test_uniform_start_matches_the_image_flux(op, W, tiny_cfg, tiny_cam):
    from lfsim.fields.particles import generate_particles

    img, _ = render_image(tiny_cam, generate_particles(tiny_cfg, 0.6, 2))
    img /= img.max()
    r = op.reconstruct(img, MartSettings(iterations=0))
    assert np.allclose(r.volume, r.volume.flat[0])
    # the flux on the pixels W reaches (a particle off a voxel centre may light a few others)
    assert W.project(r.volume).sum() == pytest.approx(W.rows_of(img).sum(), rel=1e-4)
    r2 = op.reconstruct(img, MartSettings(iterations=0, init="mlos"))
    assert W.project(r2.volume).sum() == pytest.approx(W.rows_of(img).sum(), rel=1e-4)
    assert r2.volume.std() > 0


def test_empty_and_bad_images(op, W):
    r = op.reconstruct(np.zeros(W.sensor), MartSettings())
    assert not r.volume.any()
    bad = np.zeros(W.sensor)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        op.reconstruct(bad)
    with pytest.raises(ValueError, match="image is"):
        op.reconstruct(np.zeros((3, 3)))


@pytest.mark.parametrize(
    "kw, field",
    [({"iterations": -1}, "iterations"), ({"relax": 0}, "relax"), ({"floor": 1.5}, "floor"),
     ({"init": "zeros"}, "init"), ({"pr_dilate_px": -2}, "pr_dilate_px")],
)  # fmt: skip
def test_settings_are_checked(kw, field):
    with pytest.raises(ValueError, match=field):
        MartSettings(**kw)


def test_reprojection_residual(W, tiny_cfg):
    grid = VoxelGrid.from_config(tiny_cfg)
    E = np.zeros(grid.shape, np.float32)
    E[30, 2, 2] = 1.0
    img = W.project(E)
    assert reprojection_residual(W, 3.0 * E, img) < 1e-6  # the scale is fitted
    assert reprojection_residual(W, np.zeros_like(E), img) == 1.0
    shifted = np.roll(E, 1, axis=2)
    assert reprojection_residual(W, shifted, img) > 0.5


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(W, op, tiny_cfg):  # pragma: no cover - needs a GPU
    grid = VoxelGrid.from_config(tiny_cfg)
    E = np.zeros(grid.shape, np.float32)
    E[60, 3, 1] = 1.0
    img = W.project(E)
    a = op.reconstruct(img, MartSettings(pre_recognition=True)).volume
    b = MartOperator(W, "cuda").reconstruct(img, MartSettings(pre_recognition=True)).volume
    assert np.abs(a - b).max() < 1e-4 * a.max()


def test_the_dark_level_sits_above_the_noise_and_is_zero_without_it(tiny_cfg, tiny_cam):
    from lfsim.data.noise import gaussian_noise
    from lfsim.fields.particles import generate_particles

    img, _ = render_image(tiny_cam, generate_particles(tiny_cfg, 0.6, 2))
    img = (img / img.max()).astype(np.float32)
    assert MartOperator.dark_level(img) == 0.0
    noisy = gaussian_noise(img, 0.02, np.random.default_rng(0))
    level = MartOperator.dark_level(noisy)
    assert 0.06 < level < 0.12  # ~4 mu: the background is N(mu, mu^2)
    background = noisy[img == 0]
    assert (background > level).mean() < 0.005
    assert MartOperator.dark_level(img, 0.1) == pytest.approx(0.1)


def test_supersampled_matrix_returns_volumes_on_the_config_grid(tiny_cfg):
    grid = VoxelGrid.from_config(tiny_cfg)
    W2 = build_weights(tiny_cfg, supersample=2)
    assert W2.grid_shape == tuple(2 * n for n in grid.shape) and W2.coarse_shape == grid.shape
    assert np.allclose(np.asarray(W2.csr().sum(axis=0)).ravel(), 1.0, atol=1e-5)
    fine = np.zeros(W2.grid_shape, np.float32)
    fine[2 * 50 + 1, 2 * 3, 2 * 1 + 1] = 1.0  # in coarse voxel (50, 3, 1)
    img = W2.project(fine)
    r = MartOperator(W2).reconstruct(
        img / img.max(), MartSettings(iterations=10, pre_recognition=True)
    )
    assert r.volume.shape == grid.shape
    assert np.unravel_index(np.argmax(r.volume), grid.shape) == (50, 3, 1)
    assert W2.coarsen(fine).sum() == 1.0
    with pytest.raises(ValueError, match="supersample"):
        build_weights(tiny_cfg, supersample=0)
