"""lftrain reads and writes only what the user named (issue 25, "Confinement"): every HDF5 input
(a raw image, a shard, a white image, a volume, a series' previous outputs) whose dataset is an
external link, a virtual dataset or stored in an external file is refused through the command
that reads it, exit 2, one line naming the file and the object, nothing written; a series'
outputs stay inside --out whatever the inputs are called; fit's default run folder stays in
runs/; a model folder whose checkpoint would run code when unpickled is refused without running
it. The helper and lfsim's readers: tests/lfsim/test_confinement.py."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from lfsim.camera.config import to_toml
from lfsim.camera.load import load_config
from lfsim.common.errors import BadInput
from lfsim.common.hdf5 import REFUSED
from lftrain.cli import main
from lftrain.data.series import SeriesPlan
from tests.helpers import CONFIGS, ROOT
from tests.lfsim.test_confinement import KINDS, SAYS, follows, hostile_copy, one_line, shard_file

FIT_TINY = str(ROOT / "configs" / "fit-tiny.toml")
SMALL_MODEL = ROOT / "models" / "small"


def run(argv):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        return exc.code


def refusal(capsys, path: Path, obj: str, kind: str) -> str:
    """The one line of stderr, checked to name the file, the object and the kind of escape."""
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and f"{obj}" in line and line.endswith(REFUSED), line
    assert SAYS[kind].split(" is ")[-1].split()[0] in line  # external / virtual
    assert "other-" in line  # the second file is named
    return line


@pytest.fixture(scope="module")
def tiny_toml() -> str:
    return to_toml(load_config(CONFIGS / "tiny.toml"))


def raw_file(path: Path, config_toml: str, dtype=np.float32, seed: int = 0) -> Path:
    """An HDF5 raw image of the tiny camera (dataset ``raw``, 201 x 201; its config attached)."""
    rng = np.random.default_rng(seed)
    raw = rng.random((201, 201)) * 0.1
    with h5py.File(path, "w") as f:
        f["raw"] = (raw * 65535).astype(np.uint16) if dtype == np.uint16 else raw.astype(dtype)
        f.attrs["config_toml"] = config_toml
    return path


# --------------------------------------------------------------------------------------------
# one input, each command that reads it


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", [np.float32, np.uint16], ids=["float", "uint16"])
def test_decode_refuses_a_raw_that_reads_another_file(tmp_path, tiny_toml, capsys, kind, dtype):
    good = raw_file(tmp_path / "good.h5", tiny_toml, dtype)
    bad = hostile_copy(good, tmp_path / "raw.h5", "raw", kind)
    assert follows(bad, "raw", good)
    out = tmp_path / "out" / "views.h5"
    assert run(["decode", "--input", bad, "--out", out, "--png"]) == 2
    refusal(capsys, bad, "/raw", kind)
    assert not (tmp_path / "out").exists()


def test_without_the_check_decode_would_read_the_other_file(tmp_path, tiny_toml, monkeypatch):
    """What the check stops: h5py follows the link, and decode exits 0 with the other file's
    image."""
    import lftrain.data.shards as lt_shards

    good = raw_file(tmp_path / "good.h5", tiny_toml)
    bad = hostile_copy(good, tmp_path / "raw.h5", "raw", "link")
    monkeypatch.setattr(lt_shards, "find_escape", lambda f: None)
    assert run(["decode", "--input", bad, "--out", tmp_path / "views.h5"]) == 0


@pytest.mark.parametrize("kind", KINDS)
def test_calibrate_refuses_a_white_image_that_reads_another_file(tmp_path, tiny_toml, capsys, kind):
    good = raw_file(tmp_path / "good.h5", tiny_toml)
    bad = hostile_copy(good, tmp_path / "white.h5", "raw", kind)
    out = tmp_path / "out" / "cal.json"
    rc = run(["calibrate", "--input", bad, "--config", CONFIGS / "tiny.toml", "--out", out])
    assert rc == 2
    refusal(capsys, bad, "/raw", kind)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", KINDS)
def test_reconstruct_refuses_a_raw_that_reads_another_file(tmp_path, tiny_toml, capsys, kind):
    good = raw_file(tmp_path / "good.h5", tiny_toml)
    bad = hostile_copy(good, tmp_path / "raw.h5", "raw", kind)
    out = tmp_path / "out" / "volume.h5"
    rc = run(["reconstruct", "--run", SMALL_MODEL, "--input", bad, "--out", out, "--vti"])
    assert rc == 2
    refusal(capsys, bad, "/raw", kind)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dark", [False, True], ids=["white", "dark"])
def test_decode_refuses_a_white_or_dark_frame_that_reads_another_file(
    tmp_path, tiny_toml, capsys, kind, dark
):
    inp = raw_file(tmp_path / "raw.h5", tiny_toml)
    good = raw_file(tmp_path / "good.h5", tiny_toml, seed=3)
    bad = hostile_copy(good, tmp_path / "frame.h5", "raw", kind)
    out = tmp_path / "out" / "views.h5"
    assert run(["decode", "--input", inp, "--dark" if dark else "--white", bad, "--out", out]) == 2
    refusal(capsys, bad, "/raw", kind)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "name, kind",
    [("samples/0/raw", k) for k in KINDS] + [("samples/0", "link"), ("samples", "link")],
)
def test_decode_refuses_a_shard_that_reads_another_file(tmp_path, tiny_toml, capsys, name, kind):
    good = shard_file(tmp_path / "good.h5", tiny_toml)
    bad = hostile_copy(good, tmp_path / "shard-00000.h5", name, kind)
    out = tmp_path / "out" / "views.h5"
    assert run(["decode", "--input", bad, "--sample", 0, "--out", out]) == 2
    refusal(capsys, bad, f"/{name}", kind)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["link", "virtual"])
def test_fit_refuses_shards_that_read_another_file(tmp_path, tiny_toml, capsys, kind):
    data = tmp_path / "data"
    data.mkdir()
    good = shard_file(tmp_path / "good.h5", tiny_toml, n=4)
    hostile_copy(good, data / "shard-00000.h5", "samples/1/raw", kind, other_dir=tmp_path)
    out = tmp_path / "run"
    rc = run(["fit", "--config", FIT_TINY, "--data", data, "--out", out, "--epochs", 1, "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "/samples/1/raw" in err and REFUSED in err and "Traceback" not in err, err
    assert not out.exists()


def volume_file(path: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        f["volume"] = rng.random((16, 16, 16)).astype(np.float32)
        f.attrs["origin_mm"] = [0.0, 0.0, 0.0]
        f.attrs["spacing_mm"] = [0.1, 0.1, 0.1]
    return path


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("which", ["--a", "--b"])
def test_piv_refuses_a_volume_that_reads_another_file(tmp_path, capsys, kind, which):
    a = volume_file(tmp_path / "a.h5")
    b = volume_file(tmp_path / "b.h5", 1)
    bad = hostile_copy(a if which == "--a" else b, tmp_path / "bad.h5", "volume", kind)
    args = {"--a": a, "--b": b, which: bad}
    out = tmp_path / "out" / "field.h5"
    rc = run(["piv", "--a", args["--a"], "--b", args["--b"], "--out", out, "--window", "8,8,8"])
    assert rc == 2
    line = refusal(capsys, bad, "/volume", kind)
    assert line.startswith(f"lftrain piv: error: {which} {bad}: /volume")
    assert not (tmp_path / "out").exists()


def test_read_field_refuses_a_field_that_reads_another_file(tmp_path):
    from lftrain.piv.field import read_field

    good = volume_file(tmp_path / "good.h5")
    bad = hostile_copy(good, tmp_path / "field.h5", "volume", "virtual")
    with pytest.raises(BadInput, match=r"field\.h5: /volume is a virtual dataset"):
        read_field(bad)


# --------------------------------------------------------------------------------------------
# series


def _series(tmp_path: Path, tiny_toml: str, n: int = 3) -> Path:
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(1, n + 1):
        raw_file(frames / f"frame{i}.h5", tiny_toml, seed=i)
    return frames


def test_a_series_refuses_a_member_that_reads_another_file_before_any_output(
    tmp_path, tiny_toml, capsys
):
    frames = _series(tmp_path, tiny_toml)
    good = frames / "frame3.h5"
    hostile_copy(good, frames / "frame3.h5", "raw", "link", other_dir=tmp_path)
    out = tmp_path / "out"
    assert run(["decode", "--input", frames, "--out", out]) == 2
    line = one_line(capsys.readouterr().err)
    assert f"{frames / 'frame3.h5'}: /raw: an external link to " in line and REFUSED in line
    assert not out.exists()  # frame1 and frame2 were not written either


@pytest.mark.parametrize("single", [False, True], ids=["folder", "all.h5"])
def test_a_series_resumes_and_refuses_a_previous_output_that_reads_another_file(
    tmp_path, tiny_toml, capsys, single
):
    frames = _series(tmp_path, tiny_toml)
    out = tmp_path / ("all.h5" if single else "out")
    assert run(["decode", "--input", frames, "--out", out]) == 0
    capsys.readouterr()
    assert run(["decode", "--input", frames, "--out", out]) == 0  # the resume keeps them all
    assert "3 kept" in capsys.readouterr().out
    victim = out if single else out / "frame2.h5"
    spare = tmp_path / "spare"
    spare.mkdir()
    before = spare / "previous.h5"
    shutil.copyfile(victim, before)
    hostile_copy(before, victim, "views", "link", other_dir=spare)
    assert follows(victim, "views", before)
    assert run(["decode", "--input", frames, "--out", out]) == 2
    line = one_line(capsys.readouterr().err)
    assert f"{victim}: /views is an external link to {spare}" in line and REFUSED in line


def test_series_outputs_stay_in_out_whatever_the_inputs_are_called(tmp_path, tiny_toml, capsys):
    src = tmp_path / "in" / "deep"
    src.mkdir(parents=True)
    names = ["...h5", "..h5", "x.h5"]  # stems '..', '.', 'x'
    for i, n in enumerate(names):
        raw_file(src / n, tiny_toml, seed=i)
    inputs = [src / "...h5", src / "..h5", tmp_path / "in" / "deep" / ".." / "deep" / "x.h5"]
    out = tmp_path / "work" / "out"
    out.parent.mkdir()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert run(["decode", "--input", *inputs, "--out", out]) == 0
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    new = [p for p in after if p not in before]
    assert new and all(p.parts[:2] == ("work", "out") for p in new), new
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".lftrain")) == [
        "...h5",
        "..h5",
        "x.h5",
    ]


def test_a_series_plan_never_names_an_output_outside_its_folder(tmp_path):
    for stem in ("../escaped", "sub/x", "/abs/x"):
        plan = SeriesPlan(
            sources=(Path(f"{stem}.tif"),),
            out=tmp_path,
            single_file=False,
            stems=(stem,),
            folder=tmp_path,
        )
        with pytest.raises(BadInput, match=r"--input .*: the name .* is not a plain file name"):
            plan.output(0)


# --------------------------------------------------------------------------------------------
# fit's default run folder


@pytest.mark.parametrize("name", ["../escaped", "a/b", ".."])
def test_fit_without_out_refuses_a_shard_camera_name_that_leaves_runs(
    tmp_path, tiny_toml, monkeypatch, capsys, name
):
    data = tmp_path / "data"
    data.mkdir()
    toml = tiny_toml.replace('name = "tiny"', f"name = {name!r}")
    assert f"name = {name!r}" in toml
    shard_file(data / "shard-00000.h5", toml)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    rc = run(["fit", "--config", FIT_TINY, "--data", data, "--epochs", 1, "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if "error" in ln]
    assert len(line) == 1 and f"the name {name!r} is not a plain file name" in line[0], err
    assert "give --out" in line[0]
    assert list(work.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == [
        "data",
        "work",
    ]


# --------------------------------------------------------------------------------------------
# a model folder never runs code


class _Payload:
    """Unpickled, it creates the folder ``marker`` (what a malicious checkpoint would do)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return (os.mkdir, (self.marker,))


def _evil_model(folder: Path, marker: Path, name: str = "best.pt") -> Path:
    import torch

    folder.mkdir(parents=True)
    for f in ("card.json", "README.md"):
        shutil.copyfile(SMALL_MODEL / f, folder / f)
    ck = torch.load(SMALL_MODEL / "best.pt", map_location="cpu", weights_only=True)
    ck["payload"] = _Payload(marker)
    torch.save(ck, folder / name)
    return folder / name


def test_the_payload_runs_when_unpickled_without_weights_only(tmp_path):
    """The control: the file does run code through a plain unpickler."""
    import torch

    marker = tmp_path / "ran"
    pt = _evil_model(tmp_path / "model", marker)
    torch.load(pt, map_location="cpu", weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("command", ["reconstruct", "export"])
def test_a_model_folder_whose_checkpoint_would_run_code_is_refused(
    tmp_path, tiny_toml, capsys, command
):
    marker = tmp_path / "ran"
    model = tmp_path / "model"
    pt = _evil_model(model, marker)
    out = tmp_path / "out"
    if command == "reconstruct":
        inp = raw_file(tmp_path / "raw.h5", tiny_toml)
        argv = ["reconstruct", "--run", model, "--input", inp, "--out", out / "v.h5"]
    else:
        argv = ["export", "--run", model, "--out", out / "exported"]
    assert run(argv) == 2
    line = one_line(capsys.readouterr().err)
    assert f"{pt}: not a readable lftrain checkpoint (it holds a pickled object (" in line
    assert "mkdir) that is not plain data: refused, unpickling it could run code)" in line
    assert not marker.exists()
    assert not out.exists()
