"""Issue 16, lfsim side: interruptions, concurrent runs, foreign files, bad values, memory and disk
estimates, a full disk, outputs that are folders (docs/reliability.md).

Signals are sent to real subprocesses; a full disk is a small tmpfs (root only, skipped
otherwise). Every case checks the exit status, the message (it names the option, file or field)
and what is left on disk.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from lfsim.cli import main
from lfsim.common.io import hold_lock
from lfsim.data import shards
from tests.helpers import CONFIGS, ROOT, python_m, restore_sigint
from tests.helpers import run_cli as _run_cli

TINY = str(CONFIGS / "tiny.toml")


def run_cli(argv):
    return _run_cli(main, argv)


def render_args(out, *extra, count=6, k=2, rays=256):
    args = ["render", "--config", TINY, "--count", str(count), "--samples-per-shard", str(k),
            "--out", str(out), "--quiet", *extra]  # fmt: skip
    if "--renderer" not in extra and "--rays" not in extra:
        args += ["--rays", str(rays)]
    return args


def render(out, *extra, **kw):
    return run_cli(render_args(out, *extra, **kw))


def shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted(Path(out).glob("shard-*"))}


def listing(folder):
    return sorted(p.name for p in Path(folder).iterdir()) if Path(folder).exists() else None


# --------------------------------------------------------------------------------------------
# signals: SIGINT and SIGTERM stop a render at once, finished shards whole and resumable

SIG_RAYS = 262144  # ~0.07 s per tiny sample on a 2-core CPU: a run of seconds
#: the CPU variant everywhere (a GPU would finish before the signal; and the reference must be
#: rendered by the same variant as the runs it is compared with)
SIG_VARIANT = ("--variant", "llvm_ad_mono")


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """Uninterrupted runs (in this process) that the resumed ones must equal byte for byte."""
    base = tmp_path_factory.mktemp("reference")
    pytest.importorskip("mitsuba")
    refs = {}
    for k in (2, 40):
        out = base / f"k{k}"
        assert render(out, *SIG_VARIANT, count=40, k=k, rays=SIG_RAYS) == 0
        refs[k] = shard_bytes(out)
    return refs


class _Stderr:
    """Collects a subprocess's stderr in a thread (tqdm writes \\r without newlines)."""

    def __init__(self, proc):
        self.text = ""
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc):
        while True:
            c = proc.stderr.read(1)
            if not c:
                return
            self.text += c

    def join(self):
        self._t.join(timeout=30)


def _interrupt(out, sig, *, k, workers=1, group=False, when="first shard", progress=False):
    cmd = [sys.executable, "-m", "lfsim",
           *render_args(out, *SIG_VARIANT, count=40, k=k, rays=SIG_RAYS),
           "--workers", str(workers)]  # fmt: skip
    if progress:
        cmd.remove("--quiet")
    proc = subprocess.Popen(
        preexec_fn=restore_sigint,
        args=cmd,
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=group,
    )
    err = _Stderr(proc)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if when == "first shard" and list(Path(out).glob("shard-*.h5")):
            break
        if when == "first sample" and re.search(r"\b[1-9]\d*/\d+\b", err.text):
            break
        time.sleep(0.01)
    assert proc.poll() is None, f"the run ended before the signal:\n{err.text}"
    t0 = time.time()
    if group:  # Ctrl-C in a terminal: the whole process group gets it
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    proc.wait(timeout=60)
    elapsed = time.time() - t0
    err.join()
    proc.stderr.close()
    return proc.returncode, elapsed, err.text


