"""Feed a damaged input to a command line and check the policy (docs/reliability.md):

* the exit status is 0 or 2; 1 only for ``lfsim inspect``'s own "a shard is corrupt" (with
  ``CORRUPT: FILE`` on stdout). Never a traceback, never a signal, never a hang (each call
  runs under a timer: in-process a ``SIGALRM`` that raises :class:`Hang`);
* a refusal is one ``PROG: error: ...`` line on stderr that names the damaged file (its path,
  or its name where the command took its folder), and the command left nothing behind: its
  outputs' folder holds what it held before;
* exit 0 (the damage left a valid file: a flipped bit inside image data) leaves whole outputs:
  readable, of the right shapes, finite.
"""

from __future__ import annotations

import contextlib
import json
import shlex
import shutil
import signal
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from tests.helpers import ROOT, run_cli

from .damage import Damage
from .inputs import VIEWS_SHAPE, VOLUME_SHAPE

#: seconds one in-process call may take before it counts as a hang (generous: evaluate takes
#: 5 s alone and ten times that on a machine shared with other jobs)
TIMEOUT_S = 180


class Hang(BaseException):
    """Raised by the timer of :func:`call` (a BaseException: no ``except Exception`` of the
    command swallows it)."""


@dataclass(frozen=True)
class Target:
    """The file a case damages: ``file`` inside the pristine folder ``folder``."""

    kind: str
    folder: str
    file: str


@dataclass(frozen=True)
class Case:
    target: Target
    damage: Damage
    cli: str  # a key of COMMANDS
    slow: bool = False

    def __str__(self) -> str:  # the test id: file kind, damage, command
        return f"{self.target.kind}:{self.damage}:{self.cli}"


#: cli -> command template: {T} the damaged file, {TD} its folder, {OUT} an empty folder for
#: the outputs, {name} a pristine folder (data, run, model, cfg, ...). lfsim or lftrain first.
COMMANDS = {
    "inspect": "lfsim inspect {T}",
    "render-resume": "lfsim render --config {cfg}/tiny.toml --count 4 --samples-per-shard 4 "
    "--renderer analytic --out {TD} --quiet",
    "render": "lfsim render --config {T} --count 1 --renderer analytic --out {OUT}/data --quiet",
    "config": "lfsim config --config {T}",
    "decode": "lftrain decode --input {T} --sample 0 --out {OUT}/views.h5",
    "decode-image": "lftrain decode --input {T} --out {OUT}/views.h5",
    "decode-tif": "lftrain decode --input {T} --config {cfg}/tiny.toml --out {OUT}/views.h5",
    "decode-config": "lftrain decode --input {raw}/frame.tif --config {T} --out {OUT}/views.h5",
    "decode-cal": "lftrain decode --input {data}/shard-00000.h5 --sample 0 --calibration {T} "
    "--out {OUT}/views.h5",
    "decode-dark": "lftrain decode --input {raw}/frame.tif --config {cfg}/tiny.toml --dark {T} "
    "--out {OUT}/views.h5",
    "reconstruct": "lftrain reconstruct --run {run} --input {T} --sample 0 --out {OUT}/vol.h5",
    "reconstruct-image": "lftrain reconstruct --run {run} --input {T} --out {OUT}/vol.h5",
    "reconstruct-cal": "lftrain reconstruct --run {run} --input {data}/shard-00000.h5 --sample 0 "
    "--calibration {T} --out {OUT}/vol.h5",
    "reconstruct-run": "lftrain reconstruct --run {TD} --input {data}/shard-00000.h5 --sample 0 "
    "--out {OUT}/vol.h5",
    "reconstruct-last": "lftrain reconstruct --run {TD} --checkpoint last --input "
    "{data}/shard-00000.h5 --sample 0 --out {OUT}/vol.h5",
    "export": "lftrain export --run {TD} --out {OUT}/model",
    "export-report": "lftrain export --run {run} --report {TD} --out {OUT}/model",
    "evaluate": "lftrain evaluate --run {run} --data {TD} --out {OUT}/report --methods lf-dnn "
    "--noise '' --no-cross-renderer --per-c 1",
    "evaluate-run": "lftrain evaluate --run {TD} --data {data} --out {OUT}/report --methods "
    "lf-dnn --noise '' --no-cross-renderer --per-c 1",
    "fit": "lftrain fit --config {cfg}/fit-tiny.toml --data {TD} --out {OUT}/run --epochs 1 "
    "--quiet",
    "fit-config": "lftrain fit --config {T} --data {data} --out {OUT}/run --epochs 1 --quiet",
    "fit-resume": "lftrain fit --config {cfg}/fit-tiny.toml --data {data} --out {TD} --resume "
    "--epochs 2 --quiet",
    "calibrate": "lftrain calibrate --input {T} --config {cfg}/tiny.toml --out {OUT}/cal.json "
    "--residual-field off",
    "calibrate-config": "lftrain calibrate --input {white}/white.h5 --config {T} --out "
    "{OUT}/cal.json --residual-field off",
    "piv": "lftrain piv --a {T} --b {vol}/b.h5 --out {OUT}/field.h5 --window 4,4,8 --passes 1",
    "piv-pairs": "lftrain piv --input {T} --pair 0 --method truth --out {OUT}/field.h5 "
    "--window 4,4,8 --passes 1",
    "evaluate-flows": "lftrain evaluate --flows {TD} --out {OUT}/report --methods truth "
    "--window 4,4,8 --passes 1 --noise ''",
}

