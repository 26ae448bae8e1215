"""``lftrain reconstruct`` / ``decode`` of a camera with a misaligned MLA (issue 13): the frame
option, a shard of the run's camera with a rotated and shifted MLA, and calibrations of another
camera refused."""

import json

import h5py
import numpy as np
import pytest

from lfsim.camera.grids import VoxelGrid
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.cli import main as lfsim_main
from lftrain.cli import main
from lftrain.data.decode import MlaFrame, SubimageGrid
from lftrain.lfdnn.reconstruct import volume_to_world
from tests.helpers import CONFIGS, run_cli
from tests.lftrain.test_images import tiny_model  # noqa: F401 - the fixture `model` uses it

MISALIGNED = CONFIGS / "tiny-misaligned.toml"
TINY = CONFIGS / "tiny.toml"


def cli(*argv):
    return run_cli(main, [str(a) for a in argv])


@pytest.fixture(scope="module")
def model(request):
    """An untrained tiny-camera checkpoint with its run record (test_images.tiny_model)."""
    return request.getfixturevalue("tiny_model")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("mis")
    for name, cfg in (("aligned", TINY), ("misaligned", MISALIGNED)):
        args = ["render", "--config", cfg, "--count", "1", "--renderer", "analytic"]
        assert run_cli(lfsim_main, [str(a) for a in [*args, "--out", out / name, "--quiet"]]) == 0
    return out


def test_a_misaligned_shard_is_reconstructed_with_its_own_grid_in_either_frame(
    shards, model, tmp_path
):
    shard = shards / "misaligned" / "shard-00000.h5"
    cam = Camera.from_config(load_config(MISALIGNED))
    want = MlaFrame.from_camera(cam)
    vols = {}
    for frame in ("world", "mla"):
        out = tmp_path / f"{frame}.h5"
        assert cli("reconstruct", "--run", model, "--input", shard, "--sample", 0,
                   "--frame", frame, "--out", out) == 0  # fmt: skip
        with h5py.File(out, "r") as f:
            assert f.attrs["frame"] == frame
            assert f.attrs["mla_rotation_deg"] == pytest.approx(want.rotation_deg, abs=1e-12)
            np.testing.assert_allclose(f.attrs["mla_offset_mm"], want.offset_mm, atol=1e-12)
            vols[frame] = f["volume"][...]
    # the world volume is the MLA-frame one turned by 0.7 deg and shifted into the world
    assert not np.array_equal(vols["world"], vols["mla"])
    want_world = volume_to_world(vols["mla"], want, VoxelGrid.from_config(load_config(MISALIGNED)))
    np.testing.assert_allclose(vols["world"], want_world, rtol=1e-5, atol=1e-6)


def test_an_aligned_shard_gives_the_same_volume_in_both_frames(shards, model, tmp_path):
    shard = shards / "aligned" / "shard-00000.h5"
    got = []
    for frame in ("world", "mla"):
        out = tmp_path / f"{frame}.h5"
        assert cli("reconstruct", "--run", model, "--input", shard, "--sample", 0,
                   "--frame", frame, "--out", out) == 0  # fmt: skip
        with h5py.File(out, "r") as f:
            got.append(f["volume"][...])
    np.testing.assert_array_equal(got[0], got[1])


def test_a_calibration_of_another_camera_is_refused_naming_the_field(
    shards, model, tmp_path, capsys
):
    # a calibration file of a camera with two lenses more along x: decode and reconstruct refuse
    cam = Camera.from_config(load_config(TINY))
    g = SubimageGrid.from_camera(cam)
    cal = {
        "format": "lftrain-calibration",
        "version": 1,
        "pixels": list(g.pixels),
        "lenses": [g.lenses[0] - 2, g.lenses[1]],
        "pitch_px": list(g.pitch_px),
        "centre_px": list(g.centre_px),
        "subimage_diameter_px": g.diameter_px,
        "views_per_axis": g.views_per_axis,
    }
    path = tmp_path / "other.json"
    path.write_text(json.dumps(cal))
    shard = shards / "aligned" / "shard-00000.h5"
    capsys.readouterr()
    out = tmp_path / "v.h5"
    assert cli("decode", "--input", shard, "--sample", 0, "--calibration", path,
               "--out", out) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "other.json" in err and "lenses" in err and not out.exists()
    assert cli("reconstruct", "--run", model, "--input", shard, "--sample", 0,
               "--calibration", path, "--out", out) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "other.json" in err and "lenses" in err and not out.exists()
