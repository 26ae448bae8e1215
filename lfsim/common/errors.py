"""What every command of both CLIs shares when things go wrong: exit codes, the error kinds, the
signal policy, and :func:`run_command`, which maps all of them to an exit status and a one-line
message (docs/reliability.md).

Exit status (the same for ``python -m lfsim`` and ``python -m lftrain``):

* 0 :data:`EXIT_OK`;
* 1 :data:`EXIT_ENVIRONMENT`: the machine failed the command (disk full, permission denied,
  read-only folder, I/O error); the message names the file; what was finished stays whole;
* 2 :data:`EXIT_BAD_INPUT`: refused before anything was written (a bad option, config value,
  input file, an output folder held by another run, ...); the message names the option, file
  or field;
* 130 :data:`EXIT_SIGINT` (Ctrl-C) and 143 :data:`EXIT_SIGTERM` (``kill``, a scheduler): stopped
  at once; finished work stays whole and the same command resumes.

This module imports only the standard library and :mod:`lfsim.common.settings` (never mitsuba, drjit or
torch), so both CLIs can use it before loading anything heavy.
"""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from lfsim.common.settings import ConfigError

__all__ = [
    "EXIT_OK",
    "EXIT_ENVIRONMENT",
    "EXIT_BAD_INPUT",
    "EXIT_SIGINT",
    "EXIT_SIGTERM",
    "BadInput",
    "EnvironmentFailure",
    "Terminated",
    "environment_failure",
    "is_environment_error",
    "signal_policy",
    "run_command",
    "nearest_existing",
]

EXIT_OK = 0
#: the environment failed (disk full, permission, read-only folder, I/O error)
EXIT_ENVIRONMENT = 1
#: refused, nothing written (bad option, config, input file)
EXIT_BAD_INPUT = 2
#: stopped by SIGINT (Ctrl-C): 128 + 2, what a shell reports for a process killed by it
EXIT_SIGINT = 130
#: stopped by SIGTERM: 128 + 15
EXIT_SIGTERM = 143

#: errno values that mean the path the user gave does not work (bad input, exit 2) rather than
#: the machine failing (exit 1)
_BAD_PATH_ERRNOS = frozenset(
    {errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.ELOOP, errno.EEXIST}
)


class BadInput(Exception):
    """An argument, file or value that cannot be used; exit status 2, nothing written.

    The message reads after ``PROG: error: `` and names the option or file."""


