"""The one settings loader: frozen dataclasses from TOML tables, validated once.

Used for the camera config (:mod:`lfsim.camera.config`), a render run's ``run.toml``
(:mod:`lfsim.data.dataset`) and lftrain's fit, evaluate and run-record settings. Every error is a
:class:`ConfigError` whose ``str()`` reads ``FILE: FIELD: message`` (``FIELD`` dotted, e.g.
``train.lr``); the command-line tools turn it into exit status 2 before writing anything.

Schema rules, read from the dataclass:

* the annotation gives the type: ``float`` (ints accepted, finite only), ``int``, ``bool``,
  ``str``, ``Literal[...]``, fixed ``tuple[float, float]`` and variable ``tuple[float, ...]``
  (never empty), or a nested settings dataclass (a TOML table);
* unknown keys are refused, naming the known ones; a field without default is required;
* ``positive()`` metadata: the value (or each element) must be > 0;
* ``internal`` metadata: not a TOML key (set by the program, e.g. the source file).

A dataclass may define ``validate(self, source)`` for rules across fields; it is called after the
fields are built and raises :class:`ConfigError`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

__all__ = [
    "ConfigError",
    "ConfigWarning",
    "positive",
    "internal",
    "build",
    "load_toml",
    "load_settings",
    "toml_value",
]

T = TypeVar("T")


class ConfigError(ValueError):
    """Settings that cannot be used. ``str()`` reads ``FILE: FIELD: message``."""

    def __init__(self, source: str | Path | None, field_path: str, message: str):
        self.source = str(source) if source is not None else "<config>"
        self.field = field_path
        self.message = message
        super().__init__(f"{self.source}: {field_path}: {message}")


class ConfigWarning(UserWarning):
    """Settings that work but waste something (pixels, light between sub-images, ...)."""


def positive(**kw: Any) -> Any:
    """Field metadata: the value (or every element) must be > 0."""
    return dataclasses.field(metadata={"check": "positive"}, **kw)


def internal(**kw: Any) -> Any:
    """A field the program sets, never read from TOML (and not compared)."""
    return dataclasses.field(compare=False, metadata={"internal": True}, **kw)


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
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, str(tp)
    )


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
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(src, path, f"must be true or false (got {value!r})")
        return value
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
        return build(tp, value, src, path)
    raise TypeError(f"unsupported settings type {tp!r} at {path}")  # pragma: no cover


def _check_positive(value: Any, path: str, src: str) -> None:
    values = value if isinstance(value, tuple) else (value,)
    for i, v in enumerate(values):
        if not v > 0:
            where = f"{path}[{i}]" if isinstance(value, tuple) else path
            raise ConfigError(src, where, f"must be > 0 (got {v!r})")


def build(cls: type[T], data: Any, source: str | Path | None = None, path: str = "") -> T:
    """Build the settings dataclass ``cls`` from a parsed TOML table ``data``.

    ``path`` is the dotted prefix of the table in the file (``"train"``) for error messages.
    Raises :class:`ConfigError` naming ``source`` and the field.
    """
    src = str(source) if source is not None else "<config>"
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
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate(src)
    return obj


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a :class:`ConfigError` naming it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "<file>", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            path,
            "<file>",
            f"is not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})",
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<toml>", f"invalid TOML: {exc}") from None


def load_settings(cls: type[T], path: str | Path, table: str | None = None) -> T:
    """Read ``cls`` from a TOML file, from its table ``table`` or (None) the whole file."""
    data = load_toml(path)
    if table is not None:
        unknown = sorted(set(data) - {table})
        if unknown:
            raise ConfigError(path, unknown[0], f"unknown table (expected [{table}])")
        data = data.get(table, {})
    return build(cls, data, path, table or "")


def toml_value(v: Any) -> str:
    """A Python value (bool, int, finite float, str, list/tuple of those) as a TOML value that
    :func:`tomllib.loads` reads back equal: strings escaped (quotes, backslashes and every
    control character), so no value can break the file."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return repr(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write the non-finite number {v!r} as a settings value")
        return repr(v)
    if isinstance(v, str):
        # JSON's escapes (\\ \" \n \t \uXXXX ...) are TOML's; DEL is the one control
        # character JSON leaves raw
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, tuple | list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")
