"""Series of raw images (lftrain.data.series, ``lftrain decode|reconstruct --input DIR|GLOB``): one
output per image or one HDF5 for all, natural order, finished outputs kept on a rerun, changed
images and options redone, Ctrl-C leaving only whole outputs, the model loaded once."""

import h5py
import numpy as np
import pytest
import tifffile

from lftrain.cli import main
from tests.helpers import CONFIGS, run_cli
from tests.lftrain.test_images import SHAPE, raw_image, tiny_model  # noqa: F401 - a fixture

TINY = str(CONFIGS / "tiny.toml")
NAMES = ("frame10", "frame2", "frame1")  # natural order: frame1, frame2, frame10


def cli(*argv):
    return run_cli(main, [str(a) for a in argv])


def frames(folder, names=NAMES):
    """16-bit TIFFs of distinct raw images, one per name; returns {name: path}."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for i, name in enumerate(names):
        q = np.round(raw_image(10 + i).astype(np.float64) * 65535).astype(np.uint16)
        tifffile.imwrite(folder / f"{name}.tif", q)
        out[name] = folder / f"{name}.tif"
    return out


def views(path, index=None):
    with h5py.File(path) as f:
        return f["views"][()] if index is None else f["views"][index]


def mtimes(folder):
    return {p.name: p.stat().st_mtime_ns for p in sorted(folder.glob("*.h5"))}


def test_a_folder_gives_one_output_per_image_and_a_rerun_keeps_them(tmp_path, capsys):
    src = frames(tmp_path / "frames")
    out = tmp_path / "views"
    assert cli("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", out) == 0
    assert "3 images: 3 done now" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "frame1.h5", "frame10.h5", "frame2.h5"
    ]  # fmt: skip
    for name, path in src.items():  # each the same as the image decoded alone
        assert cli("decode", "--input", path, "--config", TINY, "--out", tmp_path / "one.h5") == 0
        np.testing.assert_array_equal(views(out / f"{name}.h5"), views(tmp_path / "one.h5"))
        with h5py.File(out / f"{name}.h5") as f:
            assert f.attrs["source"] == f"{name}.tif" and len(f.attrs["source_sha256"]) == 64
    capsys.readouterr()
    before = mtimes(out)
    assert cli("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", out) == 0
    assert "0 done now, 3 kept" in capsys.readouterr().out
    assert mtimes(out) == before  # nothing rewritten

    # a changed image (same size, other pixels) is redone, and only it
    q = tifffile.imread(src["frame2"])
    q[100, 100] ^= 1
    tifffile.imwrite(src["frame2"], q)
    assert cli("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", out) == 0
    res = capsys.readouterr()
    assert "1 redone" in res.out and "2 kept" in res.out
    assert "frame2.tif: redone (the image changed" in res.err
    after = mtimes(out)
    assert after["frame2.h5"] != before["frame2.h5"]
    assert {k: v for k, v in after.items() if k != "frame2.h5"} == {
        k: v for k, v in before.items() if k != "frame2.h5"
    }
    # other options: every output redone, none kept
    args = ("--input", tmp_path / "frames", "--config", TINY, "--out", out)
    assert cli("decode", *args, "--orientation", "object") == 0
    res = capsys.readouterr()
    assert "3 redone" in res.out and res.err.count("the options changed") == 3
    with h5py.File(out / "frame1.h5") as f:
        assert f.attrs["orientation"] == "object"


def test_a_glob_in_natural_order_into_one_hdf5_with_the_names(tmp_path, capsys):
    src = frames(tmp_path / "frames")
    frames(tmp_path / "frames", ["other"])  # not matched by the glob
    out = tmp_path / "all.h5"
    glob = str(tmp_path / "frames" / "frame*.tif")
    assert cli("decode", "--input", glob, "--config", TINY, "--out", out) == 0
    assert "3 images: 3 done now" in capsys.readouterr().out
    with h5py.File(out) as f:
        assert [s.decode() for s in f["sources"][()]] == ["frame1.tif", "frame2.tif", "frame10.tif"]
        assert f["views"].shape == (3, 324, 5, 5) and f["uv"].shape == (324, 2)
        assert len(f["source_sha256"]) == 3 and f.attrs["count"] == 3
    for i, name in enumerate(["frame1", "frame2", "frame10"]):
        assert (
            cli("decode", "--input", src[name], "--config", TINY, "--out", tmp_path / "o.h5") == 0
        )
        np.testing.assert_array_equal(views(out, i), views(tmp_path / "o.h5"))
    assert not (tmp_path / ".all.h5.parts").exists()  # the parts are gone once all.h5 is whole
    capsys.readouterr()
    before = out.stat().st_mtime_ns
    assert cli("decode", "--input", glob, "--config", TINY, "--out", out) == 0
    assert "3 kept" in capsys.readouterr().out and out.stat().st_mtime_ns == before
    # ALL.h5 inside the folder it reads is not one of its own inputs on a rerun
    inside = tmp_path / "frames" / "all.h5"
    for _ in range(2):
        assert cli("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", inside) == 0
    assert "4 kept" in capsys.readouterr().out  # frame1, 2, 10 and other; not all.h5
    q = tifffile.imread(src["frame10"])
    q[0, 0] ^= 1
    tifffile.imwrite(src["frame10"], q)
    assert cli("decode", "--input", glob, "--config", TINY, "--out", out) == 0
    res = capsys.readouterr()
    assert "1 redone" in res.out and "2 kept" in res.out
    assert (
        cli("decode", "--input", src["frame10"], "--config", TINY, "--out", tmp_path / "o.h5") == 0
    )
    np.testing.assert_array_equal(views(out, 2), views(tmp_path / "o.h5"))
    # a new frame joins in its natural place; the others are taken from the previous all.h5
    new = frames(tmp_path / "new", ["frame3"])["frame3"]
    new.rename(tmp_path / "frames" / "frame3.tif")
    capsys.readouterr()
    assert cli("decode", "--input", glob, "--config", TINY, "--out", out) == 0
    assert "1 done now, 3 kept" in capsys.readouterr().out
    with h5py.File(out) as f:
        assert [s.decode() for s in f["sources"][()]] == [
            "frame1.tif", "frame2.tif", "frame3.tif", "frame10.tif"
        ]  # fmt: skip
        assert f["views"].shape == (4, 324, 5, 5)
    np.testing.assert_array_equal(views(out, 3), views(tmp_path / "o.h5"))


def test_series_refusals_exit_2_and_write_nothing(tmp_path, capsys):
    frames(tmp_path / "frames")
    out = tmp_path / "views"
    base = ("decode", "--config", TINY, "--out", out)
    (tmp_path / "empty").mkdir()
    tifffile.imwrite(tmp_path / "frames" / "frame2.png", np.zeros((3, 3), np.uint8))
    mixed = tmp_path / "mixed"
    frames(mixed, ["a", "b"])
    tifffile.imwrite(mixed / "c.tif", np.zeros((*SHAPE, 3), np.uint8), photometric="rgb")
    cases = [
        (["--input", tmp_path / "nowhere" / "*.tif"], ["no file matches"]),
        (["--input", tmp_path / "empty"], ["no image files"]),
        (["--input", tmp_path / "frames"], ["frame2.tif", "frame2.png", "would both write"]),
        (["--input", tmp_path / "frames" / "*.tif", "--sample", "0"], ["--sample", "series"]),
        (["--input", tmp_path / "frames" / "*.tif", "--png", "m.png"], ["--png m.png"]),
        (["--input", mixed], ["c.tif", "colour"]),  # found before the first output
    ]
    for extra, words in cases:
        assert cli(*base, *extra) == 2, extra
        err = capsys.readouterr().err
        for w in words:
            assert w in err, (extra, w, err)
        assert not out.exists(), extra
    # the outputs into the input folder itself: refused (they would be inputs next time)
    assert cli(*base[:-1], tmp_path / "frames", "--input", tmp_path / "frames" / "*.tif") == 2
    assert "another folder" in capsys.readouterr().err
    # a file at an output's name that no series wrote is refused, not overwritten
    out.mkdir()
    (out / "frame1.h5").write_bytes(b"mine")
    assert cli(*base, "--input", tmp_path / "frames" / "*.tif") == 2
    assert "frame1.h5" in capsys.readouterr().err
    assert (out / "frame1.h5").read_bytes() == b"mine"
    # and so is an --out ALL.h5 that is not a series file
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["raw"] = np.zeros(3)
    assert (
        cli("decode", "--config", TINY, "--out", other, "--input", tmp_path / "frames" / "*.tif")
        == 2
    )
    assert "other.h5" in capsys.readouterr().err
    with h5py.File(other) as f:
        assert list(f) == ["raw"]


@pytest.mark.parametrize("single_file", [False, True])
def test_ctrl_c_leaves_only_whole_outputs_and_the_same_command_resumes(
    tmp_path, monkeypatch, capsys, single_file
):
    import lftrain.cli.decode as decode_cli

    frames(tmp_path / "frames")
    out = tmp_path / ("all.h5" if single_file else "views")
    real = decode_cli._decode
    calls = []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(decode_cli, "_decode", interrupted)
    args = ("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", out)
    assert cli(*args) == 130
    assert "interrupted" in capsys.readouterr().err
    parts = tmp_path / ".all.h5.parts" if single_file else out
    assert sorted(p.name for p in parts.iterdir() if not p.name.startswith(".")) == ["frame1.h5"]
    assert list(tmp_path.rglob("*.part")) == []  # no temporary file left
    if single_file:
        assert not out.exists()
    monkeypatch.setattr(decode_cli, "_decode", real)
    assert cli(*args) == 0
    assert "2 done now, 1 kept" in capsys.readouterr().out
    if single_file:
        assert views(out).shape == (3, 324, 5, 5) and not parts.exists()


def test_reconstruct_a_series_loads_the_model_once(tmp_path, tiny_model, monkeypatch, capsys):  # noqa: F811
    import lftrain.lfdnn.reconstruct as reconstruct_lib

    src = frames(tmp_path / "frames")
    inits = []
    real_init = reconstruct_lib.LFDNNReconstructor.__init__

    def counting(self, *a, **k):
        inits.append(1)
        real_init(self, *a, **k)

    monkeypatch.setattr(reconstruct_lib.LFDNNReconstructor, "__init__", counting)
    out = tmp_path / "vols"
    base = ("reconstruct", "--run", tiny_model, "--device", "cpu")
    assert cli(*base, "--input", tmp_path / "frames", "--out", out, "--vti") == 0
    assert len(inits) == 1
    assert "3 images: 3 done now" in capsys.readouterr().out
    for name in NAMES:
        assert (out / f"{name}.vti").stat().st_size > 0
    for name, path in src.items():  # the same volume as the image reconstructed alone
        assert cli(*base, "--input", path, "--out", tmp_path / "one.h5") == 0
        with h5py.File(out / f"{name}.h5") as a, h5py.File(tmp_path / "one.h5") as b:
            assert a["volume"].shape == (71, 5, 5)
            np.testing.assert_array_equal(a["volume"][()], b["volume"][()])
    capsys.readouterr()
    assert cli(*base, "--input", tmp_path / "frames", "--out", out, "--vti") == 0
    assert "3 kept" in capsys.readouterr().out
    # one HDF5 for all; --vti per image needs a folder
    all_h5 = tmp_path / "vols.h5"
    assert cli(*base, "--input", tmp_path / "frames", "--out", all_h5) == 0
    with h5py.File(all_h5) as f, h5py.File(out / "frame2.h5") as one:
        assert f["volume"].shape == (3, 71, 5, 5) and f["seconds"].shape == (3,)
        np.testing.assert_array_equal(f["volume"][1], one["volume"][()])
        np.testing.assert_allclose(f.attrs["spacing_mm"], [0.1, 0.1, 0.1])
    assert cli(*base, "--input", tmp_path / "frames", "--out", tmp_path / "v2.h5", "--vti") == 2
    assert "--vti" in capsys.readouterr().err and not (tmp_path / "v2.h5").exists()


def test_several_files_are_a_series_as_the_shell_expands_a_glob(tmp_path, capsys):
    src = frames(tmp_path / "frames")
    out = tmp_path / "views"
    assert (
        cli("decode", "--input", src["frame10"], src["frame2"], "--config", TINY, "--out", out) == 0
    )
    assert "2 images: 2 done now" in capsys.readouterr().out
    assert sorted(p.name for p in out.glob("*.h5")) == ["frame10.h5", "frame2.h5"]
    assert cli("decode", "--input", src["frame1"], tmp_path / "no.tif", "--config", TINY,
               "--out", out) == 2  # fmt: skip
    assert "no.tif: no such file" in capsys.readouterr().err
    assert not (out / "frame1.h5").exists()


@pytest.mark.parametrize(
    "sig, status",
    [("SIGINT", 130), pytest.param("SIGTERM", 143, marks=pytest.mark.slow)],  # ~10 s each
)
def test_a_signal_mid_series_leaves_whole_outputs(tmp_path, sig, status):
    """The real thing, in a subprocess: the signal arrives once the first output is there; the
    command exits 130 / 143, every output left is whole (readable, with its record), no
    temporary file stays, and a rerun keeps them and does the rest."""
    import signal
    import subprocess
    import sys
    import time

    from tests.helpers import ROOT, restore_sigint

    frames(tmp_path / "frames", [f"f{i}" for i in range(40)])
    out = tmp_path / "views"
    argv = [sys.executable, "-m", "lftrain", "decode", "--input", str(tmp_path / "frames"),
            "--config", TINY, "--out", str(out), "--png"]  # fmt: skip
    proc = subprocess.Popen(argv, cwd=ROOT, preexec_fn=restore_sigint, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 60
    while not list(out.glob("*.h5")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    assert "Traceback" not in err
    done = sorted(out.glob("*.h5"))
    assert 1 <= len(done) < 40  # stopped in the middle (40 montages take seconds)
    for p in done:
        with h5py.File(p) as f:
            assert f["views"].shape == (324, 5, 5) and len(f.attrs["source_sha256"]) == 64
    assert list(out.glob(".*.part")) == []
    # the rest, without the (slow) montages: --png is not one of the options an output records
    res = subprocess.run(argv[:-1], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"{40 - len(done)} done now, {len(done)} kept" in res.stdout
    assert len(list(out.glob("*.h5"))) == 40


def test_one_series_at_a_time_writes_an_output(tmp_path, capsys):
    from lfsim.common.io import hold_lock

    frames(tmp_path / "frames", ["a"])
    out = tmp_path / "views"
    out.mkdir()
    with hold_lock(out / ".lftrain-series.lock"):
        assert cli("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", out) == 2
    err = capsys.readouterr().err
    assert "another lftrain decode series is writing it" in err and "pid" in err
    assert not (out / "a.h5").exists()
    assert cli("decode", "--input", tmp_path / "frames", "--config", TINY, "--out", out) == 0
