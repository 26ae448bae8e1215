"""The machine: how many threads the CPU kernels use, and its name in words (for reports and
benchmarks)."""

from __future__ import annotations

import os
import platform
from pathlib import Path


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
