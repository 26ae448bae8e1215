"""Seeded damages of an input file, each a :class:`Damage`: a name for the test id and a
function that damages a copy of the file in place.

Byte damages (any file): ``empty`` (0 bytes), ``trunc@X`` (the first X bytes kept), ``flip@X.bB``
(bit B of byte X flipped), ``zero@X+N`` (N bytes from X set to 0), ``pad+N`` (N random bytes
appended). X is a byte offset; a negative one counts from the end, a float in (0, 1) is that
share of the file's length. The offsets that are not fixed are drawn by :func:`offsets`, from a
numpy Generator seeded with the suite's seed and the file kind, so every run damages the same
bytes.

Edits (one kind of file): HDF5 datasets of the wrong dtype or shape, or missing
(:func:`h5_edit`); embedded text (a shard's ``config_toml``, a volume's ``camera_toml``, a
checkpoint's run record, a JSON file) replaced by garbage, invalid TOML or JSON, invalid UTF-8
or well-formed text of the wrong types (:data:`BAD_TOML`, :data:`BAD_JSON`).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: the suite's seed: every drawn offset and every garbage byte follows from it
SEED = 20261224


def rng_for(*keys: str) -> np.random.Generator:
    """A Generator for one file kind (or one case): the suite's seed and a CRC of the keys."""
    return np.random.default_rng([SEED, zlib.crc32("/".join(keys).encode())])


@dataclass(frozen=True)
class Damage:
    """``name`` for the test id; ``apply(path)`` damages the file in place. ``legal``: the
    result is a well-formed file of legal but absurd values (a 10^17-pixel sensor), which a
    command may refuse as it meets them (a memory estimate, a mismatch with its other input)
    without naming the file."""

    name: str
    apply: Callable[[Path], None]
    legal: bool = False

    def __str__(self) -> str:
        return self.name


def _at(x: int | float, n: int) -> int:
    if isinstance(x, float):
        return min(n - 1, max(0, int(x * n)))
    return x % n if n else 0


def empty() -> Damage:
    return Damage("empty", lambda p: p.write_bytes(b""))


def truncate(x: int | float) -> Damage:
    def f(p: Path) -> None:
        data = p.read_bytes()
        p.write_bytes(data[: _at(x, len(data))])

    return Damage(f"trunc@{x}", f)


def flip(x: int | float, bit: int) -> Damage:
    def f(p: Path) -> None:
        data = bytearray(p.read_bytes())
        data[_at(x, len(data))] ^= 1 << bit
        p.write_bytes(bytes(data))

    return Damage(f"flip@{x}.b{bit}", f)


def zero(x: int | float, n: int) -> Damage:
    def f(p: Path) -> None:
        data = bytearray(p.read_bytes())
        i = _at(x, len(data))
        data[i : i + n] = bytes(len(data[i : i + n]))
        p.write_bytes(bytes(data))

    return Damage(f"zero@{x}+{n}", f)


def pad(n: int) -> Damage:
    def f(p: Path) -> None:
        garbage = rng_for("pad", str(n)).integers(0, 256, n, dtype=np.uint8).tobytes()
        p.write_bytes(p.read_bytes() + garbage)

    return Damage(f"pad+{n}", f)


def offsets(kind: str, k: int) -> list[float]:
    """``k`` seeded shares of a file's length for ``kind`` (rounded, so the ids stay short)."""
    return [round(float(v), 3) for v in rng_for(kind, "offsets").uniform(0.0, 1.0, k)]


def byte_damages(kind: str, *, heads: tuple[int, ...], k_trunc: int, k_flip: int,
                 k_zero: int) -> list[Damage]:  # fmt: skip
    """The byte damages of one file kind: empty; truncated at each of ``heads`` (fixed offsets
    inside the file's header), one byte short and at ``k_trunc`` drawn shares; a flipped bit in
    each header offset and at ``k_flip`` drawn shares; ``k_zero`` zeroed blocks of 512 bytes
    (the first at 0); 1 kB of garbage appended."""
    rng = rng_for(kind, "bits")
    drawn = offsets(kind, k_trunc + k_flip + k_zero)
    out = [empty(), *(truncate(h) for h in heads), truncate(-1)]
    out += [truncate(x) for x in drawn[:k_trunc]]
    out += [flip(h, int(rng.integers(8))) for h in heads]
    out += [flip(x, int(rng.integers(8))) for x in drawn[k_trunc : k_trunc + k_flip]]
    out += [zero(x, 512) for x in [0, *drawn[k_trunc + k_flip :]][:k_zero]]
    out.append(pad(1024))
    return out


