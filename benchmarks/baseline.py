"""The code a benchmark compares against: a module of this repository as it was at a git
revision, loaded beside today's (``benchmarks.analytic``, ``.render``, ``.calibrate`` and
``.piv --against`` time or score the old and the new code in one process, so that both see the
same machine and load)."""

from __future__ import annotations

import re
import subprocess
import sys
import types
from pathlib import Path

__all__ = ["ROOT", "module_at", "today_imports"]

ROOT = Path(__file__).resolve().parents[1]


#: modules that moved into folders (issue 23): old dotted name -> today's
MOVED = {
    f"{pkg}.{mod}": f"{pkg}.{folder}.{mod}"
    for pkg, folders in {
        "lfsim": {
            "common": ("settings", "errors", "io", "units", "sysinfo", "resources", "plots"),
            "camera": ("config", "optics", "grids", "geometry"),
            "fields": ("particles", "flows", "pairs"),
            "renderers": ("scene", "plugins", "mitsuba_env", "render", "analytic", "forkpool", "diffraction"),
            "data": ("noise", "shards", "dataset"),
            "tools": ("psf", "white", "inspect"),
        },
        "lftrain": {
            "common": ("outputs", "plots", "vtk"),
            "data": ("shards", "images", "series", "decode", "calibrate", "targets", "dataset", "synthetic"),
            "lfdnn": ("model", "loss", "settings", "run", "checkpoint", "fit", "distributed", "reconstruct"),
            "methods": ("mart", "weights", "reference"),
            "evaluate": ("metrics", "positions"),
        },
    }.items()
    for folder, mods in folders.items()
    for mod in mods
}
_MOVED_RE = re.compile(r"(?<![\w.])(" + "|".join(map(re.escape, MOVED)) + r")(?!\w)")
_FROM_PKG_RE = re.compile(r"^(\s*)from (lfsim|lftrain) import (\w+)((?: as \w+)?)$", re.M)


def today_imports(src: str) -> str:
    """Old source with its imports of moved modules pointed at where they are today
    (``lfsim.optics`` -> ``lfsim.camera.optics``; ``from lfsim import analytic`` -> ``from
    lfsim.renderers import analytic``), so that code from before the move runs beside today's."""

    def from_pkg(m: re.Match) -> str:
        indent, pkg, name, alias = m.groups()
        parent = MOVED.get(f"{pkg}.{name}", f"{pkg}.{name}").rpartition(".")[0]
        return f"{indent}from {parent} import {name}{alias}"

    return _FROM_PKG_RE.sub(from_pkg, _MOVED_RE.sub(lambda m: MOVED[m.group(1)], src))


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
    src = today_imports(src)
    name = f"{path.removesuffix('.py').replace('/', '_')}_at_{rev}"
    mod = types.ModuleType(name)
    mod.__file__ = f"{path}@{rev}"
    sys.modules[name] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod
