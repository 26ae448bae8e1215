"""Output helpers shared by every writer: atomic files, so nothing half-written is left behind,
and :func:`output_file`, the one way the CLIs write a file (checks, atomic write, errors that
name the file; docs/reliability.md)."""

from __future__ import annotations

import contextlib
import fcntl
import io
import os
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from lfsim.common.errors import (
    BadInput,
    EnvironmentFailure,
    environment_failure,
    is_environment_error,
)

__all__ = [
    "atomic_output",
    "check_output",
    "output_file",
    "write_bytes",
    "hdf5_bytes",
    "LockHeld",
    "hold_lock",
    "lock_holder",
]


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    The parent directory is created when missing. On any exception the temporary file is
    removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; finished files get the usual mode
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_output(
    path: str | os.PathLike[str],
    *,
    inputs: Sequence[str | os.PathLike[str]] = (),
    what: str = "--out",
) -> Path:
    """Refuse (:class:`BadInput`, naming ``what`` and the path) an output file that cannot be
    one: an existing folder, the command's own input (one of ``inputs``, also through a link),
    or a path below a file. Writes nothing; call it for every output before the work starts,
    so that a bad one is refused before the first is written. Returns ``path`` as a Path."""
    path = Path(path)
    if path.is_dir():
        raise BadInput(f"{what} {path} is a folder, not a file")
    for inp in inputs:
        if inp is not None and Path(inp).exists() and _same_file(path, Path(inp)):
            raise BadInput(f"{what} {path} is the command's own input {inp}: write elsewhere")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise BadInput(f"{what} {path}: {parent} is a file, not a folder")
            break
    return path


@contextlib.contextmanager
def output_file(
    path: str | os.PathLike[str],
    *,
    inputs: Sequence[str | os.PathLike[str]] = (),
    what: str = "--out",
) -> Iterator[Path]:
    """Write one output file: ``with output_file(path) as tmp: <write tmp>``.

    :func:`check_output` first (a folder, the command's own input: :class:`BadInput`); then the
    parent folder is created and the block writes a temporary file beside ``path``, renamed onto
    it only when the block succeeds (:func:`atomic_output`). An ``OSError`` (disk full,
    permission denied, read-only folder) or an HDF5 error about a full disk, from creating the
    folder or inside the block, becomes :class:`EnvironmentFailure` naming ``path``; the
    temporary file is removed and ``path`` is left as it was. Nothing half-written stays.

    h5py writing straight into a file on a full disk can crash the process later (the HDF5
    library keeps a half-closed file): build HDF5 in memory (:func:`hdf5_bytes`) and write the
    bytes (:func:`write_bytes`).
    """
    path = check_output(path, inputs=inputs, what=what)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise environment_failure(exc, exc.filename or path.parent) from None
    try:
        with atomic_output(path) as tmp:
            yield tmp
    except EnvironmentFailure:
        raise
    except (OSError, RuntimeError, ValueError) as exc:
        if isinstance(exc, OSError) or is_environment_error(exc):
            raise environment_failure(exc, path) from None
        raise


def write_bytes(
    path: str | os.PathLike[str],
    data: bytes,
    *,
    inputs: Sequence[str | os.PathLike[str]] = (),
    what: str = "--out",
) -> None:
    """``data`` into ``path`` through :func:`output_file`, flushed to disk (fsync) before the
    rename, so that a full disk is an error here and not a truncated file later."""
    with output_file(path, inputs=inputs, what=what) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def hdf5_bytes(fill: Callable[[Any], None]) -> bytes:
    """An HDF5 file built in memory: ``fill(f)`` gets an open, writable ``h5py.File``; returns
    the file's bytes (for :func:`write_bytes`). Nothing touches the disk."""
    import h5py  # heavy: h5py (this module stays light for both CLIs' error path; test_errors)

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        fill(f)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# locks: one writer per output folder


class LockHeld(BadInput):
    """The lock file is held by another process: ``holder`` says which (``pid 123 on host``)."""

    def __init__(self, lock: Path, holder: str, message: str):
        self.lock = lock
        self.holder = holder
        super().__init__(message)


def lock_holder(lock: str | os.PathLike[str]) -> str | None:
    """Who holds the lock file ``lock`` right now (its text, ``pid N on HOST since ...``), or
    None when nobody does (also when it does not exist)."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
            return text or "a process that did not say its pid (a split part of a run)"
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def hold_lock(
    lock: str | os.PathLike[str], *, shared: bool = False, what: str = "", remove: bool = False
) -> Iterator[Path]:
    """Hold the advisory lock (``flock``) on the file ``lock`` for the block; create the file
    when missing. Exclusive by default: the holder writes ``pid N on HOST since TIME`` into it
    (and clears that on release). ``shared=True`` lets other shared holders in and keeps
    exclusive ones out.

    Refuses at once, never waits: :class:`LockHeld` (a :class:`BadInput`, exit status 2) saying
    who holds it, prefixed by ``what``. The kernel releases a lock when its process dies, so a
    killed run never leaves its folder locked; the file itself stays. ``remove=True``
    (exclusive only) removes it on release instead, for a lock beside an output that must leave
    nothing behind: a holder then checks, once locked, that the path still names the file it
    locked (a file removed by the previous holder between its open and its lock is not the
    lock any more), and opens it again if not. A killed holder's file stays, unlocked.
    """
    lock = Path(lock)
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise environment_failure(exc, lock) from None
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
            holder = holder or "another process (a split part of a run: see its own lock file)"
            os.close(fd)
            raise LockHeld(lock, holder, f"{what}held by {holder} (lock file {lock})") from None
        except BaseException:
            os.close(fd)
            raise
        if not remove or _path_names_fd(lock, fd):
            break
        os.close(fd)
    try:
        if not shared:
            stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime())
            text = f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n"
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, text.encode(), 0)
            except OSError:  # a full disk: the lock holds anyway, only unsigned
                pass
        try:
            yield lock
        finally:
            if not shared:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)
                if remove:  # while still locked: a later holder opens a new file
                    with contextlib.suppress(OSError):
                        lock.unlink()
    finally:
        os.close(fd)


def _path_names_fd(path: Path, fd: int) -> bool:
    """Whether ``path`` still names the open file ``fd`` (same device and inode)."""
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)
