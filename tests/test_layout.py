"""The layout of the code itself (issue 14): no import cycles, no private names across modules,
the layering lfsim < lftrain < benchmarks, lftrain importable without Mitsuba, and the optics
core importable without Mitsuba or torch.

The import graph comes from the source (AST), not from running it: every ``import`` and
``from ... import`` counts, at module level or inside functions, except those under
``if TYPE_CHECKING:`` (they never run; with ``from __future__ import annotations`` they serve
annotations only). ``from X import Y`` is an edge to ``X.Y`` when that is a module, else to
``X``. A package's ``__init__`` importing its own submodules is no edge (that is how a package
re-exports), and neither is the import of a module's parent packages that Python performs.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.helpers import ROOT

#: the packages whose modules are checked
PACKAGES = ("lfsim", "lftrain", "benchmarks")
#: what each package may import (the layering; README "Layout")
MAY_IMPORT = {
    "lfsim": {"lfsim"},
    "lftrain": {"lfsim", "lftrain"},
    "benchmarks": {"lfsim", "lftrain", "benchmarks"},
}
#: modules pure optics and geometry live in: numpy only, never Mitsuba or torch
OPTICS_CORE = ("lfsim.camera.config", "lfsim.camera.optics", "lfsim.renderers.analytic", "lfsim.camera.geometry", "lfsim.camera.grids")
MITSUBA = ("mitsuba", "drjit")
TORCH = ("torch",)

# known violations in library code: {module: reason}. Each is xfail(strict=True), so fixing one
# makes its test XPASS and fail: then remove its entry here.
KNOWN_MITSUBA_AT_IMPORT: dict[str, str] = {}


@dataclass(frozen=True)
class Module:
    name: str  # dotted
    path: Path
    is_package: bool  # an __init__.py
    rel: str  # the path relative to the tree's root, for messages


def find_modules(root: Path = ROOT, packages=PACKAGES) -> dict[str, Module]:
    out: dict[str, Module] = {}
    for pkg in packages:
        for p in sorted((root / pkg).rglob("*.py")):
            parts = list(p.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            name = ".".join(parts)
            out[name] = Module(name, p, is_pkg, p.relative_to(root).as_posix())
    return out


@dataclass(frozen=True)
class Import:
    line: int
    module: str  # the module named after ``import`` / ``from`` (relative ones resolved)
    name: str | None  # the name after ``from X import``; None for ``import X``


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                for stmt in node.body:
                    skip.update(id(n) for n in ast.walk(stmt))
    return skip


def imports_of(mod: Module, *, type_only: bool = False) -> list[Import]:
    """Every import in a module's source that runs (all but ``if TYPE_CHECKING:`` blocks), and
    with ``type_only`` those too."""
    tree = ast.parse(mod.path.read_text(encoding="utf-8"), str(mod.path))
    skip = set() if type_only else _type_checking_nodes(tree)
    package = mod.name if mod.is_package else mod.name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.extend(Import(node.lineno, a.name, None) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.extend(Import(node.lineno, target, a.name) for a in node.names)
    return sorted(out, key=lambda i: (i.line, i.module, i.name or ""))


def import_graph(mods: dict[str, Module], *, type_only: bool = False) -> dict[str, dict[str, int]]:
    """{importer: {imported module: first line}} among ``mods`` (``type_only``: counting the
    imports under ``if TYPE_CHECKING:`` too)."""
    edges: dict[str, dict[str, int]] = {m: {} for m in mods}
    for m, mod in mods.items():
        for imp in imports_of(mod, type_only=type_only):
            sub = f"{imp.module}.{imp.name}" if imp.name else None
            target = sub if sub in mods else imp.module if imp.module in mods else None
            if target is None or target == m:
                continue
            if mod.is_package and target.startswith(m + "."):
                continue  # a package's __init__ importing its own submodules
            edges[m].setdefault(target, imp.line)
    return edges


def cycles(edges: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # recursion depth <= number of modules (~70)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def describe_cycle(comp: list[str], edges: dict[str, dict[str, int]], mods) -> str:
    lines = [" <-> ".join(comp)]
    for a in comp:
        for b, line in sorted(edges[a].items()):
            if b in comp:
                lines.append(f"  {mods[a].rel}:{line}: {a} imports {b}")
    return "\n".join(lines)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports(mods: dict[str, Module]) -> list[tuple[str, str, str]]:
    """(importer, "FILE:LINE", "module.name") for every private name one module takes from
    another: ``from lfsim.x import _y``, ``import lfsim._x``, or ``x._y`` on an imported module."""
    found = []
    for m, mod in mods.items():
        where = mod.rel
        aliases: dict[str, str] = {}  # local name -> our module it is bound to
        for imp in imports_of(mod):
            if imp.module.split(".")[0] not in PACKAGES:
                continue
            if any(_private(p) for p in imp.module.split(".")):
                found.append((m, f"{where}:{imp.line}", imp.module))
            if imp.name is None:
                aliases[imp.module.split(".")[0]] = imp.module.split(".")[0]
                continue
            sub = f"{imp.module}.{imp.name}"
            if sub in mods:
                aliases[imp.name] = sub
            elif _private(imp.name) and imp.module != m:
                found.append((m, f"{where}:{imp.line}", sub))
        # ``import a.b as c`` binds c to a.b
        tree = ast.parse(mod.path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname and a.name.split(".")[0] in PACKAGES:
                        aliases[a.asname] = a.name
            if isinstance(node, ast.ImportFrom):
                for a in node.names:
                    if a.asname and f"{node.module}.{a.name}" in mods:
                        aliases[a.asname] = f"{node.module}.{a.name}"
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and _private(node.attr)):
                continue
            chain, v = [], node.value
            while isinstance(v, ast.Attribute):
                chain.append(v.attr)
                v = v.value
            if isinstance(v, ast.Name) and v.id in aliases:
                owner = ".".join([aliases[v.id], *reversed(chain)])
                if owner != m:
                    found.append((m, f"{where}:{node.lineno}", f"{owner}.{node.attr}"))
    return sorted(found)


MODULES = find_modules()
EDGES = import_graph(MODULES)
ALL_EDGES = import_graph(MODULES, type_only=True)

#: each package's folders in pipeline order (README "Layout"): a module imports only from its own
#: folder and the folders before it; ``None`` is the package's own ``__init__`` / ``__main__``
LAYERS = {
    "lfsim": ("common", "camera", "fields", "renderers", "data", "tools", "cli", None),
    "lftrain": ("common", "data", "lfdnn", "methods", "evaluate", "piv", "cli", None),
}


def layer_of(name: str) -> tuple[str, int] | None:
    """(package, rank of its folder in :data:`LAYERS`) of a dotted module name."""
    parts = name.split(".")
    if parts[0] not in LAYERS:
        return None
    order = LAYERS[parts[0]]
    folder = parts[1] if len(parts) > 1 and parts[1] in order else None
    if len(parts) > 1 and folder is None and parts[1] != "__main__":
        raise AssertionError(f"{name} is in no folder of LAYERS[{parts[0]!r}]")
    return parts[0], order.index(folder)


def upward_imports(edges: dict[str, dict[str, int]], mods) -> list[str]:
    """'FILE:LINE: a imports b' for every import of a later folder of the same package."""
    bad = []
    for a, targets in edges.items():
        la = layer_of(a)
        for b, line in targets.items():
            lb = layer_of(b)
            if la and lb and la[0] == lb[0] and lb[1] > la[1]:
                bad.append(f"{mods[a].rel}:{line}: {a} imports {b}")
    return sorted(bad)


# --------------------------------------------------------------------------------------------
# the checkers on made-up code (a checker that never fires proves nothing)


def _fake_tree(tmp_path: Path, files: dict[str, str]) -> dict[str, Module]:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return find_modules(tmp_path, ("lfsim",))


def test_checkers_find_what_they_should(tmp_path):
    mods = _fake_tree(
        tmp_path,
        {
            "lfsim/__init__.py": "from . import a\nfrom lfsim import b\n",
            "lfsim/a.py": "def f():\n    from lfsim.b import g\n",
            "lfsim/b.py": "from .sub import c\nimport lfsim.a as A\nA._hidden\n",
            "lfsim/sub/__init__.py": "",
            "lfsim/sub/c.py": (
                "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from lfsim import d\n"
                "from lfsim.a import _secret\nfrom lfsim import b\n"
            ),
            "lfsim/d.py": "from lfsim.sub import c\n",
        },
    )
    edges = import_graph(mods)
    assert edges["lfsim"] == {}  # its own submodules
    assert edges["lfsim.a"] == {"lfsim.b": 2}  # inside a function counts
    assert edges["lfsim.sub.c"] == {"lfsim.a": 4, "lfsim.b": 5}  # TYPE_CHECKING does not
    assert cycles(edges) == [["lfsim.a", "lfsim.b", "lfsim.sub.c"]]
    assert [(m, what) for m, _, what in private_imports(mods)] == [
        ("lfsim.b", "lfsim.a._hidden"),
        ("lfsim.sub.c", "lfsim.a._secret"),
    ]


def test_graph_is_not_empty():
    assert {"lfsim.camera.config", "lftrain.data.decode", "lftrain.cli.fit"} <= set(MODULES)
    assert "lftrain.lfdnn.fit" in EDGES["lftrain.cli.fit"]  # a function-level import (torch)
    assert sum(map(len, EDGES.values())) > 100


# --------------------------------------------------------------------------------------------
# (a) no import cycles


def test_no_import_cycles():
    found = cycles(EDGES)
    assert not found, "import cycles:\n" + "\n".join(
        describe_cycle(c, EDGES, MODULES) for c in found
    )


def test_no_import_cycles_counting_type_only_imports():
    """Not even an annotation closes a circle (issue 23: the config and the optics it describes)."""
    found = cycles(ALL_EDGES)
    assert not found, "import cycles:\n" + "\n".join(
        describe_cycle(c, ALL_EDGES, MODULES) for c in found
    )


def test_folders_follow_the_pipeline():
    """Every module is in a folder of :data:`LAYERS` and imports nothing from a later folder."""
    for name in MODULES:
        layer_of(name)  # raises for a module in no folder
    bad = upward_imports(ALL_EDGES, MODULES)
    assert not bad, "imports that point back up the layers:\n" + "\n".join(bad)


def test_layer_checker_finds_an_upward_import(tmp_path):
    mods = _fake_tree(
        tmp_path,
        {
            "lfsim/__init__.py": "",
            "lfsim/camera/__init__.py": "",
            "lfsim/camera/config.py": "from lfsim.data.shards import x\n",
            "lfsim/data/__init__.py": "",
            "lfsim/data/shards.py": "from lfsim.camera.config import y\n",
        },
    )
    assert upward_imports(import_graph(mods), mods) == [
        "lfsim/camera/config.py:1: lfsim.camera.config imports lfsim.data.shards"
    ]


def test_layering():
    """lfsim imports neither lftrain nor benchmarks; lftrain does not import benchmarks."""
    bad = [
        f"{MODULES[a].rel}:{line}: {a} imports {b}"
        for a, targets in EDGES.items()
        for b, line in targets.items()
        if b.split(".")[0] not in MAY_IMPORT[a.split(".")[0]]
    ]
    assert not bad, "\n".join(bad)


# --------------------------------------------------------------------------------------------
# (b) no private names across modules


def test_no_private_names_across_modules():
    found = private_imports(MODULES)
    assert not found, "private names used across modules:\n" + "\n".join(
        f"  {where}: {m} uses {what}" for m, where, what in found
    )


# --------------------------------------------------------------------------------------------
# (c), (d) what importing a module loads, in fresh interpreters

_SCAN = r"""
import importlib, json, sys
banned = tuple(sys.argv[1].split(","))
for name in sys.argv[2:]:
    importlib.import_module(name)
    loaded = sorted({k.split(".")[0] for k in sys.modules} & set(banned))
    print(json.dumps({"module": name, "loaded": loaded}), flush=True)
    if loaded:
        break
