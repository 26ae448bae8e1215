"""The configs and scenes that ship with lfsim (``configs/*.toml``, ``scenes/*.xml``).

In a source checkout (and an editable install) they are the repository's top-level ``configs/``
and ``scenes/`` folders; a wheel carries the same files as package data inside ``lfsim/configs``
and ``lfsim/scenes`` (``setup.py`` maps them). :func:`config_path` finds a config by file name or
by its short name, so ``--config tiny`` works wherever lfsim is installed.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["shipped_dir", "shipped_configs", "config_path", "scene_path"]

_HERE = Path(__file__).resolve().parents[1]  # the lfsim package (this module is lfsim/common/)


def shipped_dir(kind: str) -> Path:
    """The folder of the shipped ``configs`` or ``scenes``: inside the package (a wheel) when
    present, else the source tree's top level."""
    if kind not in ("configs", "scenes"):
        raise ValueError(f"kind must be 'configs' or 'scenes' (got {kind!r})")
    for candidate in (_HERE / kind, _HERE.parent / kind):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"lfsim's shipped {kind} are missing (looked in {_HERE} and {_HERE.parent})")


def shipped_configs() -> dict[str, Path]:
    """Short name (``paper``, ``small``, ``tiny``, ``fit-small`` ...) -> path of each shipped config."""
    return {p.stem: p for p in sorted(shipped_dir("configs").glob("*.toml"))}


def config_path(name_or_path: str | Path) -> Path:
    """A config file: ``name_or_path`` itself when it exists, else the shipped config of that short
    name (``tiny``, ``tiny.toml`` or ``configs/tiny.toml``). A path that is neither is returned
    unchanged, so that the loader reports it as unreadable, naming it."""
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = shipped_configs()
    stem = path.stem if path.suffix == ".toml" else path.name
    relative_to_configs = len(path.parts) == 1 or (len(path.parts) == 2 and path.parts[0] == "configs")
    if relative_to_configs and stem in shipped:
        return shipped[stem]
    return path


def scene_path(name: str) -> Path:
    """The shipped example scene ``scenes/NAME.xml``."""
    path = shipped_dir("scenes") / f"{name}.xml"
    if not path.exists():
        raise FileNotFoundError(f"no shipped scene {name!r} in {path.parent}")
    return path
