"""An HDF5 input is read only from the file named (issue 25, "Confinement"): an external link, a
virtual dataset or a dataset with external storage that points at a second file is refused,
naming the file and the object (lfsim.common.hdf5), by the shard reader, read_white, read_psf and
the lfsim commands; an output named after a config's camera stays where it belongs
(lfsim.common.names). The lftrain readers: tests/lftrain/test_confinement.py."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from lfsim.cli import main as lfsim_main
from lfsim.common.errors import BadInput
from lfsim.common.hdf5 import REFUSED, find_escape
from lfsim.common.names import check_plain_name, is_plain_name
from lfsim.data.shards import CorruptShardError, Sample, open_shard, verify_shard, write_shard
from tests.helpers import CONFIGS

#: how a dataset of an input is made to read a second file
KINDS = ("link", "virtual", "external")
#: the words of each kind's refusal
SAYS = {
    "link": "is an external link to",
    "virtual": "is a virtual dataset mapped from",
    "external": "is a dataset stored in the external file",
}


def hostile_copy(
    good: Path, dst: Path, name: str, kind: str, other_dir: Path | None = None
) -> Path:
    """A copy of the HDF5 file ``good`` at ``dst`` whose object ``name`` is read from a second
    file (beside ``dst``; its data the same as ``good``'s, so a reader that follows it succeeds):
    ``kind`` "link" (an external link to ``other-*.h5``), "virtual" (a virtual dataset mapped from
    it; datasets only) or "external" (the dataset's bytes in ``other-*.bin``, named by its
    absolute path; datasets only). ``other_dir``: where the second file goes instead (a link
    then names it by its absolute path)."""
    dst = Path(dst)
    good_bytes = Path(good).read_bytes()
    dst.write_bytes(good_bytes)
    other = (Path(other_dir) if other_dir else dst.parent) / f"other-{dst.stem}.h5"
    other.write_bytes(good_bytes)
    target = other.name if other.parent == dst.parent else str(other)
    with h5py.File(dst, "r+") as f:
        if kind == "link":
            del f[name]
            f[name] = h5py.ExternalLink(target, name)
        else:
            ds = f[name]
            data, attrs = ds[()], dict(ds.attrs)
            shape, dtype = ds.shape, ds.dtype
            del f[name]
            if kind == "virtual":
                layout = h5py.VirtualLayout(shape=shape, dtype=dtype)
                layout[...] = h5py.VirtualSource(target, name, shape=shape)
                new = f.create_virtual_dataset(name, layout)
            else:
                raw = other.with_suffix(".bin")
                arr = np.ascontiguousarray(data, dtype=dtype.newbyteorder("<"))
                raw.write_bytes(arr.tobytes())
                new = f.create_dataset(  # absolute: HDF5 looks for a relative one in the cwd
                    name, shape=shape, dtype=arr.dtype, external=[(str(raw), 0, arr.nbytes)]
                )
            new.attrs.update(attrs)
    return dst


def follows(path: Path, name: str, good: Path) -> bool:
    """Whether plain h5py reads ``name`` of ``path`` from the second file, as ``good`` holds it
    (the hostile file works: what the checks stop is real)."""
    with h5py.File(path, "r") as f, h5py.File(good, "r") as g:
        return bool(np.array_equal(f[name][()], g[name][()]))


def one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------------------------
# the helper


@pytest.mark.parametrize("kind", KINDS)
def test_find_escape_names_the_object_and_the_second_file(tmp_path, kind):
    good = tmp_path / "good.h5"
    with h5py.File(good, "w") as f:
        f["a/b/raw"] = np.arange(12, dtype=np.float32).reshape(3, 4)
        f["plain"] = np.zeros(3)
    bad = hostile_copy(good, tmp_path / "x.h5", "a/b/raw", kind)
    assert follows(bad, "a/b/raw", good)
    with h5py.File(bad, "r") as f:
        escape = find_escape(f)
    assert escape is not None and escape.name == "/a/b/raw"
    assert str(escape).startswith(f"/a/b/raw {SAYS[kind]} ") and "other-x." in str(escape)
    assert str(escape).endswith(REFUSED)
    with h5py.File(good, "r") as f:
        assert find_escape(f) is None


def test_soft_links_within_the_file_are_allowed(tmp_path):
    p = tmp_path / "soft.h5"
    with h5py.File(p, "w") as f:
        f["data/raw"] = np.ones((2, 2), np.float32)
        f["raw"] = h5py.SoftLink("/data/raw")
        f["dangling"] = h5py.SoftLink("/nowhere")
    with h5py.File(p, "r") as f:
        assert find_escape(f) is None


def test_a_group_that_is_an_external_link_is_refused_without_opening_the_other_file(tmp_path):
    p = tmp_path / "g.h5"
    with h5py.File(p, "w") as f:
        f["samples"] = h5py.ExternalLink("/nonexistent/dir/missing.h5", "/samples")
    with h5py.File(p, "r") as f:
        escape = find_escape(f)
    assert str(escape).startswith("/samples is an external link to /nonexistent/dir/missing.h5:")


# --------------------------------------------------------------------------------------------
# shards


def shard_file(path: Path, config_toml: str, n: int = 2, seed: int = 1) -> Path:
    """A tiny HDF5 shard of ``n`` samples of random 201 x 201 images (one particle each)."""
    rng = np.random.default_rng(seed)
    samples = [
        Sample(
            id=i,
            raw=(rng.random((201, 201)) * 0.1).astype(np.float32),
            particles=np.array([[0.0, 0.0, 0.0, 2.0, 1.0]], np.float32),
            seed=i,
            concentration_ppm=0.5,
            renderer="analytic",
            rays_per_particle=0,
        )
        for i in range(n)
    ]
    write_shard(path, samples, config_toml=config_toml)
    return path


@pytest.fixture(scope="module")
def shard(tmp_path_factory) -> Path:
    """A tiny HDF5 shard of two samples (its config the tiny camera's)."""
    out = tmp_path_factory.mktemp("conf") / "shard-00000.h5"
    return shard_file(out, (CONFIGS / "tiny.toml").read_text(), seed=0)


@pytest.mark.parametrize(
    "name, kind",
    [("samples/0/raw", k) for k in KINDS]
    + [("samples/1/particles", "virtual"), ("samples/1", "link"), ("samples", "link")],
)
def test_a_shard_that_reads_another_file_is_refused(shard, tmp_path, name, kind):
    bad = hostile_copy(shard, tmp_path / "shard-00000.h5", name, kind)
    probe = {"samples/1": "samples/1/raw", "samples": "samples/0/raw"}.get(name, name)
    assert follows(bad, probe, shard)  # plain h5py reads it from the other file
    obj = "/" + name
    with pytest.raises(CorruptShardError) as info:
        with open_shard(bad) as r:  # a link: refused on open; a dataset: when it is read
            for sid in r.ids():
                r.read(sid)
    msg = str(info.value)
    assert msg.startswith(f"{bad}: ") and f"{obj} {SAYS[kind]} " in msg
    assert "other-shard-00000." in msg
    assert msg.endswith(REFUSED)
    with pytest.raises(CorruptShardError, match="refused"):
        verify_shard(bad)


def test_lfsim_inspect_reports_such_a_shard_as_corrupt(shard, tmp_path, capsys):
    folder = tmp_path / "data"
    folder.mkdir()
    hostile_copy(shard, folder / "shard-00000.h5", "samples/0/raw", "virtual")
    rc = lfsim_main(["inspect", str(folder)])
    out = capsys.readouterr().out
    assert rc == 1  # inspect's own status for a corrupt shard (docs/reliability.md)
    assert "CORRUPT" in out and "/samples/0/raw is a virtual dataset" in out


def test_the_link_check_at_open_is_cheap(shard, tmp_path):
    """The shard reader checks only the links at open (no dataset opened); each dataset is
    checked as it is read. Both are a small share of what opening and reading costs."""
    import time

    from lfsim.common.hdf5 import dataset_escape

    with h5py.File(shard, "r", locking=False) as f:
        t0 = time.perf_counter()
        for _ in range(20):
            assert find_escape(f, datasets=False) is None
        links = (time.perf_counter() - t0) / 20
        ds = f["samples/0/raw"]
        t0 = time.perf_counter()
        for _ in range(20):
            assert dataset_escape(ds) is None
        per_dataset = (time.perf_counter() - t0) / 20
    assert links < 0.01 and per_dataset < 0.002  # generous: a loaded, shared machine


# --------------------------------------------------------------------------------------------
# white.h5, psf.h5


def _tool_file(path: Path, dataset: str) -> Path:
    with h5py.File(path, "w") as f:
        f[dataset] = np.ones((4, 4), np.float32)
        f.attrs.update({"raw_scale": 1.0, "lens_cell": 0, "config_toml": "", "row0": 0, "col0": 0})
    return path


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("what", ["white", "psf"])
def test_read_white_and_read_psf_refuse_a_file_that_reads_another(tmp_path, kind, what):
    from lfsim.tools.psf import read_psf
    from lfsim.tools.white import read_white

    dataset, reader = ("raw", read_white) if what == "white" else ("psf", read_psf)
    good = _tool_file(tmp_path / "good.h5", dataset)
    reader(good)  # the good one reads
    bad = hostile_copy(good, tmp_path / f"{what}.h5", dataset, kind)
    assert follows(bad, dataset, good)
    with pytest.raises(BadInput) as info:
        reader(bad)
    assert str(info.value).startswith(f"{bad}: /{dataset} {SAYS[kind]} ")
    assert f"other-{what}." in str(info.value)


# --------------------------------------------------------------------------------------------
# outputs named after a camera


@pytest.mark.parametrize("name", ["a/b", "..", ".", "/abs", ""])
def test_only_a_plain_file_name_is_plain(name):
    assert not is_plain_name(name)
    with pytest.raises(BadInput, match="not a plain file name"):
        check_plain_name(name, "--x", "give --out")


def test_plain_names_pass():
    for name in ("tiny", "...h5", "..h5", ".hidden", "a b", "x..y"):
        assert check_plain_name(name, "--x", "give --out") == name


@pytest.mark.parametrize("name", ["../escaped", "sub/dir", ".."])
def test_render_without_out_refuses_a_camera_name_that_leaves_data(
    tmp_path, monkeypatch, capsys, name
):
    work = tmp_path / "work"
    work.mkdir()
    cfg = tmp_path / "cam.toml"
    text = (CONFIGS / "tiny.toml").read_text().replace('name = "tiny"', f"name = {name!r}")
    assert f"name = {name!r}" in text
    cfg.write_text(text)
    monkeypatch.chdir(work)
    rc = lfsim_main(["render", "--config", str(cfg), "--count", "1", "--renderer", "analytic",
                     "--quiet"])  # fmt: skip
    line = one_line(capsys.readouterr().err)
    assert rc == 2
    assert f"--config {cfg}: name: the name {name!r} is not a plain file name" in line
    assert "give --out" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.toml", "work"]
    assert list(work.iterdir()) == []


def test_render_never_reads_a_kept_shard_from_another_file(tmp_path, capsys):
    """A shard in --out that reads another file is refused and left alone (an external link:
    it cannot be told to be this run's), or re-rendered as a damaged shard of this run (a virtual
    raw in a shard whose own attributes are the run's); the other file is never read or
    touched."""
    out = tmp_path / "d"
    argv = ["render", "--config", str(CONFIGS / "tiny.toml"), "--count", "2", "--renderer",
            "analytic", "--out", str(out), "--quiet"]  # fmt: skip
    assert lfsim_main(argv) == 0
    shard = out / "shard-00000.h5"
    good = tmp_path / "good.h5"
    good.write_bytes(shard.read_bytes())
    capsys.readouterr()
    hostile_copy(good, shard, "samples/0/raw", "link", other_dir=tmp_path)
    hostile = shard.read_bytes()
    assert lfsim_main(argv) == 2
    line = one_line(capsys.readouterr().err)
    assert (
        f"{shard}: not a shard of this run" in line and "/samples/0/raw is an external link" in line
    )
    assert shard.read_bytes() == hostile  # left alone
    hostile_copy(good, shard, "samples/0/raw", "virtual", other_dir=tmp_path)
    other = (tmp_path / "other-shard-00000.h5").read_bytes()
    assert lfsim_main(argv) == 0
    assert "/samples/0/raw is a virtual dataset" in capsys.readouterr().err
    verify_shard(shard)  # rendered again: whole, and its own
    assert shard.read_bytes() == good.read_bytes()
    assert (tmp_path / "other-shard-00000.h5").read_bytes() == other