"""


def _import_scan(names: list[str], banned: tuple[str, ...]) -> dict[str, list[str]]:
    """{module: banned top-level packages loaded by importing it}.

    One interpreter imports the modules one after the other while nothing banned is loaded:
    a module imported there runs exactly the imports it would run in a fresh interpreter that
    lacks what is already cached, and everything cached was imported without loading a banned
    package. At the first module that loads one, the scan restarts with a fresh interpreter
    for the rest. (Blind only to an import that depends on what else is in ``sys.modules``.)
    """
    result: dict[str, list[str]] = {}
    todo = list(names)
    while todo:
        proc = subprocess.run(
            [sys.executable, "-c", _SCAN, ",".join(banned), *todo],
            capture_output=True, text=True, cwd=ROOT, timeout=300,
        )  # fmt: skip
        done = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
        assert proc.returncode == 0, f"importing {todo[len(done)]} failed:\n{proc.stderr[-3000:]}"
        for d in done:
            result[d["module"]] = d["loaded"]
        todo = todo[len(done) :]
    return result


def _fresh_import(name: str) -> list[str]:
    code = (
        "import importlib, json, sys; importlib.import_module(sys.argv[1]); "
        "print(json.dumps(sorted({k.split('.')[0] for k in sys.modules})))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, name], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.splitlines()[-1])


def test_import_scan_finds_and_restarts():
    """The scanner reports the module that loads a banned package and goes on, fresh, after it."""
    scan = _import_scan(["lfsim.common.units", "lfsim.data.shards", "lfsim.camera.grids"], ("h5py",))
    assert scan == {"lfsim.common.units": [], "lfsim.data.shards": ["h5py"], "lfsim.camera.grids": []}


LFTRAIN_MODULES = sorted(m for m in MODULES if m.split(".")[0] == "lftrain" and "__main__" not in m)


def test_lftrain_package_imports_without_mitsuba():
    loaded = _fresh_import("lftrain")
    assert not set(loaded) & set(MITSUBA + TORCH), loaded


def test_lftrain_modules_import_without_mitsuba():
    """(c): no lftrain module needs Mitsuba at import time (renders go through lfsim, which
    imports it when a render starts)."""
    scan = _import_scan(LFTRAIN_MODULES, MITSUBA)
    assert sorted(scan) == LFTRAIN_MODULES
    bad = {m: v for m, v in scan.items() if v and m not in KNOWN_MITSUBA_AT_IMPORT}
    assert not bad, f"lftrain modules that import {'/'.join(MITSUBA)} at import time: {bad}"


@pytest.mark.slow
@pytest.mark.parametrize("name", LFTRAIN_MODULES)
def test_lftrain_module_imports_without_mitsuba_fresh(name):
    """(c) again, one fresh interpreter per module (``-m slow``; about 1 s each)."""
    loaded = set(_fresh_import(name)) & set(MITSUBA)
    if name in KNOWN_MITSUBA_AT_IMPORT:
        pytest.xfail(KNOWN_MITSUBA_AT_IMPORT[name])
    assert not loaded


@pytest.mark.parametrize("name", OPTICS_CORE)
def test_optics_core_imports_neither_mitsuba_nor_torch(name):
    """(d): config, optics, analytic, geometry and grids are numpy only."""
    loaded = set(_fresh_import(name))
    assert not loaded & set(MITSUBA + TORCH), sorted(loaded & set(MITSUBA + TORCH))


# --------------------------------------------------------------------------------------------
# (e) function-local imports only where the import is heavy or optional, and saying which

#: what a kept function-local import says, on its line or on the comment line just above its
#: group of imports: ``# heavy: torch`` (what it would load at import time) or ``# optional: ...``
DEFERRED_MARKS = ("# heavy:", "# optional:")


def unexplained_local_imports(mods: dict[str, Module]) -> list[str]:
    """'FILE:LINE: import' for every import inside a function that neither its own line nor the
    comment line above its run of imports explains (:data:`DEFERRED_MARKS`)."""
    bad = []
    for mod in mods.values():
        lines = mod.path.read_text(encoding="utf-8").splitlines()
        tree = ast.parse("\n".join(lines))
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                if not isinstance(node, ast.Import | ast.ImportFrom):
                    continue
                if any(m in " ".join(lines[node.lineno - 1 : node.end_lineno]) for m in DEFERRED_MARKS):
                    continue
                i = node.lineno - 2  # walk up over the imports (and blank lines) of its group
                while i >= 0 and (
                    not lines[i].strip()
                    or lines[i].lstrip().startswith(("import ", "from ", ")"))
                    or lines[i].startswith(" " * (node.col_offset + 4))
                ):
                    i -= 1
                if i >= 0 and any(m in lines[i] for m in DEFERRED_MARKS):
                    continue
                bad.append(f"{mod.rel}:{node.lineno}: {lines[node.lineno - 1].strip()}")
    return sorted(bad)


def test_local_import_checker(tmp_path):
    mods = _fake_tree(
        tmp_path,
        {
            "lfsim/__init__.py": "",
            "lfsim/a.py": (
                "def f():\n"
                "    import json\n"  # unexplained
                "    import torch  # heavy: torch\n"
                "\n"
                "def g():\n"
                "    # heavy: Mitsuba\n"
                "    import mitsuba\n"
                "\n"
                "    from lfsim.b import (\n"
                "        c,\n"
                "    )\n"
                "    x = 1\n"
                "    from lfsim.b import d\n"  # a new group: unexplained
            ),
        },
    )
    assert unexplained_local_imports(mods) == [
        "lfsim/a.py:13: from lfsim.b import d",
        "lfsim/a.py:2: import json",
    ]


def test_function_local_imports_are_heavy_or_optional():
    """Issue 23: an import inside a function is kept only where the module is heavy (torch,
    Mitsuba, matplotlib, ... : importing it at the top would load that for every command) or
    optional, and says which; everything else is imported at the top of its module."""
    found = unexplained_local_imports({k: v for k, v in MODULES.items() if k.split(".")[0] != "benchmarks"})
    assert not found, f"{len(found)} function-local imports without '# heavy: ...' or '# optional: ...':\n" + "\n".join(found)
