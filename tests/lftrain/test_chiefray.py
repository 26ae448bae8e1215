"""The chief-ray grid (lftrain.data.chiefray) and the windows of the sensor that training draws
(lftrain.data.synthetic / lftrain.data.dataset with ``window``; issue 22)."""

import dataclasses

import numpy as np
import pytest
import torch

from lfsim.camera.grids import VoxelGrid
from lfsim.common.settings import ConfigError
from lfsim.renderers.analytic import render_image
from lftrain.data.chiefray import chief_ray_scale, chief_ray_to_world, to_chief_ray
from lftrain.data.dataset import ShardDataset
from lftrain.data.decode import SubimageGrid, decoder_for, volume_crop
from lftrain.data.samples import augment_camera
from lftrain.data.synthetic import FieldStream, mirrored, mirrored_window
from lftrain.data.targets import TargetSettings
from lftrain.evaluate.metrics import quality
from lftrain.lfdnn.settings import FitConfig

GAUSS = TargetSettings("gaussian", 0.75)
CHIEF = TargetSettings("gaussian", 0.75, "chief-ray")


def _lens_centroid(cam, cfg, xyz):
    """The light-weighted centroid (x, y) in mm of one particle's light summed over all views,
    on the lens grid of the volume (object-oriented views: column j at voxel centre x_j)."""
    grid = SubimageGrid.from_camera(cam)
    dec = decoder_for(grid, volume_crop(cfg, grid.lenses), "all", "object", "bilinear")
    img, _ = render_image(cam, np.array([[*xyz, 0.01, 1.0]]), threads=1)
    light = dec(img.astype(np.float32)).sum(0)  # (ny, nx): the blur disc, over the lenses
    vox = VoxelGrid.from_config(cfg)
    xc, yc = vox.centres(0), vox.centres(1)
    w = light / light.sum()
    return float((w.sum(0) * xc).sum()), float((w.sum(1) * yc).sum())


@pytest.mark.parametrize("xyz", [(6.0, -4.0, 3.0), (-6.5, 2.5, -3.2), (-4.0, 6.0, 2.0)])
def test_a_particle_lights_the_lenses_round_its_chief_ray(paper_cfg, paper_cam, xyz):
    """Eq. (1): the blur disc over the lenses is centred at (x, y) s_o / (s_o + z), not at (x, y).
    Off the axis at z = +-3 mm the two differ by 0.6-0.9 lens; the disc's centroid on the lens
    grid is found to better than 0.1 lens (a disc 2-4 lenses across, sampled at every lens)."""
    pitch = paper_cam.mla_pitch / abs(paper_cam.magnification)  # one lens in object mm
    got = np.array(_lens_centroid(paper_cam, paper_cfg, xyz))
    chief = to_chief_ray(np.array([xyz]), paper_cam.object_distance)[0, :2]
    world = np.array(xyz[:2])
    assert np.abs(got - chief).max() < 0.1 * pitch, (got, chief)
    assert np.abs(world - chief).max() > 0.5 * pitch  # the test tells the two apart


def test_the_scale_and_the_mapping():
    s_o = 200.0
    assert chief_ray_scale(0.0, s_o) == 1.0
    assert chief_ray_scale(3.5, s_o) == pytest.approx(200 / 203.5)
    p = np.array([[7.0, -7.0, 3.5, 0.01, 2.0], [1.0, 2.0, -3.5, 0.01, 1.0]])
    q = to_chief_ray(p, s_o)
    assert q[0, :2] == pytest.approx([7 * 200 / 203.5, -7 * 200 / 203.5])
    assert q[1, :2] == pytest.approx([200 / 196.5, 400 / 196.5])
    assert np.array_equal(q[:, 2:], p[:, 2:]) and p[0, 0] == 7.0  # a copy; z, d, I unchanged