@pytest.mark.parametrize(
    "sig, workers, group",
    [
        (signal.SIGINT, 1, False),  # issue 16.1: ignored with the default single worker
        (signal.SIGTERM, 1, False),
        (signal.SIGINT, 2, True),  # Ctrl-C reaches the workers too: they leave it to the parent
        (signal.SIGTERM, 2, False),
    ],
)
def test_a_signal_stops_the_render_at_once_and_it_resumes_identically(
    tmp_path, references, sig, workers, group
):
    out = tmp_path / "run"
    rc, elapsed, err = _interrupt(out, sig, k=2, workers=workers, group=group)
    assert rc == (130 if sig == signal.SIGINT else 143), err
    assert elapsed < 5, f"took {elapsed:.1f} s to stop"
    assert "Traceback" not in err and "resume" in err
    assert not list(out.glob("*.part"))
    done = sorted(out.glob("shard-*.h5"))
    assert 1 <= len(done) < 20
    for f in done:
        assert f.read_bytes() == references[2][f.name]  # finished shards are whole and right
    assert render(out, *SIG_VARIANT, count=40, k=2, rays=SIG_RAYS) == 0  # the same command
    assert shard_bytes(out) == references[2]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_last_shard_left_with_several_workers(tmp_path, references, sig):
    """One shard left is rendered in the main process even with --workers 2, where the
    initialiser that ignored SIGINT used to run (issue 16.1). Here the run is one shard."""
    out = tmp_path / "run"
    rc, elapsed, err = _interrupt(out, sig, k=40, workers=2, when="first sample", progress=True)
    assert rc == (130 if sig == signal.SIGINT else 143), err
    assert elapsed < 5, f"took {elapsed:.1f} s to stop"
    assert not list(out.glob("*.part")) and shard_bytes(out) == {}
    assert render(out, *SIG_VARIANT, count=40, k=40, rays=SIG_RAYS) == 0
    assert shard_bytes(out) == references[40]


def _spawned_workers(pid):
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(k) for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_a_worker_killed_from_outside_stops_the_render_instead_of_hanging(tmp_path, references):
    """A worker killed from outside (rendering or between two shards) breaks the pool: the
    render stops at once (exit 1, a sentence, no traceback, no temporary file), and the same
    command resumes to the reference bytes. (With multiprocessing.Pool, which replaces a dead
    worker and waits for its shard forever, the checks that noticed it still hung about 1 run in
    4 inside pytest.)"""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "lfsim",
           *render_args(out, *SIG_VARIANT, count=40, k=2, rays=SIG_RAYS), "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(
        preexec_fn=restore_sigint, args=cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("shard-*.h5")):
        time.sleep(0.01)
    workers = _spawned_workers(proc.pid)
    assert workers and proc.poll() is None
    os.kill(workers[0], signal.SIGKILL)
    t0 = time.time()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert time.time() - t0 < 10
    assert "worker process died" in err and "Traceback" not in err
    assert not list(out.glob("*.part"))
    assert render(out, *SIG_VARIANT, count=40, k=2, rays=SIG_RAYS) == 0
    assert shard_bytes(out) == references[2]


# --------------------------------------------------------------------------------------------
# one render per folder: the lock


