"""The code a benchmark compares against: a module of this repository as it was at a git
revision, loaded beside today's (``benchmarks.analytic``, ``.render``, ``.calibrate`` and
``.piv --against`` time or score the old and the new code in one process, so that both see the
same machine and load)."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

__all__ = ["ROOT", "module_at"]

ROOT = Path(__file__).resolve().parents[1]


def module_at(rev: str, path: str) -> types.ModuleType | str:
    """The file ``path`` (e.g. ``"lfsim/analytic.py"``) as of git revision ``rev``, executed as
    a module of its own (named ``<path's dotted name>_at_<rev>``, registered in ``sys.modules``
    because dataclasses look their module up there); it imports today's versions of the other
    modules. Returns a sentence saying why not instead (git missing, not a checkout, revision
    or file unknown), for the caller to print or skip on."""
    what = f"git show {rev}:{path}"
    try:
        src = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:{path}"],
            capture_output=True,
            text=True,
            check=True,
            timeout=60,
        ).stdout
    except FileNotFoundError:
        return "git is not installed"
    except subprocess.CalledProcessError as exc:
        return f"{what} failed: {exc.stderr.strip() or exc}"
    except (OSError, subprocess.SubprocessError) as exc:
        return f"{what} failed: {exc}"
    name = f"{path.removesuffix('.py').replace('/', '_')}_at_{rev}"
    mod = types.ModuleType(name)
    mod.__file__ = f"{path}@{rev}"
    sys.modules[name] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod
