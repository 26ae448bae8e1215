"""The machine: how many threads the CPU kernels use, its name in words (for reports and
benchmarks), and the memory and disk left (for the up-front estimates of ``lfsim render``;
docs/reliability.md)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from lfsim.common.errors import nearest_existing


def default_threads() -> int:
    """Worker threads for the CPU kernels (analytic tracer, weight matrix): the CPUs this
    process may run on, at most 8 (more gave no speed-up on the numpy kernels)."""
    return max(1, min(len(os.sched_getaffinity(0)), 8))


def machine_name() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {len(os.sched_getaffinity(0))} CPUs available"


def available_memory_bytes() -> int | None:
    """Memory this process can still get, in bytes: the kernel's ``MemAvailable``, lowered to
    what is left under the cgroup (v2 ``memory.max``, v1 ``memory.limit_in_bytes``) when the
    process runs in a limited one; None when neither can be read (not Linux)."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        try:
            limit_text = Path(limit_file).read_text().strip()
            if limit_text == "max":
                continue
            left = int(limit_text) - int(Path(usage_file).read_text().strip())
        except (OSError, ValueError):
            continue
        if left < (1 << 60):  # v1 says "no limit" with a huge number
            avail = left if avail is None else min(avail, left)
    return avail


def free_disk_bytes(path: str | os.PathLike[str]) -> int:
    """Free bytes for an unprivileged writer on the file system that holds ``path`` (or, when it
    does not exist yet, its nearest existing parent)."""
    st = os.statvfs(nearest_existing(path))
    return st.f_bavail * st.f_frsize


def format_bytes(n: float) -> str:
    """``n`` bytes in words: ``1.5 GB`` (decimal units, as ``df -H``)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB", "EB"):
        if abs(n) < 1000 or unit == "EB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.3g} EB"  # pragma: no cover