def test_a_second_render_into_a_held_folder_is_refused_at_once(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    with hold_lock(out / ".lfsim-render.lock"):
        t0 = time.time()
        assert render(out) == 2
        assert time.time() - t0 < 5
    err = capsys.readouterr().err
    assert str(out) in err and f"pid {os.getpid()}" in err
    assert listing(out) == [".lfsim-render.lock"]  # nothing written
    assert render(out) == 0  # released: the render goes


def test_two_renders_started_together_never_mix(tmp_path):
    """Issue 16.2: --seed 0 and --seed 1 into one --out at once: one runs, one is refused."""
    out = tmp_path / "run"
    procs = [
        subprocess.Popen(
            preexec_fn=restore_sigint,
            args=[
                sys.executable,
                "-m",
                "lfsim",
                *render_args(out, "--seed", str(seed), count=20, k=2, rays=SIG_RAYS),
            ],
            cwd=ROOT,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for seed in (0, 1)
    ]
    results = [(p.returncode, p.communicate(timeout=120)[1]) for p in procs]
    results = [(p.returncode, err) for p, (_, err) in zip(procs, results, strict=True)]
    codes = sorted(rc for rc, _ in results)
    assert codes in ([0, 2], [0, 0]), results  # [0, 0]: one finished before the other began
    if codes == [0, 2]:
        refused = next(err for rc, err in results if rc == 2)
        assert str(out) in refused and ("pid " in refused or "run.toml" in refused)
    from lfsim.data.dataset import load_run

    _, run = load_run(out)
    for f in out.glob("shard-*.h5"):
        with shards.open_shard(f) as r:
            assert r.root_attrs["master_seed"] == run.seed


def test_split_parts_share_the_folder_and_exclude_an_unsplit_run(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    with (
        hold_lock(out / ".lfsim-render.lock", shared=True),
        hold_lock(out / ".lfsim-render.part-0-of-2.lock"),
    ):
        assert render(out, "--shard-index", "0", "--num-shards", "2") == 2  # the same part
        assert f"pid {os.getpid()}" in capsys.readouterr().err
        assert render(out) == 2  # an unsplit run would render the parts' shards
        assert render(out, "--shard-index", "1", "--num-shards", "2") == 0  # another part: fine
    assert sorted(shard_bytes(out)) == ["shard-00001.h5"]
    assert render(out, "--shard-index", "0", "--num-shards", "2") == 0
    both = shard_bytes(out)
    ref = tmp_path / "ref"
    assert render(ref) == 0
    assert both == shard_bytes(ref)


# --------------------------------------------------------------------------------------------
# the run identity: kept shards must belong to this run; foreign files are left alone


def test_without_run_toml_a_shard_of_another_seed_is_refused_not_kept(tmp_path, capsys):
    out = tmp_path / "run"
    assert render(out) == 0
    before = shard_bytes(out)
    (out / "run.toml").unlink()
    capsys.readouterr()
    assert render(out, "--seed", "7") == 2
    err = capsys.readouterr().err
    assert "shard-00000.h5" in err and "master_seed" in err and "another run" in err
    assert shard_bytes(out) == before and not (out / "run.toml").exists()


def test_a_shard_copied_in_from_another_run_is_refused(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert render(a) == 0
    assert render(b, "--seed", "1") == 0
    shutil.copy(b / "shard-00001.h5", a / "shard-00001.h5")
    capsys.readouterr()
    assert render(a) == 2
    err = capsys.readouterr().err
    assert "shard-00001.h5" in err and "master_seed" in err
    # the same run's shard under another index: its ids and shard_index give it away
    shutil.copy(a / "shard-00000.h5", a / "shard-00001.h5")
    assert render(a) == 2
    assert "shard-00001.h5" in capsys.readouterr().err


@pytest.mark.parametrize(
    "first, second, field",
    [
        (["--rays", "256"], ["--rays", "512"], "rays_per_particle"),
        (["--renderer", "analytic"], ["--rays", "256"], "sampling"),  # the first field to differ
        (["--renderer", "analytic"], ["--renderer", "ptracer", "--rays", "256"], "renderer"),
        ([], ["--concentration", "0.5"], "concentration_ppm"),
        ([], ["--diffraction-nm", "532"], "diffraction_nm"),
        ([], ["--noise", "gaussian:0.01"], "noise"),
    ],
)
def test_a_kept_shard_is_checked_field_by_field(tmp_path, capsys, first, second, field):
    out = tmp_path / "run"
    assert render(out, *first, count=2) == 0
    (out / "run.toml").unlink()
    before = shard_bytes(out)
    capsys.readouterr()
    assert render(out, *second, count=2) == 2
    err = capsys.readouterr().err
    assert "shard-00000.h5" in err and field in err, err
    assert shard_bytes(out) == before


def test_a_kept_shard_of_another_config_is_refused_naming_the_field(tmp_path, capsys):
    out = tmp_path / "run"
    assert render(out, count=2) == 0
    (out / "run.toml").unlink()
    other = tmp_path / "other.toml"
    other.write_text(Path(TINY).read_text().replace("diameter_um = 10.0", "diameter_um = 12.0"))
    capsys.readouterr()
    args = render_args(out, count=2)
    args[args.index("--config") + 1] = str(other)
    assert run_cli(args) == 2
    err = capsys.readouterr().err
    assert "shard-00000.h5" in err and "particles.diameter_um" in err


@pytest.mark.parametrize(
    "name, content",
    [
        ("shard-00000.h5", b"my own notes, not a shard"),
        ("shard-00000.h5", "hdf5"),  # a valid HDF5 file of the user's
        ("shard-00000.exr", b"an EXR in an HDF5 run"),
        ("shard-best.h5", b"a name lftrain would read"),
    ],
)
def test_a_users_file_named_like_a_shard_is_left_alone(tmp_path, capsys, name, content):
    out = tmp_path / "run"
    out.mkdir()
    path = out / name
    if content == "hdf5":
        with h5py.File(path, "w") as f:
            f["data"] = np.arange(3)
    else:
        path.write_bytes(content)
    before = path.read_bytes()
    assert render(out) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "move it away" in err
    assert path.read_bytes() == before
    assert listing(out) == sorted([name, ".lfsim-render.lock"])  # nothing else written


def test_shards_beyond_a_cut_count_are_refused_naming_them(tmp_path, capsys):
    out = tmp_path / "run"
    assert render(out, count=6, k=2) == 0
    before = shard_bytes(out)
    capsys.readouterr()
    assert render(out, count=4, k=2) == 2  # shard 2 lies beyond: lftrain would read it
    err = capsys.readouterr().err
    assert "shard-00002.h5" in err and "--count 4" in err
    assert render(out, count=5, k=2) == 2  # shard 2 holds sample 5, beyond --count 5
    assert "shard-00002.h5" in capsys.readouterr().err
    assert shard_bytes(out) == before
    assert render(out, count=6, k=2) == 0  # the count that made them: all kept
    assert shard_bytes(out) == before


def test_a_short_last_shard_is_completed_when_the_count_grows(tmp_path, capsys):
    out, ref = tmp_path / "run", tmp_path / "ref"
    assert render(out, count=5, k=2) == 0  # shard 2 holds sample 4 only
    assert render(out, count=6, k=2) == 0
    assert "shorter --count" in capsys.readouterr().err
    assert render(ref, count=6, k=2) == 0
    assert shard_bytes(out) == shard_bytes(ref)


def test_run_toml_records_the_identity_and_reads_back(tmp_path):
    import tomllib

    from lfsim.data.dataset import load_run, run_identity

    out = tmp_path / "run"
    assert render(out, count=2) == 0
    data = tomllib.loads((out / "run.toml").read_text())
    cfg, run = load_run(out)
    assert data["identity"] == run_identity(cfg, run)
    assert data["identity"]["seed"] == 0 and data["identity"]["schema_version"] == 1


# --------------------------------------------------------------------------------------------
# exit status 2: refused, nothing written


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--concentration", "inf"], "--concentration"),
        (["--concentration", "nan"], "--concentration"),
        (["--seed", str(2**63)], "--seed"),
        (["--seed", "99999999999999999999"], "--seed"),
        (["--count", str(2**63)], "--count"),
        (["--rays", str(2**30 + 1)], "--rays"),
        (["--num-shards", "0", "--shard-index", "0"], "--num-shards"),
        (["--num-shards", "2", "--shard-index", "-1"], "--shard-index"),
        (["--workers", "0"], "--workers"),
        (["--samples-per-shard", "99999999999999999999"], "--samples-per-shard"),
        (["--concentration", "1e300"], "particles per image"),
        (["--diffraction-nm", "nan"], "--diffraction-nm"),
    ],
)
def test_bad_render_options_exit_2_and_write_nothing(tmp_path, capsys, extra, words):
    out = tmp_path / "out"
    args = render_args(out)
    if "--count" in extra:
        i = args.index("--count")
        del args[i : i + 2]
    assert run_cli([*args, *extra]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not out.exists()


def test_a_camera_name_with_a_newline_is_refused_before_anything_is_written(tmp_path, capsys):
    cfg = tmp_path / "nl.toml"
    cfg.write_text(Path(TINY).read_text().replace('name = "tiny"', 'name = "ti\\nny"'))
    out = tmp_path / "out"
    args = render_args(out)
    args[args.index("--config") + 1] = str(cfg)
    assert run_cli(args) == 2
    err = capsys.readouterr().err
    assert "nl.toml" in err and "name" in err and "control" in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["render", "white", "psf", "config"])
def test_a_config_that_is_not_utf8_is_a_clean_error_naming_the_file(tmp_path, capsys, command):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes(Path(TINY).read_bytes().replace(b'"tiny"', b'"t\xe9"'))
    out = tmp_path / "out.h5"
    argv = {
        "render": render_args(tmp_path / "out"),
        "white": ["white", "--config", TINY, "--out", str(out)],
        "psf": ["psf", "--config", TINY, "--point", "0,0,0", "--out", str(out)],
        "config": ["config", "--config", TINY],
    }[command]
    argv[argv.index("--config") + 1] = str(cfg)
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert "latin1.toml" in err and "UTF-8" in err
    assert listing(tmp_path) == ["latin1.toml"]


def test_settings_objects_validate_for_python_callers_too():
    from lfsim.camera.load import load_config
    from lfsim.common.settings import ConfigError
    from lfsim.data.dataset import RunSettings
    from lfsim.tools.psf import SweepSettings, check_point

    for kwargs, field in (
        (dict(count=1, seed=2**63), "seed"),
        (dict(count=2**63), "count"),
        (dict(count=1, rays_per_particle=2**31), "rays_per_particle"),
        (dict(count=1, concentration_ppm=float("inf")), "concentration_ppm"),
    ):
        with pytest.raises(ConfigError) as e:
            RunSettings(**kwargs).validate()
        assert e.value.field == field
    cfg = load_config(TINY)
    for kwargs, field in (
        (dict(flux=float("inf")), "flux"),
        (dict(flux=float("nan")), "flux"),
        (dict(flux=0.0), "flux"),
        (dict(z=-200.0), "point"),
        (dict(x=float("nan")), "point"),
        (dict(diameter_mm=float("nan")), "diameter_um"),
        (dict(seed=2**63), "seed"),
    ):
        args = dict(x=0.0, y=0.0, z=0.0, diameter_mm=0.01)
        args.update({k: v for k, v in kwargs.items() if k in args})
        rest = {k: v for k, v in kwargs.items() if k not in args}
        with pytest.raises(ConfigError) as e:
            check_point(cfg, args["x"], args["y"], args["z"], args["diameter_mm"], **rest)
        assert e.value.field == field
    sweep = dict(depths_mm=[0.0], positions={"c": (0.0, 0.0)}, rays=[256],
                 samplers=["independent"], image_rays=[])  # fmt: skip
    for change, field in (
        (dict(depths_mm=[float("nan")]), "depths_mm"),
        (dict(image_concentration=float("inf")), "image_concentration"),
        (dict(seed=-1), "seed"),
    ):
        with pytest.raises(ConfigError) as e:
            SweepSettings(**{**sweep, **change}).validate()
        assert e.value.field == field


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--flux", "inf"], "--flux"),
        (["--flux", "nan"], "--flux"),
        (["--flux", "0"], "--flux"),
        (["--diameter-um", "nan"], "--diameter-um"),
        (["--seed", "99999999999999999999"], "--seed"),
        (["--renderer", "mitsuba", "--rays", "inf"], "--rays"),
    ],
)
def test_bad_psf_options_exit_2_and_write_nothing(tmp_path, capsys, extra, words):
    out = tmp_path / "psf.h5"
    argv = ["psf", "--config", TINY, "--point", "0.1,0,0.5", "--out", str(out), *extra]
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert listing(tmp_path) == []


@pytest.mark.parametrize(
    "argv",
    [
        [
            "psf",
            "--config",
            TINY,
            "--point",
            "0,0,0",
            "--out",
            "{tmp}/psf.h5",
            "--png",
            "{tmp}/pics",
        ],
        ["psf", "--config", TINY, "--point", "0,0,0", "--out", "{tmp}/pics"],
        ["white", "--config", TINY, "--out", "{tmp}/w.h5", "--png", "{tmp}/pics"],
        ["white", "--config", TINY, "--out", "{tmp}/w.h5", "--png", "{tmp}/w.h5"],
        ["inspect", "{shards}", "--png", "{tmp}/pics"],
        ["inspect", "{shards}", "--png", "{shards}/shard-00000.h5"],  # its own input
    ],
)
def test_outputs_that_are_folders_or_inputs_exit_2_and_write_nothing(tmp_path, capsys, argv):
    data = tmp_path / "data"
    assert render(data, count=2) == 0
    before = shard_bytes(data)
    (tmp_path / "pics").mkdir()
    argv = [a.format(tmp=tmp_path, shards=data) for a in argv]
    capsys.readouterr()
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert "--png" in err or "--out" in err
    assert "Traceback" not in err
    assert listing(tmp_path) == ["data", "pics"] and listing(tmp_path / "pics") == []
    assert shard_bytes(data) == before