# --------------------------------------------------------------------------------------------
# HDF5 edits


def h5_edit(name: str, fn: Callable[[Any], None]) -> Damage:
    """An edit of an HDF5 file opened ``r+`` (``fn(h5py.File)``)."""

    def f(p: Path) -> None:
        import h5py

        with h5py.File(p, "r+") as h:
            fn(h)

    return Damage(name, f)


def replace_dataset(path: str, value: Any) -> Callable[[Any], None]:
    """``fn`` for :func:`h5_edit`: dataset ``path`` replaced by ``value`` (None: deleted)."""

    def fn(h) -> None:
        del h[path]
        if value is not None:
            h[path] = value() if callable(value) else value

    return fn


def set_attr(obj: str, key: str, value: Any) -> Callable[[Any], None]:
    """``fn`` for :func:`h5_edit`: attribute ``key`` of ``obj`` set to ``value`` (None:
    deleted; bytes of :data:`INVALID_UTF8`: stored as a UTF-8 string that is not UTF-8)."""

    def fn(h) -> None:
        import h5py

        attrs = h[obj].attrs
        if key in attrs:
            del attrs[key]
        if value is None:
            return
        if isinstance(value, bytes) and value.startswith(INVALID_UTF8):
            tid = h5py.h5t.C_S1.copy()
            tid.set_size(len(value))
            tid.set_cset(h5py.h5t.CSET_UTF8)
            aid = h5py.h5a.create(h[obj].id, key.encode(), tid, h5py.h5s.create(h5py.h5s.SCALAR))
            aid.write(np.array(value, dtype=f"S{len(value)}"), mtype=tid)
            return
        attrs[key] = value

    return fn


def with_attr_text(obj: str, key: str, edit: Callable[[str], Any]) -> Callable[[Any], None]:
    """``fn`` for :func:`h5_edit`: attribute ``key`` of ``obj`` (text) replaced by ``edit(text)``."""

    def fn(h) -> None:
        v = h[obj].attrs[key]
        text = v.decode() if isinstance(v, bytes) else str(v)
        set_attr(obj, key, edit(text))(h)

    return fn


# --------------------------------------------------------------------------------------------
# embedded text

INVALID_UTF8 = b"\xff\xfe\xc3("
"""Bytes that are not UTF-8 (a lone 0xff, an unfinished two-byte sequence)."""


def garbage_text(key: str, n: int = 200) -> str:
    """``n`` seeded printable and control characters: no TOML or JSON."""
    codes = rng_for("garbage", key).integers(1, 0x2FF, n)
    return "".join(map(chr, codes))


def _wrong_type_toml(text: str) -> str:
    # a number where a table's float is, a string where an int list is
    return text.replace("focal_length_mm = 100.0", 'focal_length_mm = "100"', 1)


def _wrong_shape_toml(text: str) -> str:
    return text.replace("[main_lens]", "main_lens = 5\n[main_lens_]", 1)


