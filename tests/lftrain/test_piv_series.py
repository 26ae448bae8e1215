"""Series in ``lftrain piv`` (lftrain.piv.series): every pair of a pair shard, or a real camera's
TIFF frames with dark and white; one field per pair, statistics.h5 (mean, rms, Reynolds
stresses, valid counts) recomputed from the fields; a rerun keeps finished pairs, Ctrl-C keeps
the whole ones; bad input exits 2 naming the option, writing nothing."""

import h5py
import numpy as np
import pytest
import tifffile

import lftrain.cli.piv as cli_piv
import lftrain.piv.field as field_mod
from lfsim.common.errors import BadInput
from lftrain.cli import main
from lftrain.piv.field import read_field
from lftrain.piv.series import STATISTICS, statistics_bytes
from tests.helpers import ROOT, run_cli

SMALL_MODEL = ROOT / "models" / "small"


def cli(*argv):
    return run_cli(main, [str(a) for a in argv])


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """3 pairs of the small camera (25 x 25 x 71 voxels), uniform (1, -0.5, 2) voxels a frame."""
    from lfsim.cli import main as lfsim_main

    out = tmp_path_factory.mktemp("pairs")
    argv = ["render", "--config", "small", "--count", "3", "--renderer", "analytic", "--quiet",
            "--flow", "uniform:u_mm_s=50,v_mm_s=-25,w_mm_s=100", "--dt", "0.002",
            "--concentration", "1.0", "--out", str(out)]  # fmt: skip
    assert run_cli(lfsim_main, argv) == 0
    return out