class EnvironmentFailure(Exception):
    """The environment failed while writing or reading ``path`` (disk full, permission denied,
    read-only file system, I/O error): exit status 1. ``str()`` reads ``PATH: reason``."""

    def __init__(self, path: str | os.PathLike[str], reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.path, self.reason))


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM while :func:`signal_policy` is active (like
    ``KeyboardInterrupt`` for SIGINT: not an ``Exception``, so ``except Exception`` does not
    swallow it, and cleanup in ``finally`` blocks runs)."""

    def __init__(self, signum: int = signal.SIGTERM):
        self.signum = signum
        super().__init__(f"terminated by signal {signum}")


def _strerror(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = str(exc)
    # h5py/HDF5 messages are long "Unable to ... (file write failed: ..., errno = 28, error
    # message = 'No space left on device', ...)": keep the system's words
    if "No space left" in text:
        return "No space left on device"
    return text or type(exc).__name__


def is_environment_error(exc: BaseException) -> bool:
    """Whether ``exc`` is the machine failing (disk full, permission, I/O) rather than bad input:
    an :class:`OSError` whose errno is not one of a bad path (ENOENT, ENOTDIR, EISDIR, ...), or
    an HDF5 ``RuntimeError``/``ValueError`` about a full disk or a failed write."""
    if isinstance(exc, EnvironmentFailure):
        return True
    if isinstance(exc, OSError):
        return exc.errno not in _BAD_PATH_ERRNOS
    if isinstance(exc, RuntimeError | ValueError):
        text = str(exc)
        return "No space left" in text or "write failed" in text or "errno = 28" in text
    return False


def environment_failure(
    exc: BaseException, path: str | os.PathLike[str] | None = None
) -> EnvironmentFailure:
    """``exc`` (an OSError, or h5py's RuntimeError about a full disk) as an
    :class:`EnvironmentFailure` naming ``path`` (default: the file the error names)."""
    if isinstance(exc, EnvironmentFailure):
        return exc
    name = path if path is not None else getattr(exc, "filename", None) or "<unknown file>"
    return EnvironmentFailure(name, _strerror(exc))


# --------------------------------------------------------------------------------------------
# signals


#: the signal a handler of :func:`signal_policy` raised for, while the policy is active
_SIGNALLED: list[int] = []


def _raise_terminated(signum, frame):  # noqa: ARG001 - the signal module's signature
    _SIGNALLED[:] = [signum]
    raise Terminated(signum)


def _raise_interrupt(signum, frame):  # noqa: ARG001 - the signal module's signature
    _SIGNALLED[:] = [signum]
    raise KeyboardInterrupt


def raise_if_signalled() -> None:
    """Raise again a SIGINT / SIGTERM whose exception was swallowed. A signal handler runs
    between any two bytecodes, also inside a finaliser (a weakref callback, ``__del__``), where
    Python prints what it raises as "Exception ignored" and goes on: ``lftrain fit`` trained
    all its epochs after a Ctrl-C that landed there (about 1 run in 5 of its signal test).
    Long loops call this once per step; outside :func:`signal_policy` it does nothing."""
    if _SIGNALLED:
        signum = _SIGNALLED[0]
        raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)


@contextlib.contextmanager
def signal_policy() -> Iterator[None]:
    """Within the block, SIGINT raises ``KeyboardInterrupt`` and SIGTERM raises
    :class:`Terminated` in the main thread, at once (between two Python bytecodes; long
    library calls are batched so that this is well within a second), and a swallowed one is
    raised again by :func:`raise_if_signalled`. The previous handlers are restored afterwards. Outside the main thread (where Python cannot install handlers) the
    block runs unchanged.

    SIGINT is left alone when it is ignored (``SIG_IGN``: a worker process, or a command started
    in the background by a non-interactive shell, which asked for that)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _SIGNALLED.clear()
    old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    old_int = signal.getsignal(signal.SIGINT)
    ours = old_int in (signal.SIG_DFL, signal.default_int_handler)
    if ours:  # KeyboardInterrupt as Python's own handler raises it, remembered
        signal.signal(signal.SIGINT, _raise_interrupt)
    old_hook = sys.unraisablehook

    def hook(unraisable):
        # a signal's exception lost in a finaliser: not printed as "Exception ignored" (with
        # its traceback), as raise_if_signalled raises it again
        if not (_SIGNALLED and isinstance(unraisable.exc_value, KeyboardInterrupt | Terminated)):
            old_hook(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if ours:
            signal.signal(signal.SIGINT, old_int)
        sys.unraisablehook = old_hook
        _SIGNALLED.clear()


# --------------------------------------------------------------------------------------------
# one command


def run_command(
    prog: str,
    func: Callable[[Any], int | None],
    args: Any,
    bad_input: tuple[type[BaseException], ...] = (),
) -> int:
    """Run ``func(args)`` under :func:`signal_policy` and map what it raises to an exit status
    and one line on stderr (no traceback):

    * :class:`lfsim.common.settings.ConfigError`, :class:`BadInput` and the classes in ``bad_input``:
      ``PROG: error: MESSAGE``, 2;
    * :class:`EnvironmentFailure`, and an ``OSError`` (ENOSPC, EACCES, EROFS, EIO, ...) or an
      HDF5 error about a full disk: ``PROG: error: FILE: reason``, 1; an ``OSError`` about a path
      that does not exist or is not a file/folder (ENOENT, ENOTDIR, EISDIR): 2;
    * ``KeyboardInterrupt``: ``PROG: interrupted``, 130; :class:`Terminated`:
      ``PROG: terminated``, 143.

    Returns ``func``'s own status (None counts as 0). Any other exception is a bug and
    propagates with its traceback.
    """
    try:
        with signal_policy():
            status = func(args)
        return EXIT_OK if status is None else int(status)
    except (ConfigError, BadInput, *bad_input) as exc:
        _say(prog, f"error: {exc}")
        return EXIT_BAD_INPUT
    except EnvironmentFailure as exc:
        _say(prog, f"error: {exc}")
        return EXIT_ENVIRONMENT
    except OSError as exc:
        where = exc.filename if exc.filename is not None else "<unknown file>"
        if exc.filename2 is not None:
            where = f"{where} -> {exc.filename2}"
        _say(prog, f"error: {where}: {_strerror(exc)}")
        return EXIT_ENVIRONMENT if is_environment_error(exc) else EXIT_BAD_INPUT
    except (RuntimeError, ValueError) as exc:
        if not is_environment_error(exc):
            raise
        _say(prog, f"error: {_strerror(exc)}")
        return EXIT_ENVIRONMENT
    except KeyboardInterrupt:
        _say(prog, "interrupted")
        return EXIT_SIGINT
    except Terminated:
        _say(prog, "terminated")
        return EXIT_SIGTERM


def _say(prog: str, message: str) -> None:
    try:
        print(f"{prog}: {message}", file=sys.stderr, flush=True)
    except OSError:  # stderr itself gone (a closed pipe): the exit status still says it
        pass


def nearest_existing(path: str | os.PathLike[str]) -> Path:
    """``path`` or its nearest existing ancestor (where free space and permissions are asked)."""
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    return p