#: where a command's outputs go: its --out under {OUT}, or the damaged file's folder
_WRITES_INTO_TD = {"render-resume", "fit-resume"}


@dataclass
class Result:
    rc: int | str
    out: str
    err: str
    warnings: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        w = "".join(f"\n  warning: {x}" for x in self.warnings)
        return f"exit {self.rc}\n--- stdout\n{self.out[-2000:]}\n--- stderr\n{self.err[-4000:]}{w}"


def argv_of(case: Case, paths: dict[str, Path], work: Path, out: Path) -> list[str]:
    fields = {k: str(v) for k, v in paths.items()}
    fields.update(T=str(work / case.target.file), TD=str(work), OUT=str(out))
    return [a.format(**fields) for a in shlex.split(COMMANDS[case.cli])]


def prepare(case: Case, paths: dict[str, Path], tmp: Path) -> tuple[Path, Path]:
    """A copy of the target's folder with the file damaged, and an empty output folder."""
    work = tmp / case.target.folder
    shutil.copytree(paths[case.target.folder], work)
    case.damage.apply(work / case.target.file)
    out = tmp / "out"
    out.mkdir()
    return work, out


@contextlib.contextmanager
def _timer(seconds: float, what: str):
    def ring(signum, frame):  # noqa: ARG001
        raise Hang(f"{what}: still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def call(argv: list[str], capfd, timeout: float = TIMEOUT_S) -> Result:
    """``python -m lfsim|lftrain ARGV`` in-process (``main(argv)``) under a timer, its stdout and
    stderr captured at the file descriptors (HDF5's own diagnostics included). Warnings are
    recorded, not raised (the suite's filterwarnings=error would turn them into exceptions
    that the command line never sees)."""
    from lfsim.cli import main as lfsim_main
    from lftrain.cli import main as lftrain_main

    main = {"lfsim": lfsim_main, "lftrain": lftrain_main}[argv[0]]
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as seen, _timer(timeout, " ".join(argv)):
        warnings.simplefilter("always")
        rc = run_cli(main, argv[1:])
    out, err = capfd.readouterr()
    return Result(rc, out, err, [f"{w.category.__name__}: {w.message}" for w in seen])


def call_subprocess(argv: list[str], timeout: float = TIMEOUT_S) -> Result:
    """``python -m ARGV`` in a child process (a signal death shows as a negative status)."""
    try:
        p = subprocess.run([sys.executable, "-m", *argv], cwd=ROOT, capture_output=True,
                           text=True, timeout=timeout)  # fmt: skip
    except subprocess.TimeoutExpired as exc:
        return Result("hang", str(exc.stdout or ""), f"timed out after {timeout} s")
    return Result(p.returncode, p.stdout, p.stderr)


def listing(folder: Path) -> dict[str, bytes | None]:
    """Every path under ``folder`` -> its bytes (None for folders)."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}  # fmt: skip


def check(case: Case, res: Result, work: Path, out: Path, before: dict) -> None:
    """The policy (module docstring) for one case; ``before`` is the listing of the folder the
    command writes into, taken before it ran."""
    damaged = work / case.target.file
    where = f"{case}\n{res}"
    assert res.rc in (0, 1, 2), f"exit status {res.rc}: {where}"
    assert "Traceback" not in res.err and "Traceback" not in res.out, f"a traceback: {where}"
    assert "HDF5-DIAG" not in res.err, f"HDF5's diagnostics on stderr: {where}"
    if res.rc == 0:
        check_outputs(case, work, out)
        return
    if case.cli == "inspect" and res.rc == 1:  # inspect's own status: a corrupt shard
        assert f"{damaged}: CORRUPT: " in res.out, f"inspect exit 1 without CORRUPT: {where}"
        return
    assert res.rc == 2, f"exit 1 (the environment) for a damaged input: {where}"
    errors = [line for line in res.err.splitlines() if ": error: " in line]
    assert len(errors) == 1, f"not one error line: {where}"
    assert case.damage.legal or str(damaged) in errors[0], f"the error line does not name {damaged}: {where}"
    writes = work if case.cli in _WRITES_INTO_TD else out
    after = listing(writes)
    if writes is work:  # the lock files may stay (docs/reliability.md: the lock)
        after = {k: v for k, v in after.items() if not k.startswith(".lf")}
        before = {k: v for k, v in before.items() if not k.startswith(".lf")}
    assert after == before, f"left behind: {sorted(set(after) ^ set(before))}: {where}"


def check_outputs(case: Case, work: Path, out: Path) -> None:
    """The outputs of a command that exited 0: whole, readable, of the right shapes."""
    cli = case.cli.split("-")[0]
    if cli == "decode":
        with h5py.File(out / "views.h5", "r") as f:
            views = f["views"][()]
        assert views.shape == VIEWS_SHAPE and np.isfinite(views).all(), case
    elif cli == "reconstruct":
        with h5py.File(out / "vol.h5", "r") as f:
            vol = f["volume"][()]
        assert vol.shape == VOLUME_SHAPE and np.isfinite(vol).all(), case
    elif cli == "piv":
        with h5py.File(out / "field.h5", "r") as f:
            assert len(f) > 0, case
    elif cli == "export":
        from lftrain.lfdnn.checkpoint import load_run_checkpoint

        load_run_checkpoint(out / "model")
    elif cli == "evaluate":
        json.loads((out / "report" / "report.json").read_text())
    elif cli == "fit":
        from lftrain.lfdnn.checkpoint import load_checkpoint

        run = work if case.cli == "fit-resume" else out / "run"
        load_checkpoint(run / "best.pt")
    elif cli == "calibrate":
        from lftrain.data.calibrate import load_calibration

        load_calibration(out / "cal.json")
    elif case.cli == "render":
        from lfsim.data.shards import verify_shard

        for shard in (out / "data").glob("shard-*"):
            verify_shard(shard)
    elif case.cli == "render-resume":
        from lfsim.data.shards import verify_shard

        verify_shard(work / "shard-00000.h5")


def run_case(case: Case, paths: dict[str, Path], tmp: Path, capfd) -> Result:
    work, out = prepare(case, paths, tmp)
    argv = argv_of(case, paths, work, out)
    before = listing(work if case.cli in _WRITES_INTO_TD else out)
    res = call(argv, capfd)
    check(case, res, work, out, before)
    return res
