"""Worker processes forked once and kept: a job is a module-level function and its arguments,
sent down a pipe; the workers and their caller share one anonymous memory mapping, where the
workers write what is too big to send back (the analytic tracer's bands of rows,
:func:`lfsim.renderers.analytic.render_image`).

Why processes, and why kept: the analytic tracer is numpy code of many short calls, which hold
the GIL between them, so two threads were slower than one (benchmarks/analytic.py). A child
forked for every image paid ~25 ms of copy-on-write faults on the memory it wrote (~15 % of an
image at C = 0.5) and ~30 ms to fault in a fresh shared mapping; workers kept from one image to
the next pay them once.

Life cycle: the workers start on the first :func:`workers` call that needs them and end when
their caller does (they read the end of their job pipe), on :func:`close`, or when one fails
to answer (the set is then closed and the next call forks a new one). A job that raises is
reported to the caller as a :class:`WorkerError` with the worker's message; the worker keeps
serving. Ctrl-C: a worker dies of it (the caller's own KeyboardInterrupt reports it). Each
worker closes every file descriptor it inherited but its pipes and the standard streams, so
that it never keeps another program's pipe open. Linux/Unix only (``os.fork``)."""

from __future__ import annotations

import atexit
import mmap
import os
import pickle
import signal
import struct
import threading
import warnings
from collections.abc import Callable

__all__ = [
    "WorkerDied",
    "WorkerError",
    "Workers",
    "available",
    "close",
    "cpu_seconds",
    "release",
    "workers",
]

_HEADER = struct.Struct("<Q")


class WorkerError(RuntimeError):
    """A worker's job failed (raised), or the worker died (:class:`WorkerDied`)."""


class WorkerDied(WorkerError):
    """A worker ended before it answered."""


def available() -> bool:
    return hasattr(os, "fork")


def _send(fd: int, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_HEADER.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view) :]


def _read_exactly(fd: int, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = os.read(fd, min(n - got, 1 << 20))
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _recv(fd: int):
    """The next object from ``fd``, or ``EOFError`` where the other end has gone."""
    head = _read_exactly(fd, _HEADER.size)
    if head is None:
        raise EOFError
    body = _read_exactly(fd, _HEADER.unpack(head)[0])
    if body is None:
        raise EOFError
    return pickle.loads(body)


def _serve(jobs: int, results: int, shared: mmap.mmap) -> None:
    """A worker's life: run each job, send its result, until the job pipe ends."""
    # Ctrl-C and SIGTERM end a worker quietly (its caller reports them); an ignored SIGINT
    # (a render worker's) stays ignored
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    keep = {0, 1, 2, jobs, results}
    for name in os.listdir("/proc/self/fd") if os.path.isdir("/proc/self/fd") else ():
        fd = int(name)
        if fd not in keep:
            try:
                os.close(fd)
            except OSError:
                pass
    while True:
        try:
            fn, args = _recv(jobs)
        except EOFError:
            return
        try:
            reply = ("ok", fn(shared, *args))
        except Exception as e:  # noqa: BLE001 - reported to the caller, the worker goes on
            reply = ("error", f"{type(e).__name__}: {e}")
        _send(results, reply)


class Workers:
    """``n`` forked workers sharing ``shared`` (an anonymous mapping of ``nbytes``)."""

    def __init__(self, n: int, nbytes: int):
        self.n = n
        self.shared = mmap.mmap(-1, max(int(nbytes), mmap.PAGESIZE))
        self.procs: list[tuple[int, int, int]] = []  # (pid, job fd, result fd)
        try:
            for _ in range(n):
                job_r, job_w = os.pipe()
                res_r, res_w = os.pipe()
                with warnings.catch_warnings():
                    # Python >= 3.12 warns of fork() in a process with threads (Dr.Jit's,
                    # torch's): a lock another thread holds stays held in the child. A worker
                    # runs only numpy and this module's pipes, and takes none of those locks.
                    warnings.filterwarnings("ignore", ".*fork", DeprecationWarning)
                    pid = os.fork()
                if pid == 0:  # the worker
                    code = 0
                    try:
                        os.close(job_w)
                        os.close(res_r)
                        _serve(job_r, res_w, self.shared)
                    except BaseException:  # noqa: BLE001 - nothing to report it to
                        code = 1
                    finally:
                        os._exit(code)
                os.close(job_r)
                os.close(res_w)
                self.procs.append((pid, job_w, res_r))
        except BaseException:
            self.close()
            raise

    def alive(self) -> bool:
        for pid, _, _ in self.procs:
            try:
                done, _ = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                return False
            if done:
                return False
        return bool(self.procs) or self.n == 0

    def submit(self, i: int, fn: Callable, *args) -> None:
        """Send worker ``i`` the job ``fn(shared, *args)`` (``fn`` a module-level function)."""
        try:
            _send(self.procs[i][1], (fn, args))
        except OSError as e:
            raise WorkerDied(f"worker {i} is gone ({e})") from e

    def result(self, i: int):
        """Worker ``i``'s answer to its job: its value, or :class:`WorkerError`."""
        try:
            kind, value = _recv(self.procs[i][2])
        except (EOFError, OSError) as e:
            raise WorkerDied(f"worker {i} died ({self._reason(i)})") from e
        if kind != "ok":
            raise WorkerError(f"worker {i} failed: {value}")
        return value

    def _reason(self, i: int) -> str:
        pid = self.procs[i][0]
        try:
            done, status = os.waitpid(pid, 0)
        except ChildProcessError:
            return "already reaped"
        self.procs[i] = (-1, self.procs[i][1], self.procs[i][2])
        if os.WIFSIGNALED(status):
            return f"signal {os.WTERMSIG(status)}"
        return f"exit status {os.waitstatus_to_exitcode(status)}"

    def close(self) -> None:
        """End the workers: their pipes closed, each killed and reaped (one may be busy)."""
        for pid, job_w, res_r in self.procs:
            for fd in (job_w, res_r):
                try:
                    os.close(fd)
                except OSError:
                    pass
            if pid > 0:
                try:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                except (ProcessLookupError, ChildProcessError):
                    pass
        self.procs = []


_LOCK = threading.Lock()
_CURRENT: list[Workers] = []
_OWNER_PID = [os.getpid()]


def workers(n: int, nbytes: int) -> Workers | None:
    """The process's set of ``n`` workers with a shared mapping of at least ``nbytes``,
    started (or restarted) as needed; ``None`` where another thread is using them, so the caller
    does the work alone. Release it with :func:`release`."""
    if not _LOCK.acquire(blocking=False):
        return None
    try:
        if _OWNER_PID[0] != os.getpid():  # a forked copy of a process that had workers
            _CURRENT.clear()
            _OWNER_PID[0] = os.getpid()
        cur = _CURRENT[0] if _CURRENT else None
        if cur is None or cur.n != n or len(cur.shared) < nbytes or not cur.alive():
            if cur is not None:
                cur.close()
            _CURRENT[:] = [Workers(n, nbytes)]
        return _CURRENT[0]
    except BaseException:
        _LOCK.release()
        raise


def release(failed: bool = False) -> None:
    """Give the workers back (after :func:`workers`); ``failed``: one of them did not answer as
    it should, so the set is closed and the next call starts a fresh one."""
    try:
        if failed and _CURRENT:
            _CURRENT.pop().close()
    finally:
        _LOCK.release()


def cpu_seconds() -> float:
    """CPU time (user + system) used so far by this process's kept workers, from
    ``/proc/PID/stat`` (0 where there are none or it cannot be read): process CPU clocks do not
    count children that have not exited."""
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for w in list(_CURRENT):
        for pid, _, _ in w.procs:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
    return total


def close() -> None:
    """End this process's workers, if any."""
    with _LOCK:
        if _CURRENT and _OWNER_PID[0] == os.getpid():
            _CURRENT.pop().close()
        _CURRENT.clear()


atexit.register(close)