# --------------------------------------------------------------------------------------------
# memory and disk: estimated up front, refused with the figures


def test_a_huge_count_is_refused_up_front_with_the_estimate(tmp_path, capsys):
    out = tmp_path / "out"
    t0 = time.time()
    assert render(out, count=999_999_999_999_999_999) == 2  # issue 16.5: killed for memory
    assert time.time() - t0 < 10
    err = capsys.readouterr().err
    assert "999999999999999999 samples" in err and "free" in err and "--no-space-check" in err
    assert not out.exists()


def test_the_disk_estimate_uses_the_kept_shards_and_can_be_overridden(
    tmp_path, capsys, monkeypatch
):
    from lfsim.common import sysinfo

    out = tmp_path / "out"
    assert render(out, count=2, k=2) == 0
    size = (out / "shard-00000.h5").stat().st_size
    monkeypatch.setattr(sysinfo, "free_disk_bytes", lambda path: 3 * size)  # room for 3 shards
    capsys.readouterr()
    assert render(out, count=10, k=2) == 2  # 4 more shards of that size do not fit
    err = capsys.readouterr().err
    assert "8 samples" in err and "measured" in err
    assert sorted(shard_bytes(out)) == ["shard-00000.h5"]
    assert render(out, count=8, k=2) == 0  # 3 more fit
    assert render(out, count=14, k=2) == 2
    assert render(out, "--no-space-check", count=14, k=2) == 0