#: embedded camera TOML (name -> edit of the text): each leaves a text that is no camera
BAD_TOML: dict[str, Callable[[str], Any]] = {
    "garbage": lambda t: garbage_text("toml"),
    "invalid-toml": lambda t: t[: len(t) // 2] + "\n[main_lens\n= = ]]\n",
    "invalid-utf8": lambda t: INVALID_UTF8 + t.encode()[10:],
    "wrong-type": _wrong_type_toml,
    "wrong-table": _wrong_shape_toml,
    "empty": lambda t: "",
    "not-text": lambda t: 5,
}

#: JSON text (name -> edit of the parsed object, or of the text for the first three)
BAD_JSON_TEXT: dict[str, Callable[[str], bytes]] = {
    "garbage": lambda t: garbage_text("json").encode(),
    "invalid-json": lambda t: t.encode()[: len(t) // 2],
    "invalid-utf8": lambda t: INVALID_UTF8 + t.encode(),
    "array": lambda t: b"[1, 2, 3]",
    "null": lambda t: b"null",
    "huge-number": lambda t: b'{"version": 1e999}',
}


def json_damages() -> list[Damage]:
    """The text damages of a JSON file (:data:`BAD_JSON_TEXT`)."""

    def text_edit(edit):
        return lambda p: p.write_bytes(edit(p.read_text(encoding="utf-8")))

    return [Damage(f"text-{n}", text_edit(e)) for n, e in BAD_JSON_TEXT.items()]


#: values of the wrong type for a JSON field, drawn per field
WRONG_JSON_VALUES: tuple[Any, ...] = ("x", None, [], {}, True, -1, 1e308, [1, "a"], {"a": [1]})


def json_field_damages(key: str, fields: tuple[str, ...], *, every: bool) -> list[Damage]:
    """Each of ``fields`` of a JSON object file replaced by a value of the wrong type (one
    seeded value per field, or ``every`` value), and each field deleted."""
    rng = rng_for(key, "fields")
    out = []
    for name in fields:
        values = WRONG_JSON_VALUES if every else [WRONG_JSON_VALUES[rng.integers(len(WRONG_JSON_VALUES))]]
        out += [Damage(f"field-{name}={json.dumps(v)}", _json_set(name, v)) for v in values]
        out.append(Damage(f"field-{name}-missing", _json_set(name, _DELETE)))
    return out


_DELETE = object()


def _json_set(field: str, value: Any) -> Callable[[Path], None]:
    def f(p: Path) -> None:
        data = json.loads(p.read_text())
        if value is _DELETE:
            del data[field]
        else:
            data[field] = value
        p.write_text(json.dumps(data))

    return f


# --------------------------------------------------------------------------------------------
# checkpoints


def checkpoint_edit(name: str, fn: Callable[[dict], None]) -> Damage:
    """A checkpoint loaded, edited by ``fn(ck)`` and saved again by torch (valid CRCs: the
    archive is whole, what it holds is not)."""

    def f(p: Path) -> None:
        import torch  # heavy: torch

        ck = torch.load(p, weights_only=True)
        fn(ck)
        torch.save(ck, p)

    return Damage(name, f)


def _set(path: str, value: Any) -> Callable[[dict], None]:
    keys = path.split(".")

    def fn(ck: dict) -> None:
        d = ck
        for k in keys[:-1]:
            d = d[k]
        if value is _DELETE:
            del d[keys[-1]]
        elif callable(value):
            d[keys[-1]] = value(d[keys[-1]])
        else:
            d[keys[-1]] = value

    return fn


def checkpoint_damages(every: bool) -> list[Damage]:
    """The run record inside a checkpoint damaged: its camera TOML (:data:`BAD_TOML`), and
    other record fields of the wrong type or missing; the weights of the wrong shape."""
    import torch  # heavy: torch

    toml = dict(BAD_TOML)
    if not every:
        toml = {k: toml[k] for k in ("invalid-toml", "invalid-utf8", "wrong-type", "not-text")}
    out = [checkpoint_edit(f"run.camera_toml-{n}", _set("run.camera_toml", e)) for n, e in toml.items()]
    fields = {
        "run.decoder=str": ("run.decoder", "bilinear"),
        "run.model.width=str": ("run.model.width", "wide"),
        "run.fit.lr=list": ("run.fit.lr", [1, 2]),
        "run.target-missing": ("run.target", _DELETE),
        "run=list": ("run", [1, 2]),
        "model=str": ("model", "weights"),
        "model-wrong-shape": ("model", lambda m: {k: torch.zeros(3) for k in m}),
        "epoch=str": ("epoch", "one"),
        "history=int": ("history", 5),
        "version=str": ("version", "2"),
        "step=-1": ("step", -1),
        "best_val=str": ("best_val", "low"),
        "schedule=dict": ("schedule", {"a": 1}),
        "optimizer=str": ("optimizer", "adam"),
        "rng=list": ("rng", [1, 2]),
        "optimizer-no-groups": ("optimizer", {"state": {}, "param_groups": []}),
        "rng-empty": ("rng", {}),
        "run.model.width=-4": ("run.model.width", -4),
        "run.model.views=0": ("run.model.views", 0),
        "model-tensor-missing": ("model", lambda m: dict(list(m.items())[1:])),
        "model-tensor-extra": ("model", lambda m: {**m, "extra.weight": torch.zeros(2)}),
    }
    if not every:
        fields = {k: fields[k] for k in ("run.decoder=str", "run.model.width=str",
                                         "model-wrong-shape", "history=int")}  # fmt: skip
    out += [checkpoint_edit(n, _set(k, v)) for n, (k, v) in fields.items()]
    return out
