"""``python -m lftrain {decode,calibrate,split}`` and ``python -m lfsim white``."""

import json

import h5py
import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.cli import main as lfsim_main
from lfsim.data.shards import open_shard
from lftrain.cli import main
from lftrain.data.calibrate import load_calibration
from lftrain.data.decode import SubimageGrid, decoder_for, volume_crop
from tests.helpers import CONFIGS, python_m

TINY = str(CONFIGS / "tiny.toml")
PAPER = str(CONFIGS / "paper.toml")


def run(argv, fn=main):
    try:
        return fn([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    for fmt in ("hdf5", "exr"):
        args = ["render", "--config", TINY, "--count", "4", "--samples-per-shard", "2"]
        args += ["--renderer", "analytic", "--format", fmt, "--out", out / fmt, "--quiet"]
        assert run(args, lfsim_main) == 0
    return out


def test_help_lists_the_subcommands():
    res = python_m("lftrain", "--help", check=True)
    for name in ("decode", "calibrate", "split"):
        assert name in res.stdout
    res = python_m("lfsim", "white", "--help", check=True)
    assert "--config" in res.stdout and "--out" in res.stdout


@pytest.mark.parametrize("fmt", ["hdf5", "exr"])
def test_decode_a_shard_sample(tmp_path, tiny_run, fmt, capsys):
    shard = tiny_run / fmt / ("shard-00001.h5" if fmt == "hdf5" else "shard-00001.exr")
    out = tmp_path / "views.h5"
    png = tmp_path / "montage.png"
    assert run(["decode", "--input", shard, "--sample", 3, "--out", out, "--png", png]) == 0
    assert png.stat().st_size > 1000
    cfg = load_config(TINY)
    dec = decoder_for(SubimageGrid.from_camera(Camera.from_config(cfg)), volume_crop(cfg))
    with open_shard(shard) as r:
        want = dec(r.read(3).raw)
    with h5py.File(out) as f:
        assert f["views"].dtype == np.float32 and f["views"].shape == (324, 5, 5)
        np.testing.assert_array_equal(f["views"][()], want)
        np.testing.assert_array_equal(f["uv"][()], dec.uv)
        assert f["uv"].shape == (324, 2)
        uv = f["uv"][()].astype(np.float64)  # half-integers: exact in float32
        np.testing.assert_allclose(f["aperture_mm"][()], -uv * 0.0055 * 250, rtol=1e-12)
        assert f["lens_x"][()].tolist() == list(range(3, 8))
        assert "sample 3" in f.attrs["input"] and f.attrs["orientation"] == "sensor"
    assert "324 views of 5 x 5 lenses" in capsys.readouterr().out


def test_decode_object_orientation_and_aperture_views(tmp_path, tiny_run):
    shard = tiny_run / "hdf5" / "shard-00000.h5"
    out = tmp_path / "v.h5"
    args = ["decode", "--config", TINY, "--input", shard, "--sample", 0, "--out", out]
    assert run([*args, "--orientation", "object", "--views", "aperture"]) == 0
    with h5py.File(out) as f:
        n = f["views"].shape[0]
        assert n == len(f["uv"]) and n < 324
        assert f["lens_x"][()].tolist() == list(range(7, 2, -1))


def test_white_calibrate_and_decode_with_the_calibration(tmp_path, tiny_run):
    white = tmp_path / "white.h5"
    assert run(["white", "--config", TINY, "--out", white], lfsim_main) == 0
    with h5py.File(white) as f:
        assert f["raw"].shape == (201, 201) and f["raw"].dtype == np.float32
        assert f["raw"][()].max() == 1.0 and "config_toml" in f.attrs
    cal = tmp_path / "cal.json"
    assert run(["calibrate", "--input", white, "--config", TINY, "--out", cal]) == 0
    data = json.loads(cal.read_text())
    assert max(data["max_deviation_from_geometry_px"]) <= 0.05
    grid = load_calibration(cal)
    truth = SubimageGrid.from_camera(Camera.from_config(load_config(TINY)))
    assert np.abs(grid.centres_px(0) - truth.centres_px(0)).max() <= 0.05
    out = tmp_path / "v.h5"
    shard = tiny_run / "hdf5" / "shard-00000.h5"
    assert run(["decode", "--input", shard, "--sample", 1, "--calibration", cal, "--out", out]) == 0
    with h5py.File(out) as f:
        assert f.attrs["grid"] == "calibration" and f["views"].shape == (324, 5, 5)
    # the white image itself decodes (its config travels with it)
    out2 = tmp_path / "w.h5"
    assert run(["decode", "--input", white, "--out", out2]) == 0


def test_bad_input_exits_2_and_writes_nothing(tmp_path, tiny_run, capsys):
    shard = tiny_run / "hdf5" / "shard-00000.h5"
    out = tmp_path / "v.h5"
    junk = tmp_path / "junk.txt"
    junk.write_text("hello")
    bad_cal = tmp_path / "cal.json"
    bad_cal.write_text(json.dumps({"format": "lftrain-calibration", "version": 1, "pitch_px": [1]}))
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["raw"] = np.zeros((10, 10, 2), np.float32)
    cases = [
        (["--input", shard], "holds 2 samples"),
        (["--input", shard, "--sample", 9], "no sample 9"),
        (["--input", shard, "--sample", 0, "--config", PAPER], "describes a 3001 x 3001 sensor"),
        (["--input", shard, "--sample", 0, "--calibration", bad_cal], "pitch_px"),
        (["--input", tmp_path / "missing.h5"], "cannot read"),
        (["--input", junk, "--config", TINY], "neither an HDF5"),
        (["--input", plain, "--config", TINY], "2-D"),
        (["--input", plain, "--config", TINY, "--sample", 1], "shards only"),
        (["--input", shard, "--sample", 0, "--config", tmp_path / "none.toml"], "none.toml"),
    ]
    for args, words in cases:
        assert run(["decode", *args, "--out", out]) == 2, args
        err = capsys.readouterr().err
        assert words in err, (args, err)
        assert not out.exists()
    assert run(["decode", "--input", shard, "--sample", 0, "--out", tmp_path]) == 2
    assert "is a folder" in capsys.readouterr().err
    cal = tmp_path / "c.json"
    assert run(["calibrate", "--input", shard, "--sample", 0, "--config", PAPER, "--out", cal]) == 2
    assert "3001" in capsys.readouterr().err and not cal.exists()
    assert (
        run(["white", "--config", tmp_path / "none.toml", "--out", tmp_path / "w.h5"], lfsim_main)
        == 2
    )
    assert not (tmp_path / "w.h5").exists()
    assert list(tmp_path.glob(".*.part")) == []


def test_split_records_the_assignment(tmp_path, tiny_run):
    out = tmp_path / "split.json"
    assert run(["split", "--data", tiny_run / "hdf5", "--out", out]) == 0
    rec = json.loads(out.read_text())
    assert sorted(rec["ids"]["train"] + rec["ids"]["val"] + rec["ids"]["test"]) == [0, 1, 2, 3]
    assert run(["split", "--data", tmp_path / "nope", "--out", tmp_path / "s.json"]) == 2


def test_paper_scale_decode_and_calibrate(tmp_path):
    """The issue's 'done when': both commands on rendered paper-scale images."""
    data = tmp_path / "paper"
    args = ["render", "--config", PAPER, "--count", "1", "--renderer", "analytic"]
    assert run([*args, "--concentration", "0.1", "--out", data, "--quiet"], lfsim_main) == 0
    white = tmp_path / "white.h5"
    assert run(["white", "--config", PAPER, "--out", white], lfsim_main) == 0
    cal = tmp_path / "cal.json"
    assert run(["calibrate", "--input", white, "--config", PAPER, "--out", cal]) == 0
    assert max(json.loads(cal.read_text())["max_deviation_from_geometry_px"]) <= 0.05
    out = tmp_path / "views.h5"
    shard = data / "shard-00000.h5"
    assert run(["decode", "--input", shard, "--calibration", cal, "--out", out]) == 0
    with h5py.File(out) as f:
        assert f["views"].shape == (324, 141, 141) and f["uv"].shape == (324, 2)
        views = f["views"][()]
    with open_shard(shard) as r:
        s = r.read(0)
    # the views hold the light: each of the ~2,000 particles lights ~1 lens in every view
    assert views.max() > 0 and np.count_nonzero(views.max(axis=0)) > 1000
    del s


def test_piv_on_two_volumes_and_its_refusals_load_no_torch(tmp_path):
    """lftrain piv --a --b needs no torch; importing it for the bad-input mapping cost 1.7 s of
    every command's start (issue 26's start-up target: 0.5 s). Checked in a fresh interpreter,
    for a run and for a refusal (exit 2 goes through that mapping too)."""
    import subprocess
    import sys
    import textwrap

    from lftrain.piv.synthetic import synthetic_pair, uniform

    pair = synthetic_pair((16, 32, 32), uniform((1.0, 0.5, 0.2)), seed=3)
    for name, data in (("a.h5", pair.a), ("b.h5", pair.b)):
        with h5py.File(tmp_path / name, "w") as f:
            f["volume"] = data
            f.attrs["origin_mm"] = [0.0, 0.0, 0.0]
            f.attrs["spacing_mm"] = [1.0, 1.0, 1.0]
    script = textwrap.dedent(f"""
        import sys
        from lftrain.cli import main
        ok = main(["piv", "--a", "{tmp_path}/a.h5", "--b", "{tmp_path}/b.h5", "--out",
                   "{tmp_path}/f.h5", "--passes", "1", "--window", "8"])
        bad = main(["piv", "--a", "{tmp_path}/a.h5", "--b", "{tmp_path}/none.h5", "--out",
                    "{tmp_path}/g.h5"])
        print(ok, bad, "torch" in sys.modules)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.stdout.split()[-3:] == ["0", "2", "False"], (r.stdout, r.stderr[-2000:])
