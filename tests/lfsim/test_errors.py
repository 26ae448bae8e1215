"""lfsim.common.errors and lfsim.common.io.output_file: exit codes, the signal policy, run_command's mapping of
every error kind to a status and one line, and the one output helper (docs/reliability.md)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from lfsim.common import errors
from lfsim.common.errors import (
    EXIT_BAD_INPUT,
    EXIT_ENVIRONMENT,
    EXIT_OK,
    EXIT_SIGINT,
    EXIT_SIGTERM,
    BadInput,
    EnvironmentFailure,
    Terminated,
    run_command,
)
from lfsim.common.io import check_output, hdf5_bytes, output_file, write_bytes
from lfsim.common.settings import ConfigError
from tests.helpers import ROOT, restore_sigint


def test_exit_codes():
    assert (EXIT_OK, EXIT_ENVIRONMENT, EXIT_BAD_INPUT, EXIT_SIGINT, EXIT_SIGTERM) == (
        0,
        1,
        2,
        130,
        143,
    )


def test_bad_input_is_the_one_class_everywhere():
    from lfsim.cli import common

    assert common.BadInput is BadInput and common.EXIT_BAD_INPUT == 2


def _raiser(exc):
    def func(args):
        raise exc

    return func


class _Mine(Exception):
    pass


@pytest.mark.parametrize(
    "exc, status, words",
    [
        (
            ConfigError("c.toml", "mla.pitch_um", "must be > 0"),
            2,
            ["c.toml: mla.pitch_um: must be > 0"],
        ),
        (BadInput("--count must be > 0"), 2, ["--count must be > 0"]),
        (_Mine("shard.h5: corrupt"), 2, ["shard.h5: corrupt"]),
        (EnvironmentFailure("/d/x.h5", "No space left on device"), 1, ["/d/x.h5", "No space left"]),
        (OSError(errno.ENOSPC, "No space left on device", "/d/y.h5"), 1, ["/d/y.h5", "No space"]),
        (PermissionError(errno.EACCES, "Permission denied", "/ro/z"), 1, ["/ro/z", "Permission"]),
        (OSError(errno.EROFS, "Read-only file system", "/ro/w"), 1, ["/ro/w", "Read-only"]),
        (FileNotFoundError(errno.ENOENT, "No such file or directory", "in.h5"), 2, ["in.h5"]),
        (
            RuntimeError(
                "Can't write data (file write failed: errno = 28, error message = "
                "'No space left on device')"
            ),
            1,
            ["No space left"],
        ),
        (KeyboardInterrupt(), 130, ["prog: interrupted"]),
        (Terminated(), 143, ["prog: terminated"]),
    ],
)
def test_run_command_maps_each_kind(capsys, exc, status, words):
    assert run_command("prog", _raiser(exc), None, bad_input=(_Mine,)) == status
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("prog: ")
    for w in words:
        assert w in err


def test_run_command_returns_the_status_and_lets_bugs_through():
    assert run_command("prog", lambda a: a, 0) == 0
    assert run_command("prog", lambda a: None, 0) == 0
    assert run_command("prog", lambda a: 3, 0) == 3
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        run_command("prog", lambda a: 1 / 0, 0)
    with pytest.raises(RuntimeError):  # a RuntimeError that is no full disk is a bug too
        run_command("prog", _raiser(RuntimeError("boom")), 0)


def test_signal_policy_installs_and_restores_handlers():
    before_term = signal.getsignal(signal.SIGTERM)
    before_int = signal.getsignal(signal.SIGINT)
    seen = {}

    def func(args):
        seen["term"] = signal.getsignal(signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10**6):  # the handler runs at the next bytecode
            pass
        return 0

    assert run_command("prog", func, None) == EXIT_SIGTERM
    assert seen["term"] not in (before_term, signal.SIG_DFL)
    assert signal.getsignal(signal.SIGTERM) == before_term
    assert signal.getsignal(signal.SIGINT) == before_int


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_swallowed_by_a_finaliser_is_raised_again(signum, monkeypatch):
    """A signal whose handler runs inside a finaliser (here a weakref callback) has its
    exception lost (Python prints it as "Exception ignored", with a traceback);
    raise_if_signalled, which long loops call once per step, raises it again (lftrain fit once
    trained all its epochs after such a Ctrl-C), and the policy does not print it. Other lost
    exceptions still reach the previous hook."""
    import weakref

    from lfsim.common.errors import Terminated, raise_if_signalled, signal_policy

    want = KeyboardInterrupt if signum == signal.SIGINT else Terminated
    finished = []

    class Thing:
        pass

    def callback(ref):
        # raise_signal delivers to this thread and runs the Python handler before it returns
        # (os.kill to the process may reach another thread, and the handler then ran at a
        # load-dependent later bytecode: this test failed on a loaded machine). The handler
        # raises in here, and the callback's exception is lost.
        signal.raise_signal(signum)
        finished.append(True)

    printed = []
    monkeypatch.setattr(sys, "unraisablehook", printed.append)
    with signal_policy():
        thing = Thing()
        ref = weakref.ref(thing, callback)
        del thing  # the callback runs now; nothing reaches this frame
        assert ref() is None and not finished
        assert printed == []  # not printed: raised again below
        with pytest.raises(want):
            raise_if_signalled()
        other = Thing()
        keep = weakref.ref(other, lambda r: 1 / 0)  # a bug in a finaliser: still reported
        del other
        assert [type(u.exc_value) for u in printed] == [ZeroDivisionError]
        del keep
    assert sys.unraisablehook == printed.append
    raise_if_signalled()  # the policy ended: nothing pending


def test_environment_failure_names_the_file_and_pickles():
    import pickle

    e = EnvironmentFailure("/x/y.h5", "No space left on device")
    assert str(e) == "/x/y.h5: No space left on device"
    assert str(pickle.loads(pickle.dumps(e))) == str(e)
    f = errors.environment_failure(OSError(errno.ENOSPC, "No space left on device", "/a"))
    assert f.path == "/a"


SCRIPT = textwrap.dedent(
    """
    import sys, time
    from lfsim.common.errors import run_command
    def func(args):
        print("ready", flush=True)
        while True:
            time.sleep(0.01)
    sys.exit(run_command("prog", func, None))
    """
)


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signals_stop_a_command_at_once(sig, status):
    proc = subprocess.Popen(preexec_fn=restore_sigint, args=
        [sys.executable, "-c", SCRIPT], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == status, err
    assert "Traceback" not in err


# --------------------------------------------------------------------------------------------
# output_file


def test_output_file_writes_atomically_and_creates_the_parent(tmp_path):
    path = tmp_path / "a" / "b" / "out.txt"
    with output_file(path) as tmp:
        assert tmp.parent == path.parent and tmp != path
        tmp.write_text("x")
        assert not path.exists()
    assert path.read_text() == "x"
    assert [p.name for p in path.parent.iterdir()] == ["out.txt"]


def test_output_file_refuses_a_folder_its_input_and_a_path_below_a_file(tmp_path):
    with pytest.raises(BadInput, match="is a folder"):
        with output_file(tmp_path, what="--png"):
            pass
    inp = tmp_path / "in.h5"
    inp.write_bytes(b"data")
    with pytest.raises(BadInput, match="own input"):
        check_output(inp, inputs=[inp])
    link = tmp_path / "link.h5"
    link.symlink_to(inp)
    with pytest.raises(BadInput, match="own input"):
        check_output(link, inputs=[inp])
    with pytest.raises(BadInput, match="not a folder"):
        check_output(inp / "x.png")
    assert inp.read_bytes() == b"data"


def test_output_file_leaves_the_old_file_when_the_block_fails(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with output_file(path) as tmp:
            tmp.write_text("new, half")
            raise KeyboardInterrupt
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_output_file_maps_os_and_hdf5_errors_to_environment_failure(tmp_path):
    path = tmp_path / "out.h5"
    with pytest.raises(EnvironmentFailure) as e:
        with output_file(path):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert e.value.path == str(path) and "No space" in e.value.reason
    with pytest.raises(EnvironmentFailure):
        with output_file(path):
            raise RuntimeError("Can't write data (file write failed: errno = 28, error message = "
                               "'No space left on device')")  # fmt: skip
    with pytest.raises(ValueError, match="a bug"):  # not an environment failure: unchanged
        with output_file(path):
            raise ValueError("a bug")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_output_file_in_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(EnvironmentFailure, match="ro"):
            write_bytes(ro / "x.bin", b"1")
    finally:
        ro.chmod(0o700)


def test_hdf5_bytes_round_trip(tmp_path):
    import h5py
    import numpy as np

    data = hdf5_bytes(lambda f: f.create_dataset("a", data=np.arange(3)))
    write_bytes(tmp_path / "a.h5", data)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert f["a"][()].tolist() == [0, 1, 2]


def test_errors_imports_nothing_heavy():
    code = (
        "import sys, lfsim.common.errors, lfsim.common.io; "
        "bad = [m for m in ('mitsuba', 'drjit', 'torch', 'h5py') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