def _names(folder):
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def test_every_pair_of_a_shard_and_the_statistics(shards, tmp_path, capsys):
    out = tmp_path / "fields"
    args = ("piv", "--input", shards, "--method", "truth", "--out", out)
    assert cli(*args, "--format", "netcdf") == 0
    printed = capsys.readouterr().out
    assert "3 pairs: 3 done now" in printed and "statistics: 3 pairs" in printed
    assert _names(out) == [
        "pair-00000.h5", "pair-00000.nc", "pair-00001.h5", "pair-00001.nc", "pair-00002.h5",
        "pair-00002.nc", "statistics.h5", "statistics.nc",
    ]  # fmt: skip
    fields = [read_field(out / f"pair-{i:05d}.h5") for i in range(3)]
    assert [f["attrs"]["pair_id"] for f in fields] == ["0", "1", "2"]
    assert all(len(f["attrs"]["source_sha256"]) == 64 for f in fields)
    # the statistics against numpy over the valid vectors of the three fields
    with h5py.File(out / STATISTICS) as s:
        assert s.attrs["format"] == "lftrain-piv-statistics" and s.attrs["pairs"] == 3
        ok = np.stack([f["flags"] == 0 for f in fields])
        np.testing.assert_array_equal(s["valid_count"][()], ok.sum(0))
        u = np.stack([f["u_vox"] for f in fields]).astype(np.float64)
        w = np.stack([f["w_vox"] for f in fields]).astype(np.float64)
        um = np.where(ok, u, 0).sum(0) / ok.sum(0)
        wm = np.where(ok, w, 0).sum(0) / ok.sum(0)
        np.testing.assert_allclose(s["u_mean_vox"][()], um, rtol=1e-5, atol=1e-6)
        uw = np.where(ok, (u - um) * (w - wm), 0).sum(0) / ok.sum(0)
        np.testing.assert_allclose(s["uw_vox2"][()], uw, rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(s["u_rms_vox"][()] ** 2, s["uu_vox2"][()], rtol=1e-5)
        k = 0.1 / 0.002  # mm per voxel over dt
        np.testing.assert_allclose(s["w_mean_mm_s"][()], s["w_mean_vox"][()] * k, rtol=1e-5)
        np.testing.assert_allclose(s["uw_mm2_s2"][()], s["uw_vox2"][()] * k * k, rtol=1e-5)
        assert abs(float(np.median(s["v_mean_mm_s"][()])) + 25.0) < 2.5  # the flow's v
        np.testing.assert_array_equal(s["x_mm"][()], fields[0]["x_mm"])
    # a rerun keeps every pair and writes the statistics again
    before = {n: (out / n).stat().st_mtime_ns for n in _names(out) if n.startswith("pair")}
    assert cli(*args, "--format", "netcdf") == 0
    assert "0 done now, 3 kept" in capsys.readouterr().out
    assert {n: (out / n).stat().st_mtime_ns for n in before} == before
    # other options: every pair redone
    assert cli(*args, "--window", "16,16,32") == 0
    res = capsys.readouterr()
    assert "3 redone" in res.out and res.err.count("the options changed") == 3


def test_ctrl_c_keeps_the_finished_pairs_and_the_same_command_resumes(
    shards, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "fields"
    real = cli_piv.piv
    calls = []

    def stop_at_the_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(cli_piv, "piv", stop_at_the_second)
    args = ("piv", "--input", shards, "--method", "truth", "--out", out, "--format", "tecplot")
    assert cli(*args) == 130
    assert _names(out) == ["pair-00000.dat", "pair-00000.h5"]  # whole, nothing else
    monkeypatch.setattr(cli_piv, "piv", real)
    capsys.readouterr()
    assert cli(*args) == 0
    assert "2 done now, 1 kept" in capsys.readouterr().out
    assert (out / STATISTICS).is_file() and (out / "statistics.dat").is_file()


def _field(path, u, flags, dt=0.01, x=(0.0, 1.0)):
    with h5py.File(path, "w") as f:
        f["x_mm"], f["y_mm"], f["z_mm"] = np.asarray(x), np.asarray([0.0]), np.asarray([0.0])
        for c in "uvw":
            f[f"{c}_vox"] = np.asarray(u, np.float32).reshape(1, 1, -1)
        f["flags"] = np.asarray(flags, np.uint8).reshape(1, 1, -1)
        f.attrs["dt_s"] = dt
        f.attrs["spacing_mm"] = [0.1, 0.1, 0.1]


def test_statistics_exclude_flagged_vectors_and_refuse_another_grid(tmp_path):
    paths = [tmp_path / f"{i}.h5" for i in range(3)]
    _field(paths[0], [1.0, 5.0], [0, 1])  # the second vector an outlier (replaced)
    _field(paths[1], [2.0, np.nan], [0, 4])
    _field(paths[2], [3.0, 7.0], [0, 0])
    with h5py.File(__import__("io").BytesIO(statistics_bytes(paths))) as s:
        np.testing.assert_array_equal(s["valid_count"][()].ravel(), [3, 1])
        np.testing.assert_allclose(s["u_mean_vox"][()].ravel(), [2.0, 7.0])
        np.testing.assert_allclose(s["uu_vox2"][()].ravel(), [2 / 3, 0.0], rtol=1e-6)
        np.testing.assert_allclose(s["u_mean_mm_s"][()].ravel(), [20.0, 70.0], rtol=1e-6)
        assert s.attrs["dt_s"] == 0.01
    _field(paths[2], [3.0, 7.0], [0, 0], dt=0.02)  # another dt: no mm/s statistics
    with h5py.File(__import__("io").BytesIO(statistics_bytes(paths))) as s:
        assert "u_mean_mm_s" not in s and "dt_s" not in s.attrs
    _field(paths[2], [3.0, 7.0], [0, 0], x=(0.0, 2.0))
    with pytest.raises(BadInput, match=r"2.h5: x_mm differs"):
        statistics_bytes(paths)


# ---- a real camera's frames --------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(shards, tmp_path_factory):
    """The shards' pairs as a camera writes them: 16-bit TIFFs of 12-bit counts with a dark level
    (and its fixed pattern) and a fall-off across the field, dark.tif and white.tif; also as
    2-page TIFFs and as frames stacked top/bottom (one file per pair)."""
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.common.resources import config_path
    from lfsim.data.shards import read_pair
    from lfsim.tools.white import white_image

    d = tmp_path_factory.mktemp("rec")
    white, _ = white_image(Camera.from_config(load_config(config_path("small"))))
    n = white.shape[0]
    y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
    fall = 1 - 0.3 * (x * x + y * y) / (2 * ((n - 1) / 2) ** 2)
    dark = 60 + np.random.default_rng(0).normal(0, 3, white.shape)

    def counts(img):
        return np.clip(np.round(3600 * img * fall + dark), 0, 4095).astype(np.uint16)

    tifffile.imwrite(d / "dark.tif", counts(np.zeros_like(white)))
    tifffile.imwrite(d / "white.tif", counts(white / white.max()))
    for sub in ("ab", "pages", "stacked"):
        (d / sub).mkdir()
    for pid in range(3):
        p = read_pair(shards, pid)
        a, b = counts(p["raw_a"]), counts(p["raw_b"])
        tifffile.imwrite(d / "ab" / f"run{pid + 1}_a.tif", a)
        tifffile.imwrite(d / "ab" / f"run{pid + 1}_b.tif", b)
        tifffile.imwrite(d / "pages" / f"run{pid + 1}.tif", np.stack([a, b]))
        tifffile.imwrite(d / "stacked" / f"run{pid + 1}.tif", np.concatenate([a, b]))
    return d


def _frames_args(rec, out, *extra):
    return ("piv", "--bit-depth", "12", "--dark", rec / "dark.tif", "--white",
            rec / "white.tif", "--run", SMALL_MODEL, "--device", "cpu", "--window", "8,8,16",
            "--dt", "0.002", "--out", out, *extra)  # fmt: skip


def test_a_camera_series_with_dark_and_white_through_the_lf_dnn(
    recording, shards, tmp_path, capsys
):
    """Frames A and B from two globs, normalised by dark and white, reconstructed by the shipped
    LF-DNN: the field of each pair is that of the rendered pair (``--input --pair``) to a few
    hundredths of a voxel; a 2-page TIFF per pair and top/bottom frames give the same fields."""
    out = tmp_path / "fields"
    argv = _frames_args(recording, out, "--frames-a", recording / "ab" / "*_a.tif",
                        "--frames-b", recording / "ab" / "*_b.tif")  # fmt: skip
    assert cli(*argv) == 0, capsys.readouterr().err
    assert "3 pairs: 3 done now" in capsys.readouterr().out
    assert _names(out) == ["run1_a.h5", "run2_a.h5", "run3_a.h5", "statistics.h5"]
    f = read_field(out / "run2_a.h5")
    assert f["attrs"]["frames"] == "run2_a.tif + run2_b.tif" and f["attrs"]["dt_s"] == 0.002
    assert f["attrs"]["normalisation_bit_depth"] == "12"  # FIELD.h5 keeps its meta as text
    ref = tmp_path / "ref.h5"
    assert cli("piv", "--input", shards, "--pair", "1", "--run", SMALL_MODEL, "--device", "cpu",
               "--window", "8,8,16", "--out", ref) == 0  # fmt: skip
    r = read_field(ref)
    both = (f["flags"] == 0) & (r["flags"] == 0)
    assert both.mean() > 0.8
    for c in "uvw":
        diff = np.abs(f[f"{c}_vox"] - r[f"{c}_vox"])[both]
        assert np.median(diff) < 0.05, (c, np.median(diff))
    for sub in ("pages", "stacked"):
        o = tmp_path / sub
        argv = _frames_args(recording, o, "--frames", recording / sub, "--pairing", "double")
        assert cli(*argv) == 0, capsys.readouterr().err
        g = read_field(o / "run2.h5")
        for c in "uvw":
            np.testing.assert_array_equal(g[f"{c}_vox"], f[f"{c}_vox"])


def test_frames_taken_two_by_two_and_in_sequence(recording, tmp_path, capsys):
    frames = recording / "ab"  # run1_a, run1_b, run2_a, ...: in natural order a, b, a, b ...
    out = tmp_path / "pairs"
    assert cli(*_frames_args(recording, out, "--frames", frames, "--pairing", "pairs")) == 0
    assert _names(out) == ["run1_a.h5", "run2_a.h5", "run3_a.h5", "statistics.h5"]
    seq = tmp_path / "seq"
    assert cli(*_frames_args(recording, seq, "--frames", f"{frames}/run1_*.tif",
                             "--pairing", "sequence")) == 0  # fmt: skip
    assert _names(seq) == ["run1_a.h5", "statistics.h5"]
    capsys.readouterr()


@pytest.mark.parametrize(
    "extra, expect",
    [
        (["--frames", "{ab}/run1_a.tif", "--pairing", "pairs"], r"--frames .*: 1 frames, an odd"),
        (
            ["--frames-a", "{ab}/*_a.tif", "--frames-b", "{ab}/run1_b.tif"],
            r"3 frames, --frames-b .*: 1",
        ),
        (["--frames-a", "{ab}/*_a.tif"], r"--frames-a and --frames-b go together"),
        (["--frames", "{ab}", "--method", "truth"], r"--method truth: a camera's frames"),
        (["--frames", "{ab}", "--method", "mart"], r"--method mart on frames needs --config"),
        (["--frames", "{ab}", "--input", "x"], r"--input and --frames: give"),
        (["--frames", "{nothing}"], r"--frames .*no such file"),
    ],
)
def test_frame_series_bad_input(recording, tmp_path, capsys, extra, expect):
    out = tmp_path / "fields"
    extra = [e.format(ab=recording / "ab", nothing=tmp_path / "none") for e in extra]
    assert cli(*_frames_args(recording, out, *extra)) == 2
    err = capsys.readouterr().err
    assert err.startswith("lftrain piv: error: ") and __import__("re").search(expect, err), err
    assert not out.exists()


def test_series_bad_input(shards, tmp_path, capsys):
    base = ("piv", "--input", shards, "--method", "truth")
    for extra, expect in (
        (("--out", tmp_path / "all.h5"), "a series writes one field per pair"),
        (("--out", tmp_path / "f", "--vti", tmp_path / "x.vti"), "with a series, give --vti"),
        (("--out", tmp_path / "f", "--dark", tmp_path / "d.tif"), "applies to a camera's frames"),
        (("--out", tmp_path / "f", "--window", "64"), "--window 64,64,64 is larger"),
        (("--out", tmp_path / "f", "--format", "nc,xls"), "'xls' is not a format"),
    ):
        assert cli(*base, *extra) == 2, extra
        assert expect in capsys.readouterr().err
    assert _names(tmp_path) == []


@pytest.mark.skipif(
    not hasattr(field_mod, "piv_ensemble") or not hasattr(field_mod, "density_warning"),
    reason="the correlator's ensemble and density warning (lftrain.piv.field) are not here",
)
def test_ensemble_of_a_series_and_the_density_warning(shards, tmp_path, capsys):
    """--ensemble: ensemble.h5 of the averaged correlation over every pair (kept on a rerun of
    the same pairs and options; its volumes removed once written); too few particles per window
    say so on stderr, one line starting 'warning:' per field."""
    out = tmp_path / "fields"
    args = ("piv", "--input", shards, "--method", "truth", "--out", out, "--ensemble")
    assert cli(*args, "--format", "mat") == 0
    res = capsys.readouterr()
    assert "ensemble: 3 pairs" in res.out and "warning" not in res.err
    e = read_field(out / "ensemble.h5")
    assert e["u_vox"].shape == (7, 2, 2) and (out / "ensemble.mat").is_file()
    assert abs(float(np.median(e["w_mm_s"])) - 100.0) < 2.5
    assert not (out / ".ensemble-volumes").exists()
    assert cli(*args, "--format", "mat") == 0
    assert "ensemble: kept" in capsys.readouterr().out
    assert cli("piv", "--input", shards, "--method", "truth", "--out", tmp_path / "f2",
               "--window", "4,4,16", "--passes", "1") == 0  # fmt: skip
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 3 and "fewer than" in warnings[0]