def test_resampling_into_the_world_inverts_the_mapping(paper_cfg, paper_cam):
    """Particles voxelised in the chief-ray grid and resampled give the world's volume: Q 0.997
    (cubic) against the world's truth where leaving them in the chief-ray grid gives 0.89 (the
    field edge is 1.2 voxels off at z = +-3.5 mm). The bound 0.99 leaves room for the cubic
    kernel's O(h^3) error on sigma-0.75 blobs; linear interpolation widens them (0.991 here)."""
    vox = VoxelGrid.from_config(paper_cfg)
    rng = np.random.default_rng(1)
    n = 300
    pos = (rng.random((n, 3)) - 0.5) * np.array(paper_cfg.volume.size_mm) * 0.96
    P = np.column_stack([pos, np.full(n, 0.01), np.ones(n)])
    world = GAUSS.voxelize(P, vox).volume
    chief = GAUSS.voxelize(to_chief_ray(P, paper_cam.object_distance), vox).volume
    cubic = chief_ray_to_world(chief, vox, paper_cam.object_distance)
    linear = chief_ray_to_world(chief, vox, paper_cam.object_distance, order=1)
    assert quality(cubic, world) > 0.99
    assert quality(chief, world) < 0.92
    assert quality(linear, world) < quality(cubic, world)
    assert cubic.min() >= 0 and cubic.dtype == np.float32
    with pytest.raises(ValueError, match="voxel grid"):
        chief_ray_to_world(chief[:, :10], vox, paper_cam.object_distance)


# --------------------------------------------------------------------------------------------
# windows


@pytest.fixture(scope="module")
def paper_windows(paper_cfg):
    return FieldStream(paper_cfg, 8, seed=5, noise_mu=None, window=25, target=CHIEF, fixed=True)


def test_a_window_is_the_whole_fields_render_cut(paper_windows):
    """Only the particles that can light the window are rendered, yet its views are the whole
    field's, bit for bit, and its target the whole field's target cut (to float rounding of the
    normalisation)."""
    ds = paper_windows
    r = 3
    c, table = ds.field(r)
    j0, i0 = ds.window_at(r)
    img, _ = render_image(ds.camera, table, threads=1)
    raw = (img / img.max()).astype(np.float32)
    item = ds[r]
    assert item["window"] == (j0, i0)
    assert item["particles"] < len(table) / 5  # a 25^2 window of 141^2 lenses
    whole_views = ds.decoder()(raw)[:, i0 : i0 + 25, j0 : j0 + 25]
    # the window's raw is normalised to its own particles' brightest pixel
    got = item["views"].numpy() * item["raw_scale"] / img.max()
    np.testing.assert_allclose(got, whole_views, rtol=1e-5, atol=1e-7)
    whole = CHIEF.voxelize(to_chief_ray(table, ds.camera.object_distance), ds.voxels).volume
    cut = whole[:, i0 : i0 + 25, j0 : j0 + 25]
    t = item["target"].numpy()
    np.testing.assert_allclose(t / t.max(), cut / cut.max(), atol=1e-5)


def test_windows_are_drawn_anywhere_and_mirror_with_the_field(paper_cfg):
    ds = FieldStream(paper_cfg, 64, seed=2, noise_mu=None, window=25, symmetries=8)
    starts = np.array([ds.window_at(r) for r in range(64)])
    assert starts.min() == 0 or starts.min() < 10
    assert starts.max() > 100 and starts.max() <= 141 - 25
    r = 1
    _, table = ds.field(r)
    img, _ = render_image(ds.camera, ds.reaching(table, *ds.window_at(r)), threads=1)
    raw = (img / img.max()).astype(np.float32)
    whole = ds.decoder()
    for k in range(8):
        item = ds[8 * r + k]
        j0, i0 = item["window"]
        assert (j0, i0) == mirrored_window(ds.window_at(r), k, ds.voxels.counts, 25)
        m, _ = mirrored(raw, table, k)
        np.testing.assert_allclose(
            item["views"].numpy(), whole(m)[:, i0 : i0 + 25, j0 : j0 + 25], rtol=1e-5, atol=1e-7
        )


