"""Issue 13 item 5, end to end: a small camera whose MLA is rotated (1 deg) and shifted
(40, -30) um, reconstructed by the shipped model of the aligned camera (models/small) from the
misaligned camera's grid, and turned into the world's frame; scored against the truth of the
same particles beside the aligned camera's figures (benchmarks.misaligned, where each row and
frame is defined; docs/decode.md has the 6-field measurement)."""

import math

import h5py
import numpy as np
import pytest

from benchmarks.misaligned import measure
from lfsim.camera.grids import VoxelGrid
from lfsim.camera.load import load_config
from lftrain.data.decode import MlaFrame
from lftrain.data.targets import voxelize
from lftrain.evaluate.positions import true_positions
from lftrain.lfdnn.checkpoint import load_run_checkpoint
from lftrain.lfdnn.reconstruct import (
    LFDNNReconstructor,
    Reconstruction,
    positions_to_world,
    volume_to_world,
    write_volume,
)
from tests.helpers import CONFIGS, ROOT


def _check(res):
    rows = res["rows"]
    al, world, pos = rows["aligned"], rows["world"], rows["world positions"]
    mla, raw_mla, old = rows["mla vs mla truth"], rows["mla, no conversion"], rows["aligned grid"]
    # the network in the MLA's frame is as good as on the aligned camera: measured 0.833 vs
    # 0.846 (6 fields) and 0.815 vs 0.826 (these 2); 0.05 is the field-to-field spread of Q
    assert mla["q"] >= al["q"] - 0.05
    # the world-frame volume: Q is the network's times what the resampling leaves (the truth
    # resampled keeps 0.914-0.917): measured 0.770 vs 0.776 (6 fields), 0.752 vs 0.755 (2)
    assert world["q"] >= al["q"] * rows["truth resampled"]["q"] - 0.05
    # positions in the world's frame (MLA-frame detections converted exactly): recall and
    # lateral RMS within 0.1 of the aligned camera's (measured: 0.78 vs 0.81 and 0.19 vs 0.17
    # voxel over 6 fields), no lateral bias beyond 0.1 voxel (10 um)
    assert pos["recall_2vox"] >= al["recall_2vox"] - 0.1
    assert pos["lateral_rms_vox"] <= al["lateral_rms_vox"] + 0.1
    assert abs(pos["bias_x_vox"]) <= 0.1 and abs(pos["bias_y_vox"]) <= 0.1
    # the control: the MLA-frame volume read as if it were the world's is off by -p0(z), the
    # centre lens's chief-ray point, = offset (s_o + z) / s_i = (+0.40, -0.30) voxel here (the
    # signs derived in docs/conventions.md, "Misaligned MLA")
    s = res["settings"]
    want = [v * 1e-3 / 0.1 for v in s["offset_um"]]  # (s_o + z)/s_i = 1 +- 1.8 %, voxel 0.1 mm
    assert raw_mla["bias_x_vox"] == pytest.approx(want[0], abs=0.1)
    assert raw_mla["bias_y_vox"] == pytest.approx(want[1], abs=0.1)
    assert math.hypot(raw_mla["bias_x_vox"], raw_mla["bias_y_vox"]) > 0.3
    # the control: the aligned camera's grid on the misaligned image (the decoder before issue
    # 13) reads the wrong pixels: Q collapses (measured 0.18-0.19)
    assert old["q"] < 0.5 and old["q"] < al["q"] - 0.3


def test_misaligned_camera_reconstructs_in_the_world_frame():
    """The true grid (SubimageGrid.from_camera of the misaligned camera), 2 fields at 0.2 ppm
    (~6 s of CPU)."""
    res = measure(fields=2, grid="true")
    assert res["grid"]["centre_error_max_px"] < 1e-9
    _check(res)


@pytest.mark.slow
def test_misaligned_camera_calibrated_from_its_white_image():
    """The whole chain: the exact white image of the misaligned camera calibrated
    (lftrain.data.calibrate.calibrate_white from the aligned config's nominal grid), then as above."""
    res = measure(fields=2, grid="calibrated")
    assert abs(res["grid"]["rotation_deg"] - 1.0) < 1e-3
    assert res["grid"]["centre_error_max_in_crop_px"] < 0.05  # issue 13's calibration target
    _check(res)


def test_volume_and_positions_to_world_put_a_particle_where_it_is():
    """A particle voxelised in the MLA's frame and turned back by volume_to_world peaks at its
    world voxel; positions_to_world maps its MLA-frame position onto its world one exactly."""
    vox = VoxelGrid.from_config(load_config(CONFIGS / "small.toml"))
    frame = MlaFrame(3.0, (0.08, -0.05), 200.0, 200.0)
    table = np.array([[0.9, -0.7, 1.23, 0.01, 1.0], [-0.3, 0.4, -2.0, 0.01, 1.0]])
    mla = frame.particles_to_mla(table)
    want = true_positions(table, vox.size, vox.voxel)
    got = positions_to_world(true_positions(mla, vox.size, vox.voxel), frame, vox)
    np.testing.assert_allclose(got, want, atol=1e-9)
    v = voxelize(mla[:1], vox, spread="gaussian", sigma_vox=0.75).volume
    w = volume_to_world(v, frame, vox)
    peak = np.unravel_index(np.argmax(w), w.shape)
    np.testing.assert_array_equal(peak, np.rint(want[0]).astype(int))
    # the MLA-frame volume's peak is elsewhere: the frame moves this particle by ~1.6 voxels
    assert np.abs(np.array(np.unravel_index(np.argmax(v), v.shape)) - peak).max() >= 1
    assert volume_to_world(v, MlaFrame(0.0, (0.0, 0.0), 200.0, 200.0), vox) is v


def test_reconstructor_frame_is_validated_and_written(tmp_path):

    ck = load_run_checkpoint(ROOT / "models" / "small")
    with pytest.raises(ValueError, match="frame must be one of world, mla"):
        LFDNNReconstructor(ck, device="cpu", frame="sensor")
    net = LFDNNReconstructor(ck, device="cpu")
    assert net.mla_frame.is_identity and net.frame == "world"
    vol = np.zeros(net.shape, dtype=np.float32)

    rec = Reconstruction(
        vol, net.origin, net.spacing, 0.0, "mla", MlaFrame(1.0, (0.04, -0.03), 200.0, 200.0)
    )
    write_volume(tmp_path / "v.h5", rec, {"input": "test"})
    with h5py.File(tmp_path / "v.h5") as f:
        assert f.attrs["frame"] == "mla" and f.attrs["mla_rotation_deg"] == 1.0
        np.testing.assert_allclose(f.attrs["mla_offset_mm"], [0.04, -0.03])