@pytest.mark.parametrize("workers", [1, 2])
def test_a_disk_that_fills_during_the_render_stops_it_before_the_next_shard(
    tmp_path, capsys, monkeypatch, workers
):
    """The estimate passes up front; then another writer takes the space. The room is checked
    again before every shard: the render stops (exit 1, naming --out and the figures) before
    it renders a shard that cannot be written, the finished ones whole; freed, it resumes."""
    from lfsim.common import sysinfo

    ref = tmp_path / "ref"
    assert render(ref, count=2, k=2) == 0
    size = (ref / "shard-00000.h5").stat().st_size
    out = tmp_path / "out"

    def filling(path):  # plenty until the first shard is written, then nearly nothing
        return size // 2 if list(out.glob("shard-*.h5")) else 10**12

    monkeypatch.setattr(sysinfo, "free_disk_bytes", filling)
    capsys.readouterr()
    assert render(out, "--workers", str(workers), count=12, k=2) == 1
    err = capsys.readouterr().err
    assert f"{out}: the disk filled during the render:" in err and "resume" in err, err
    assert "Traceback" not in err
    done = sorted(shard_bytes(out))
    assert 1 <= len(done) < 6 and not list(out.glob("*.tmp*")), listing(out)
    for name in done:  # the finished shards are whole
        shards.verify_shard(out / name)
    monkeypatch.setattr(sysinfo, "free_disk_bytes", lambda path: 10**12)
    assert render(out, "--workers", str(workers), count=12, k=2) == 0
    assert len(shard_bytes(out)) == 6


def test_the_memory_estimate_refuses_and_can_be_overridden(tmp_path, capsys, monkeypatch):
    from lfsim.camera.load import load_config
    from lfsim.common import sysinfo
    from lfsim.data.dataset import RunSettings, estimate

    cfg = load_config(TINY)
    small = estimate(cfg, RunSettings(count=2, samples_per_shard=2), 2, []).memory_per_worker
    big = estimate(cfg, RunSettings(count=2000, samples_per_shard=1000), 2, []).memory_per_worker
    assert big - small == pytest.approx(998 * 1.5 * 4 * 201 * 201, rel=0.1)  # the held shard
    monkeypatch.setattr(sysinfo, "available_memory_bytes", lambda: int(1.5 * small))
    out = tmp_path / "out"
    assert render(out, "--workers", "2", count=4, k=2) == 2
    err = capsys.readouterr().err
    assert "memory" in err and "2 worker(s)" in err and "--no-memory-check" in err
    assert not out.exists()
    assert render(out, count=4, k=2) == 0  # one worker fits


# --------------------------------------------------------------------------------------------
# a full disk outside the shard writer: exit 1 naming the file, nothing half-written


