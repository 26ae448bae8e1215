"""Configuration: frozen dataclasses loaded from TOML, validated once.

Every error names the file and the dotted field (``mla.pitch_um``) and is raised as
:class:`ConfigError`; command-line tools turn it into exit status 2 before writing anything.
Consistency between fields (MLA vs sensor, volume vs MLA, f-numbers) is checked by
:func:`lfsim.optics.check_consistency`, which :func:`load_config` calls.

Units: lengths in mm unless the name says otherwise (``pitch_um``, ``pixel_um``).
Derived quantities (s_o, s_i, aperture, sub-image pitch, ...) are never stored here: they live in
:mod:`lfsim.optics`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import tomllib
import typing
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "ConfigError",
    "ConfigWarning",
    "MainLens",
    "MLA",
    "Sensor",
    "Volume",
    "Particles",
    "Config",
    "load_config",
    "parse_config",
    "to_toml",
    "printed_warnings",
]


class ConfigError(ValueError):
    """A config that cannot be used. ``str()`` reads ``FILE: FIELD: message``."""

    def __init__(self, source: str | Path | None, field_path: str, message: str):
        self.source = str(source) if source is not None else "<config>"
        self.field = field_path
        self.message = message
        super().__init__(f"{self.source}: {field_path}: {message}")


class ConfigWarning(UserWarning):
    """A config that works but wastes pixels or mixes light between sub-images."""


def _positive(**kw: Any) -> Any:
    """Field metadata: the value (or every element) must be > 0."""
    return field(metadata={"check": "positive"}, **kw)


@dataclass(frozen=True)
class MainLens:
    """Thin main lens (paper Table 2)."""

    focal_length_mm: float = _positive()
    f_number: float = _positive()
    #: lateral magnification M of the focal plane onto the MLA; < 0 (real, inverted image)
    magnification: float = -1.0


@dataclass(frozen=True)
class MLA:
    """Square microlenses on a square grid, centred on the optical axis."""

    pitch_um: float = _positive()
    focal_length_um: float = _positive()
    #: number of lenses along x (columns) and y (rows); odd, so a lens sits on the axis
    lenses: tuple[int, int] = _positive()


@dataclass(frozen=True)
class Sensor:
    """Pixel grid one microlens focal length behind the MLA (unfocused plenoptic 1.0)."""

    pixel_um: float = _positive()
    #: pixels along x (columns) and y (rows)
    pixels: tuple[int, int] = _positive()


@dataclass(frozen=True)
class Volume:
    """Measurement volume centred on the axis and on the focal plane (z = 0)."""

    #: extent along x, y and z (depth)
    size_mm: tuple[float, float, float] = _positive()
    voxel_um: float = _positive(default=100.0)


@dataclass(frozen=True)
class Particles:
    """Random tracer-particle fields (see :mod:`lfsim.particles`)."""

    #: seeding concentrations C (particles per microlens, ppm) a dataset cycles over
    concentration_ppm: tuple[float, ...] = _positive(
        default=(0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    )
    #: particle diameter (the median when log-normal); 0 only for ideal points in tests
    diameter_um: float = 10.0
    diameter_distribution: Literal["fixed", "lognormal"] = "fixed"
    #: standard deviation of ln(diameter) when log-normal
    diameter_sigma: float = 0.0
    #: depth profile of the laser illumination
    illumination: Literal["tophat", "gaussian"] = "tophat"
    #: standard deviation of the Gaussian depth profile
    illumination_sigma_mm: float = 2.0


@dataclass(frozen=True)
class Config:
    """A whole camera + volume + particle description, as loaded from one TOML file."""

    main_lens: MainLens
    mla: MLA
    sensor: Sensor
    volume: Volume
    particles: Particles = Particles()
    name: str = ""
    #: the file it came from (not a TOML key); used in error messages
    source: str = field(default="", compare=False, metadata={"internal": True})


# --------------------------------------------------------------------------------------------
# schema-driven parsing


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        plural = {float: "numbers", int: "integers", str: "strings"}.get(args[0], str(args[0]))
        return f"a list of {len(args)} {plural}"
    return {float: "a number", int: "an integer", str: "a string"}.get(tp, str(tp))


def _coerce(value: Any, tp: Any, path: str, src: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it in canonical form."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(src, path, f"must be one of {_type_name(tp)} (got {value!r})")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(src, path, f"must be {_type_name(tp)} (got {value!r})")
        if len(args) == 2 and args[1] is Ellipsis:
            if len(value) == 0:
                raise ConfigError(src, path, "must not be empty")
            return tuple(_coerce(v, args[0], f"{path}[{i}]", src) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(
                src, path, f"must be {_type_name(tp)} (got {len(value)} values: {value!r})"
            )
        return tuple(
            _coerce(v, a, f"{path}[{i}]", src)
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(src, path, f"must be a number (got {value!r})")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(src, path, f"must be finite (got {value!r})")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(src, path, f"must be an integer (got {value!r})")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(src, path, f"must be a string (got {value!r})")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path, src)
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # pragma: no cover


def _check_positive(value: Any, path: str, src: str) -> None:
    values = value if isinstance(value, tuple) else (value,)
    for i, v in enumerate(values):
        if not v > 0:
            where = f"{path}[{i}]" if isinstance(value, tuple) else path
            raise ConfigError(src, where, f"must be > 0 (got {v!r})")


def _build(cls: type, data: Any, path: str, src: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(src, path or "<root>", f"must be a table (got {data!r})")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    prefix = f"{path}." if path else ""
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            src, prefix + unknown[0], f"unknown key (known: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    for name, f in fields.items():
        fpath = prefix + name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(src, fpath, "missing (required)")
            continue
        value = _coerce(data[name], hints[name], fpath, src)
        if f.metadata.get("check") == "positive":
            _check_positive(value, fpath, src)
        kwargs[name] = value
    return cls(**kwargs)


def _check_fields(cfg: Config, src: str) -> None:
    """Per-field rules the schema cannot express."""
    if cfg.main_lens.magnification >= 0:
        raise ConfigError(
            src,
            "main_lens.magnification",
            f"must be < 0: a thin lens forms a real, inverted image (got {cfg.main_lens.magnification})",
        )
    for i, n in enumerate(cfg.mla.lenses):
        if n % 2 == 0:
            raise ConfigError(
                src,
                f"mla.lenses[{i}]",
                f"must be odd so that a lens is centred on the axis (got {n})",
            )
    p = cfg.particles
    if p.diameter_um < 0:
        raise ConfigError(src, "particles.diameter_um", f"must be >= 0 (got {p.diameter_um})")
    if p.diameter_sigma < 0:
        raise ConfigError(src, "particles.diameter_sigma", f"must be >= 0 (got {p.diameter_sigma})")
    if p.diameter_distribution == "lognormal" and p.diameter_um == 0:
        raise ConfigError(src, "particles.diameter_um", "must be > 0 for a log-normal distribution")
    if p.illumination == "gaussian" and not p.illumination_sigma_mm > 0:
        raise ConfigError(
            src, "particles.illumination_sigma_mm", f"must be > 0 (got {p.illumination_sigma_mm})"
        )


def parse_config(data: dict[str, Any], source: str | Path | None = None) -> Config:
    """Build and validate a :class:`Config` from a parsed TOML table.

    Raises :class:`ConfigError` naming ``source`` and the offending field; emits
    :class:`ConfigWarning` for an f-number mismatch.
    """
    from lfsim.optics import check_consistency  # optics builds on config

    src = str(source) if source is not None else "<config>"
    cfg = _build(Config, data, "", src)
    cfg = dataclasses.replace(cfg, source=src)
    _check_fields(cfg, src)
    check_consistency(cfg)
    return cfg


@contextlib.contextmanager
def printed_warnings(prog: str) -> Iterator[None]:
    """Run the block with warnings recorded, then print them as ``PROG: warning: ...`` (how the
    command-line tools report an f-number mismatch without a traceback)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConfigWarning)
        yield
    for w in caught:
        print(f"{prog}: warning: {w.message}", file=sys.stderr)


def load_config(path: str | Path) -> Config:
    """Read a TOML config file; see :func:`parse_config`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "<file>", f"cannot read: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<toml>", f"invalid TOML: {exc}") from None
    return parse_config(data, path)


# --------------------------------------------------------------------------------------------
# writing back (resolved configs are saved beside every output, as TOML)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")  # pragma: no cover


def to_toml(cfg: Config) -> str:
    """The resolved config (every default filled in) as TOML that :func:`parse_config` reads back."""
    lines: list[str] = []
    if cfg.name:
        lines.append(f"name = {_toml_value(cfg.name)}")
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(value):
            continue
        lines.append(f"\n[{f.name}]")
        for sub in dataclasses.fields(value):
            lines.append(f"{sub.name} = {_toml_value(getattr(value, sub.name))}")
    return "\n".join(lines).lstrip("\n") + "\n"