def test_shard_windows_cut_the_whole_item(tiny_shards):
    whole = ShardDataset(tiny_shards, split="val", noise_mu=None, target=GAUSS)
    win = ShardDataset(tiny_shards, split="val", noise_mu=None, target=GAUSS, window=3)
    for i in range(len(whole)):
        a, b = whole[(0, i)], win[(0, i)]
        j0, i0 = b["window"]
        assert b["views"].shape[1:] == (3, 3) and b["target"].shape[1:] == (3, 3)
        assert torch.equal(b["views"], a["views"][:, i0 : i0 + 3, j0 : j0 + 3])
        assert win[(5, i)]["window"] == b["window"]  # validation windows are fixed
    train = ShardDataset(tiny_shards, split="train", noise_mu=None, target=GAUSS, window=3)
    moved = [train[(0, i)]["window"] != train[(1, i)]["window"] for i in range(len(train))]
    assert any(moved)  # training windows are drawn anew every epoch


@pytest.mark.parametrize("window", [2, 7])
def test_a_window_that_does_not_fit_is_refused_naming_the_field(tiny_cfg, window):
    with pytest.raises(ConfigError, match="data.window"):
        FieldStream(tiny_cfg, 4, window=window)


def test_fit_settings_check_the_new_fields():
    with pytest.raises(ConfigError, match="data.window"):
        FitConfig(window=24)
    with pytest.raises(ConfigError, match="train.augment_mu_max"):
        FitConfig(augment_mu_max=0.001)
    with pytest.raises(ConfigError, match="train.augment_camera"):
        FitConfig(augment_camera=1.5)
    with pytest.raises(ValueError, match="frame"):
        FitConfig(frame="mla")
    assert FitConfig(frame="chief-ray", spread="gaussian", sigma_vox=0.75).target == CHIEF


def test_the_physical_cameras_noise(tiny_cfg):
    raw = np.zeros((201, 201), np.float32)
    raw[90:110, 90:110] = np.linspace(0, 1, 400, dtype=np.float32).reshape(20, 20)
    fp = (np.arange(80, 120)[:, None], np.arange(80, 120)[None, :])
    a, peak = augment_camera(raw, fp, np.random.default_rng(3))
    b, _ = augment_camera(raw, fp, np.random.default_rng(3))
    assert np.array_equal(a, b) and 200 <= peak <= 20000
    assert a[fp].max() == pytest.approx(1.0) and a.min() >= 0
    assert not np.array_equal(a, raw) and np.array_equal(a[:80], raw[:80])  # the footprint only
    # shot noise: the relative spread of a bright pixel is about 1/sqrt(peak_e)
    draws = np.array([augment_camera(raw, fp, np.random.default_rng(s))[0][109, 109] for s in range(40)])
    assert draws.std() > 0


def test_reconstruct_resamples_a_chief_ray_network(tiny_cfg):
    """A network trained in the chief-ray grid gives the world's volume: reconstruct applies
    chief_ray_to_world to its output (and frame="mla" keeps the network's own)."""
    from lftrain.lfdnn.model import LFDNN
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor
    from lftrain.lfdnn.run import ModelRecord, RunRecord
    from lftrain.lfdnn.settings import FitConfig as FC

    ds = FieldStream(tiny_cfg, 2, noise_mu=None, target=CHIEF)
    item = ds[0]
    torch.manual_seed(0)
    net = LFDNN(item["views"].shape[0], item["target"].shape[0], FC(preset="tiny").spec())
    rec = RunRecord.for_training(ds.provenance(), FC(preset="tiny", frame="chief-ray",
                                 spread="gaussian", sigma_vox=0.75), net.config())  # fmt: skip
    assert isinstance(rec.model, ModelRecord) and rec.target.frame == "chief-ray"
    ck = {"run": rec, "model": net.state_dict()}
    _, table = ds.field(0)
    raw, _ = ds.raw(table)
    own = LFDNNReconstructor(ck, frame="mla")(raw).volume
    world = LFDNNReconstructor(ck)(raw).volume
    expect = chief_ray_to_world(own, ds.voxels, ds.camera.object_distance)
    np.testing.assert_allclose(world, expect, atol=1e-6)
    plain = LFDNNReconstructor({**ck, "run": dataclasses.replace(rec, target=GAUSS)})(raw).volume
    np.testing.assert_array_equal(plain, own)  # a world-grid network is not resampled