@pytest.fixture
def full_disk(tmp_path):
    """A 3 MB tmpfs filled up to its last byte (root only)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)],
                       capture_output=True)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        with open(disk / "filler", "wb", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
            except OSError:
                pass
            try:
                while True:
                    f.write(b"\0")
            except OSError:
                pass
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _assert_clean_failure(rc, err, path, disk):
    assert rc == 1, err
    assert str(path) in err and "No space left" in err
    assert "Traceback" not in err
    assert listing(disk) == ["filler"]  # nothing half-written, no temporary file


@pytest.mark.parametrize("command", ["white", "psf", "white-png", "psf-png"])
def test_full_disk_in_white_and_psf(full_disk, tmp_path, command):
    """Issue 16.6: white segfaulted (139), psf leaked HDF5 tracebacks. In a subprocess, so that
    a crash is seen as one."""
    kind = command.split("-")[0]
    out = full_disk / f"{kind}.h5"
    argv = [kind, "--config", TINY, "--out", str(out)]
    if kind == "psf":
        argv += ["--point", "0.1,0,0.5"]
    path = out
    if command.endswith("png"):  # the .h5 goes elsewhere, the picture onto the full disk
        argv[argv.index("--out") + 1] = str(tmp_path / "x.h5")
        path = full_disk / "pic.png"
        argv += ["--png", str(path)]
    r = python_m("lfsim", *argv, timeout=120)
    _assert_clean_failure(r.returncode, r.stderr, path, full_disk)


def test_full_disk_in_inspect_png(full_disk, tmp_path):
    data = tmp_path / "data"
    assert render(data, count=2) == 0
    path = full_disk / "sample.png"
    r = python_m("lfsim", "inspect", str(data), "--png", str(path), timeout=120)
    _assert_clean_failure(r.returncode, r.stderr, path, full_disk)


def test_full_disk_when_writing_run_toml(full_disk):
    out = full_disk / "run"
    r = python_m("lfsim", *render_args(out), "--no-space-check", timeout=120)
    assert r.returncode == 1, r.stderr
    assert "run.toml" in r.stderr and "No space left" in r.stderr and "Traceback" not in r.stderr
    assert [p for p in listing(out) if not p.startswith(".lfsim-render")] == []


def test_a_full_disk_is_refused_up_front_by_the_estimate(full_disk, capsys):
    out = full_disk / "run"
    assert render(out) == 2
    err = capsys.readouterr().err
    assert "free there" in err and "--no-space-check" in err
    assert listing(full_disk) == ["filler"]


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root")
def test_a_read_only_folder_is_an_environment_failure(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(ro)],
                       capture_output=True)  # fmt: skip
    if r.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        for argv in (
            ["white", "--config", TINY, "--out", str(ro / "w.h5")],
            render_args(ro / "run"),
        ):
            p = subprocess.run([sys.executable, "-m", "lfsim", *argv], cwd=ROOT,
                               capture_output=True, text=True, timeout=120)  # fmt: skip
            assert p.returncode == 1, p.stderr
            assert str(ro) in p.stderr and "read-only" in p.stderr.lower()
            assert "Traceback" not in p.stderr
    finally:
        subprocess.run(["umount", "-l", str(ro)], check=False)


# --------------------------------------------------------------------------------------------
# lfsim psf: no RuntimeWarnings at z = -100 and -200 mm; honest attributes on a lens corner


def test_psf_on_the_front_focal_plane_has_no_runtime_warning(tiny_cam, tmp_path, capsys):
    """z = f - s_o = -100 mm on the tiny camera: the light leaves the main lens collimated and
    every lens focuses it to a point (beta = 0 divided by zero before). The test suite turns
    warnings into errors, so a RuntimeWarning fails here."""
    from lfsim.renderers.analytic import render_psf

    psf = render_psf(tiny_cam, 0.0, 0.0, -100.0, 0.0)
    assert np.isfinite(psf.image).all()
    # one lit pixel per lens: the MLA is 11 x 11 lenses
    assert int((psf.image > 0).sum()) == 121
    st = psf.stats
    assert st.flux_on_sensor + st.flux_off_sensor + st.flux_off_mla == pytest.approx(1.0)
    out = tmp_path / "p.h5"
    assert run_cli(["psf", "--config", TINY, "--point", "0,0,-100", "--out", str(out)]) == 0
    assert "RuntimeWarning" not in capsys.readouterr().err


def test_psf_on_the_main_lens_is_refused(tmp_path, capsys):
    out = tmp_path / "p.h5"
    assert run_cli(["psf", "--config", TINY, "--point", "0,0,-200", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--point" in err and "in front of the main lens" in err
    assert not out.exists()


def test_mitsuba_psf_of_a_point_on_a_lens_corner_is_cropped_from_its_own_image(tmp_path, capsys):
    """Issue 16.9: the crop came from the analytic PSF, so a point whose light the two renderers
    give to different lenses lost 30 % of it, while flux_on_sensor said 1."""
    pytest.importorskip("mitsuba")
    from lfsim.tools.psf import read_psf

    out = tmp_path / "corner.h5"
    argv = ["psf", "--config", TINY, "--point", "0.05,0.05,0", "--renderer", "mitsuba",
            "--diameter-um", "0", "--rays", "65536", "--out", str(out)]  # fmt: skip
    assert run_cli(argv) == 0
    err = capsys.readouterr().err
    f = read_psf(out)
    total = float(f.image.astype(np.float64).sum())
    assert total == pytest.approx(f.attrs["flux_on_sensor"], rel=1e-6)
    assert total == pytest.approx(1.0, abs=1e-6)  # nothing of it is cut away
    on, off_s, off_m = (f.attrs[k] for k in ("flux_on_sensor", "flux_off_sensor", "flux_off_mla"))
    assert on + off_s + off_m == pytest.approx(f.attrs["flux"])
    assert "warning" in err and "exact PSF is dark" in err


def test_a_shard_whose_config_is_not_toml_is_corrupt_not_a_traceback(tmp_path, capsys):
    s = shards.Sample(
        id=0, raw=np.zeros((8, 8), np.float32), particles=np.zeros((0, 5), np.float32), seed=1,
        concentration_ppm=0.1, renderer="analytic", rays_per_particle=0,
    )  # fmt: skip
    path = tmp_path / "shard-00000.h5"
    shards.write_shard(path, [s], config_toml="name = [not toml")
    with pytest.raises(shards.CorruptShardError, match="config_toml is not TOML"):
        shards.verify_shard(path)
    assert run_cli(["inspect", str(path), "--png", str(tmp_path / "x.png")]) == 1
    out = capsys.readouterr()
    assert "CORRUPT" in out.out and "Traceback" not in out.err


@pytest.mark.parametrize("path", ["threads", "bands"])
def test_an_interrupted_analytic_image_does_not_wait_for_its_other_chunks(
    tiny_cam, monkeypatch, path
):
    """render_image runs blocks of particles in threads, at most 2 per thread in flight, or in
    bands of rows over processes (lfsim.renderers.forkpool); on Ctrl-C it does not finish the whole image
    first: the blocks not yet submitted never run (threads), the caller's band stops at once and
    the workers are ended (bands)."""
    from lfsim.renderers import analytic, forkpool

    calls = []
    real = analytic._AlignedField

    def slow(cam, particles, *rows):
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        time.sleep(0.05)
        return real(cam, particles, *rows)

    if path == "threads":
        monkeypatch.setattr(analytic, "BANDS_MIN_BLOCKS", 10**6)
    else:
        forkpool.close()
    monkeypatch.setattr(analytic, "_AlignedField", slow)
    table = np.zeros((60, 5))
    table[:, 4] = 1.0
    t0 = time.time()
    with pytest.raises(KeyboardInterrupt):
        analytic.render_image(tiny_cam, table, chunk=1, threads=2)  # 15 blocks of 4 particles
    assert time.time() - t0 < 1.0
    time.sleep(0.2)
    assert len(calls) <= 4  # the blocks in flight, not the 15
    if path == "bands":
        assert not forkpool._CURRENT  # the interrupted set of workers was ended


def test_inspect_reports_a_folder_that_mixes_runs(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert render(a) == 0
    assert run_cli(["inspect", str(a)]) == 0
    assert render(b, "--seed", "3") == 0
    shutil.copy(b / "shard-00001.h5", a / "shard-00001.h5")  # what lfsim render now refuses
    capsys.readouterr()
    assert run_cli(["inspect", str(a)]) == 1
    err = capsys.readouterr().err
    assert "MIXED" in err and "master_seed 0 vs 3" in err


def test_a_psf_sweep_through_the_main_lens_is_refused_before_rendering(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["psf", "--config", TINY, "--sweep", "--depths=-210:0:10", "--image-rays", "",
            "--out", str(out)]  # fmt: skip
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert "--depths" in err and "in front of the main lens" in err
    assert not out.exists()
