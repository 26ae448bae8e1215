"""Shards: the one contract between lfsim (writer) and lftrain (reader), schema versions 1 and 2.

A shard is one file holding whole samples: each with its raw image, its particle table, its seed
and concentration and the renderer that made it; the file carries the full resolved config (TOML)
and the schema version, so it describes itself. Two formats, the same content:

* **HDF5** (default, ``.h5``): ``/samples/<id>/raw`` (float32, rows x cols) and
  ``/samples/<id>/particles`` (float32, P x 5), per-sample scalars as attributes of the group,
  root attributes ``schema_version``, ``config_toml``, ``compression``. Zstd through hdf5plugin,
  gzip level 4 when hdf5plugin is missing.
* **EXR** (``.exr``): a multi-part OpenEXR file, ZIP (lossless), two parts per sample:
  ``sample_<id>`` (the raw image as FLOAT channel ``Y``) and ``particles_<id>`` (one FLOAT
  channel per particle column, a 1 x P image). Metadata are string header attributes
  ``lfsim.*`` holding JSON scalars (OpenEXR's own int and float attributes are 32-bit).

Schema version 2 (image pairs of a known flow, ``lfsim render --flow``) is version 1 plus the
pair attributes: root attributes ``flow`` (the flow spec) and ``dt_s``; every sample is one frame,
sample ``2 p + f`` frame ``f`` (0: A, 1: B) of pair ``p``, with the attributes ``pair_id``,
``frame`` and ``dt_s``; both frames of a pair lie in one shard. A shard without pairs is written
as version 1, byte for byte what the code before pairs wrote; both versions are read
(:func:`read_pair` reads a pair back).

The exact layout is ``docs/shards.md``. This module imports only numpy, h5py, OpenEXR
and hdf5plugin (lazily, when present) -- never the renderer.

Readers (:func:`open_shard`) are lazy: opening reads only the metadata and closes the file; the
first :meth:`ShardReader.read` opens it, and a reader used in a new process (fork, or a pickled
copy under spawn) re-opens it there. Either format returns bitwise the same :class:`Sample`.
HDF5 files are opened without HDF5 file locking: shards are written to a private temporary file
and renamed, and never rewritten, so locks protect nothing and fail on some cluster file systems.
"""

from __future__ import annotations

import io
import json
import math
import numbers
import os
import re
import struct
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
import OpenEXR

from lfsim.common.finite import nonfinite
from lfsim.common.hdf5 import dataset_escape, find_escape
from lfsim.common.io import atomic_output
from lfsim.fields.particles import COLUMNS as PARTICLE_COLUMNS  # the particle table's columns

__all__ = [
    "SCHEMA_VERSION",
    "RENDERERS",
    "PARTICLE_COLUMNS",
    "Sample",
    "CorruptShardError",
    "MissingFilterError",
    "ShardReader",
    "write_shard",
    "open_shard",
    "verify_shard",
    "compression",
    "SINGLE_SCHEMA_VERSION",
    "PAIR_SCHEMA_VERSION",
    "READABLE_SCHEMA_VERSIONS",
    "PairNotFoundError",
    "read_pair",
]

#: the newest schema this code writes and reads
SCHEMA_VERSION = 2
#: what a shard of single frames is written as (unchanged since version 1)
SINGLE_SCHEMA_VERSION = 1
#: what a shard of image pairs is written as
PAIR_SCHEMA_VERSION = 2
#: the versions :func:`open_shard` reads
READABLE_SCHEMA_VERSIONS = (1, 2)
#: the root and per-sample attributes of a pair shard (schema 2)
_PAIR_ROOT_KEYS = ("flow", "dt_s")
_PAIR_SAMPLE_KEYS = ("pair_id", "frame", "dt_s")
RENDERERS = ("mitsuba", "analytic", "ptracer")

#: the per-sample fields stored as attributes (extra attrs must not use these names)
_SAMPLE_FIELDS = ("seed", "concentration_ppm", "renderer", "rays_per_particle")
_RESERVED_SAMPLE_KEYS = frozenset(_SAMPLE_FIELDS) | {"id", "particle_count"}
_RESERVED_ROOT_KEYS = frozenset({"schema_version", "config_toml", "compression"})
_KEY_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*\Z")
_INT64_MAX = 2**63 - 1

ZSTD_FILTER_ID = 32015  # the registered HDF5 filter id of Zstandard
GZIP_LEVEL = 4
#: target size of one HDF5 chunk of the raw image (a block of whole rows)
_CHUNK_BYTES = 256 * 1024

_H5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_EXR_MULTIPART = 0x1000
_EXR_TILED = 0x200
_EXR_DEEP = 0x800
_EXR_PREFIX = "lfsim."


class CorruptShardError(Exception):
    """A shard that cannot be trusted: truncated, wrong layout, missing or extra samples, bad
    values, or a schema version this code does not read.

    Attributes: ``path``, ``sample_id`` (None when the problem is not one sample's), ``reason``.
    """

    def __init__(self, path: str | os.PathLike[str], sample_id: int | None, reason: str):
        self.path = str(path)
        self.sample_id = sample_id
        self.reason = reason
        where = f"sample {sample_id}: " if sample_id is not None else ""
        super().__init__(f"{self.path}: {where}{reason}")

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.path, self.sample_id, self.reason))


class MissingFilterError(RuntimeError):
    """A Zstd-compressed HDF5 shard read where the Zstd filter is missing (install hdf5plugin)."""


# --------------------------------------------------------------------------------------------
# samples


def _check_int(value: Any, name: str, *, low: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer (got {value!r})")
    value = int(value)
    if not low <= value <= _INT64_MAX:
        raise ValueError(f"{name} must be in [{low}, 2^63 - 1] (got {value})")
    return value


def _check_scalar_attrs(attrs: Any, what: str, reserved: frozenset[str]) -> dict[str, Any]:
    """A copy of ``attrs`` with values as Python int / float / str; keys checked."""
    if not isinstance(attrs, dict):
        raise ValueError(f"{what} must be a dict (got {type(attrs).__name__})")
    out: dict[str, Any] = {}
    for key, value in attrs.items():
        if not isinstance(key, str) or not _KEY_RE.match(key):
            raise ValueError(f"{what} key {key!r} must be a non-empty string of [A-Za-z0-9_.-]")
        if key in reserved:
            raise ValueError(f"{what} key {key!r} is reserved")
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise ValueError(
                f"{what}[{key!r}] must be an int, float or str (got {type(value).__name__})"
            )
        if isinstance(value, int) and not -(2**63) <= value <= _INT64_MAX:
            raise ValueError(f"{what}[{key!r}] does not fit in int64 (got {value})")
        out[key] = value
    return out


def _float_array(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind != "f":
        raise ValueError(f"{name} must be a floating-point array (got dtype {arr.dtype})")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return (
        a.shape == b.shape
        and a.dtype == b.dtype
        and np.array_equal(a.view(np.uint8), b.view(np.uint8))
    )


@dataclass(frozen=True, eq=False)
class Sample:
    """One rendered sample, as written to and read from a shard.

    Construction checks types and shapes and converts arrays to C-contiguous float32 (values are
    checked by :func:`write_shard` and :func:`verify_shard`). ``==`` compares arrays bitwise.
    """

    #: global sample id (>= 0)
    id: int
    #: (rows, cols) float32 raw image normalised to [0, 1] (noise-free, or with baked noise)
    raw: np.ndarray
    #: (P, 5) float32 particle table: x_mm, y_mm, z_mm, diameter_mm, intensity (P may be 0)
    particles: np.ndarray
    #: the seed the sample was generated with (>= 0; the writer says which stream it seeds)
    seed: int
    #: seeding concentration C in particles per microlens (ppm)
    concentration_ppm: float
    #: "mitsuba" | "analytic" | "ptracer"
    renderer: str
    #: rays traced per particle; 0 for the analytic renderer
    rays_per_particle: int
    #: extra scalar metadata (``raw_scale``, ``noise_*``, ...): str -> int | float | str
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "id", _check_int(self.id, "id"))
        raw = _float_array(self.raw, "raw")
        if raw.ndim != 2 or raw.shape[0] < 1 or raw.shape[1] < 1:
            raise ValueError(
                f"raw must be a non-empty 2-D (rows, cols) array (got shape {raw.shape})"
            )
        set_(self, "raw", raw)
        particles = _float_array(self.particles, "particles")
        if particles.ndim != 2 or particles.shape[1] != len(PARTICLE_COLUMNS):
            raise ValueError(f"particles must have shape (P, 5) (got {particles.shape})")
        set_(self, "particles", particles)
        set_(self, "seed", _check_int(self.seed, "seed"))
        c = self.concentration_ppm
        if isinstance(c, bool) or not isinstance(c, numbers.Real) or not math.isfinite(c) or c < 0:
            raise ValueError(f"concentration_ppm must be a finite number >= 0 (got {c!r})")
        set_(self, "concentration_ppm", float(c))
        if self.renderer not in RENDERERS:
            raise ValueError(
                f"renderer must be one of {', '.join(RENDERERS)} (got {self.renderer!r})"
            )
        rays = _check_int(self.rays_per_particle, "rays_per_particle")
        if self.renderer == "analytic" and rays != 0:
            raise ValueError(f"rays_per_particle must be 0 for the analytic renderer (got {rays})")
        set_(self, "rays_per_particle", rays)
        set_(self, "attrs", _check_scalar_attrs(self.attrs, "attrs", _RESERVED_SAMPLE_KEYS))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sample):
            return NotImplemented
        return (
            self.id == other.id
            and self.seed == other.seed
            and self.concentration_ppm == other.concentration_ppm
            and self.renderer == other.renderer
            and self.rays_per_particle == other.rays_per_particle
            and self.attrs == other.attrs
            and _same_array(self.raw, other.raw)
            and _same_array(self.particles, other.particles)
        )

    __hash__ = None  # type: ignore[assignment]


def _check_values(sample: Sample) -> str | None:
    """Why the sample's values are unusable, or None."""
    raw = sample.raw
    why = nonfinite(raw, "pixels")
    if why:
        return f"raw: {why}"
    lo, hi = float(raw.min()), float(raw.max())
    if lo < 0.0 or hi > 1.0:
        return f"raw values outside [0, 1] (min {lo!r}, max {hi!r})"
    why = nonfinite(sample.particles)
    if why:
        return f"particles: {why}"
    return None


# --------------------------------------------------------------------------------------------
# compression


def _hdf5plugin() -> Any | None:
    """The hdf5plugin module when it imports and its Zstd filter is registered, else None."""
    try:
        import hdf5plugin  # optional: hdf5plugin (Zstd; gzip without it)
    except Exception:  # ImportError, or a broken plugin library
        return None
    if not h5py.h5z.filter_avail(hdf5plugin.ZSTD_ID):
        return None
    return hdf5plugin


def compression() -> str:
    """The HDF5 compression a shard written now gets: "zstd" when hdf5plugin's Zstd filter is
    usable, else "gzip" (level 4, no shuffle)."""
    return "zstd" if _hdf5plugin() is not None else "gzip"


def _h5_filter(kind: str) -> dict[str, Any]:
    """Dataset keywords: the compression, then a Fletcher-32 checksum of every chunk (so a
    flipped bit is an error on reading, not a silently wrong image)."""
    if kind == "zstd":
        plugin = _hdf5plugin()
        assert plugin is not None
        return dict(plugin.Zstd(), fletcher32=True)
    return {
        "compression": "gzip",
        "compression_opts": GZIP_LEVEL,
        "shuffle": False,
        "fletcher32": True,
    }


def _zstd_readable() -> bool:
    _hdf5plugin()  # importing hdf5plugin registers its filters
    return bool(h5py.h5z.filter_avail(ZSTD_FILTER_ID))


# --------------------------------------------------------------------------------------------
# writing


def _fmt_for(path: Path, fmt: str) -> str:
    if fmt not in ("hdf5", "exr"):
        raise ValueError(f"fmt must be 'hdf5' or 'exr' (got {fmt!r})")
    ext = path.suffix.lower()
    if (ext == ".exr" and fmt != "exr") or (ext in (".h5", ".hdf5") and fmt != "hdf5"):
        raise ValueError(f"fmt={fmt!r} does not match the file extension of {path}")
    return fmt


def write_shard(
    path: str | os.PathLike[str],
    samples: Sequence[Sample],
    *,
    config_toml: str,
    fmt: Literal["hdf5", "exr"] = "hdf5",
    root_attrs: dict[str, Any] | None = None,
) -> None:
    """Write ``samples`` to a new shard at ``path``, atomically (temp file, then rename).

    Args:
        path: the shard file; its extension, when ``.h5``/``.hdf5``/``.exr``, must match ``fmt``.
        samples: at least one; unique ids; all raw images of one shape; raw values finite and in
            [0, 1]; particle tables finite.
        config_toml: the full resolved config (``lfsim.camera.config.to_toml``).
        fmt: "hdf5" (default) or "exr".
        root_attrs: extra file-level scalars (str -> int | float | str).

    Raises ValueError (nothing is written) when a sample or argument breaks these rules.
    """
    path = Path(path)
    fmt = _fmt_for(path, fmt)
    samples = list(samples)
    if not samples:
        raise ValueError("a shard needs at least one sample")
    if not isinstance(config_toml, str):
        raise ValueError(f"config_toml must be a str (got {type(config_toml).__name__})")
    root = _check_scalar_attrs(root_attrs or {}, "root_attrs", _RESERVED_ROOT_KEYS)
    seen: set[int] = set()
    shape = None
    for s in samples:
        if not isinstance(s, Sample):
            raise ValueError(f"samples must be Sample objects (got {type(s).__name__})")
        if s.id in seen:
            raise ValueError(f"sample id {s.id} appears twice")
        seen.add(s.id)
        if shape is None:
            shape = s.raw.shape
        elif s.raw.shape != shape:
            raise ValueError(
                f"sample {s.id}: raw shape {s.raw.shape} differs from the first sample's {shape}"
            )
        problem = _check_values(s)
        if problem:
            raise ValueError(f"sample {s.id}: {problem}")
    version = _check_pairs(samples, root)
    # The file is built in memory and written by Python: a full disk or a failing write is then
    # a plain OSError, and never leaves the HDF5 library holding a half-closed file (which can
    # crash the process later). The shard is in memory anyway, compressed it is smaller.
    build = _h5_bytes if fmt == "hdf5" else _exr_bytes
    data = build(samples, config_toml, root, version)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())  # on disk before the rename makes it visible


def _pair_problem(samples: Sequence[Any], root: dict[str, Any]) -> str | None:
    """Why the samples (anything with ``id`` and ``attrs``) and root attributes of a pair shard
    break schema 2, or None."""
    flow, dt = root.get("flow"), root.get("dt_s")
    if not isinstance(flow, str) or not flow:
        return f"root attribute flow must be a non-empty string (got {flow!r})"
    if not isinstance(dt, float) or not (math.isfinite(dt) and dt > 0):
        return f"root attribute dt_s must be a float > 0 (got {dt!r})"
    ids = set()
    for s in samples:
        pair, frame, sdt = (s.attrs.get(k) for k in _PAIR_SAMPLE_KEYS)
        if not isinstance(pair, int) or not isinstance(frame, int) or frame not in (0, 1):
            return f"sample {s.id}: pair_id and frame must be integers, frame 0 or 1"
        if s.id != 2 * pair + frame:
            return f"sample {s.id}: is frame {frame} of pair {pair}, so its id must be {2 * pair + frame}"
        if sdt != dt:
            return f"sample {s.id}: dt_s {sdt!r} differs from the shard's {dt!r}"
        ids.add(s.id)
    for i in sorted(ids):
        if i ^ 1 not in ids:
            return f"sample {i}: the other frame of pair {i // 2} (sample {i ^ 1}) is missing"
    return None


def _check_pairs(samples: Sequence[Sample], root: dict[str, Any]) -> int:
    """The schema version a shard of ``samples`` is written as; raise ValueError when pair
    attributes are incomplete (a pair shard names its flow, dt and the frames of every pair)."""
    if "flow" not in root and "dt_s" not in root:
        for s in samples:
            stray = [k for k in _PAIR_SAMPLE_KEYS if k in s.attrs]
            if stray:
                raise ValueError(
                    f"sample {s.id}: attribute {stray[0]!r} belongs to pair shards (schema 2): "
                    "give root_attrs flow and dt_s"
                )
        return SINGLE_SCHEMA_VERSION
    problem = _pair_problem(samples, root)
    if problem:
        raise ValueError(f"a pair shard (schema 2): {problem}")
    return PAIR_SCHEMA_VERSION


def _h5_attr(value: Any) -> Any:
    if isinstance(value, int):
        return np.int64(value)
    if isinstance(value, float):
        return np.float64(value)
    return value  # str: variable-length UTF-8


def _h5_bytes(samples: list[Sample], config_toml: str, root: dict[str, Any], version: int) -> bytes:
    comp = compression()
    filt = _h5_filter(comp)
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.attrs["schema_version"] = np.int64(version)
        f.attrs["config_toml"] = config_toml
        f.attrs["compression"] = comp
        for k, v in root.items():
            f.attrs[k] = _h5_attr(v)
        group = f.create_group("samples")
        for s in samples:
            _h5_write_sample(group, s, filt)
    return buf.getvalue()


def _h5_write_sample(group: h5py.Group, s: Sample, filt: dict[str, Any]) -> None:
    g = group.create_group(str(s.id))
    rows, cols = s.raw.shape
    block = max(1, min(rows, _CHUNK_BYTES // (4 * cols)))
    g.create_dataset("raw", data=s.raw, chunks=(block, cols), **filt)
    n = s.particles.shape[0]
    if n:
        block = max(1, min(n, _CHUNK_BYTES // (4 * len(PARTICLE_COLUMNS))))
        g.create_dataset(
            "particles", data=s.particles, chunks=(block, len(PARTICLE_COLUMNS)), **filt
        )
    else:  # an empty table: a zero-size dataset cannot be chunked
        g.create_dataset("particles", shape=(0, len(PARTICLE_COLUMNS)), dtype=np.float32)
    g.attrs["seed"] = np.int64(s.seed)
    g.attrs["concentration_ppm"] = np.float64(s.concentration_ppm)
    g.attrs["renderer"] = s.renderer
    g.attrs["rays_per_particle"] = np.int64(s.rays_per_particle)
    for k, v in s.attrs.items():
        g.attrs[k] = _h5_attr(v)


def _exr_value(value: Any) -> str:
    return json.dumps(value, allow_nan=True)


def _exr_bytes(
    samples: list[Sample], config_toml: str, root: dict[str, Any], version: int
) -> bytes:
    rows, cols = samples[0].raw.shape
    # attributes every part of a multi-part file must share
    display = (np.array([0, 0], np.int32), np.array([cols - 1, rows - 1], np.int32))
    root_header = {
        f"{_EXR_PREFIX}schema_version": _exr_value(version),
        f"{_EXR_PREFIX}config_toml": _exr_value(config_toml),
    }
    root_header.update({f"{_EXR_PREFIX}root.{k}": _exr_value(v) for k, v in root.items()})
    parts = []
    for i, s in enumerate(samples):
        parts.extend(_exr_sample_parts(s, display, root_header if i == 0 else {}))
    buf = io.BytesIO()
    OpenEXR.File(parts).write(buf)
    return buf.getvalue()


def _exr_sample_parts(s: Sample, display: Any, extra: dict[str, str]) -> list[Any]:
    base = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "displayWindow": display,
        f"{_EXR_PREFIX}id": _exr_value(s.id),
    }
    header = dict(base, **extra)
    for name in _SAMPLE_FIELDS:
        header[f"{_EXR_PREFIX}{name}"] = _exr_value(getattr(s, name))
    for k, v in s.attrs.items():
        header[f"{_EXR_PREFIX}attrs.{k}"] = _exr_value(v)
    image = OpenEXR.Part(header, {"Y": s.raw}, f"sample_{s.id}")
    n = s.particles.shape[0]
    table = s.particles if n else np.zeros((1, len(PARTICLE_COLUMNS)), np.float32)
    channels = {
        c: np.ascontiguousarray(table[:, k][None, :]) for k, c in enumerate(PARTICLE_COLUMNS)
    }
    pheader = dict(base, **{f"{_EXR_PREFIX}particle_count": _exr_value(n)})
    return [image, OpenEXR.Part(pheader, channels, f"particles_{s.id}")]


# --------------------------------------------------------------------------------------------
# reading


def _scalar(value: Any) -> Any:
    """An attribute value as Python int / float / str (bytes decoded); other types unchanged."""
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    return value


class ShardReader:
    """A lazy reader of one shard (use :func:`open_shard`); a context manager.

    Attributes:
        path: the file.
        format: "hdf5" or "exr".
        schema_version: the file's schema version (1 or 2, :data:`READABLE_SCHEMA_VERSIONS`:
            others are refused when opening).
        flow, dt_s: a pair shard's flow spec and time between its frames (schema 2); ``None``
            in a shard of single frames.
        config_toml: the resolved config the samples were made with.
        root_attrs: the extra file-level attributes (``root_attrs`` of :func:`write_shard`).
        compression: "zstd" | "gzip" (HDF5) or "zip" (EXR).

    The file is opened on the first :meth:`read` and re-opened in a new process, so one reader
    may be created in a parent and used in forked DataLoader workers, or pickled to spawned ones.
    """

    format: str = ""

    def __init__(self, path: Path):
        self.path = path
        self.schema_version = 0
        self.config_toml = ""
        self.root_attrs: dict[str, Any] = {}
        self.compression = ""
        self._ids: list[int] = []
        self._id_set: frozenset[int] = frozenset()
        self._handle: Any = None
        self._pid: int | None = None

    # -- lifecycle --------------------------------------------------------------------------

    def _open_handle(self) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def _handle_here(self) -> Any:
        if self._handle is None or self._pid != os.getpid():
            if self._handle is not None:
                # inherited through fork: close this process's copy (the parent keeps its own;
                # the shared file offset is never used again here) and open a fresh handle
                old, self._handle = self._handle, None
                try:
                    old.close()
                except Exception:
                    pass
            self._handle = self._open_handle()
            self._pid = os.getpid()
        return self._handle

    def close(self) -> None:
        """Close the file handle (a later :meth:`read` re-opens it)."""
        if self._handle is not None and self._pid == os.getpid():
            self._handle.close()
        self._handle = None
        self._pid = None

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handle"] = None
        state["_pid"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    # -- access -----------------------------------------------------------------------------

    def _set_ids(self, ids: list[int]) -> None:
        self._ids = sorted(ids)
        self._id_set = frozenset(ids)

    @property
    def is_pairs(self) -> bool:
        """Whether the shard holds image pairs (schema 2)."""
        return self.schema_version == PAIR_SCHEMA_VERSION

    @property
    def flow(self) -> str | None:
        """The flow spec of a pair shard (``lfsim.fields.flows``), else None."""
        return self.root_attrs.get("flow") if self.is_pairs else None

    @property
    def dt_s(self) -> float | None:
        """The time between the frames of a pair shard (s), else None."""
        return self.root_attrs.get("dt_s") if self.is_pairs else None

    def pair_ids(self) -> list[int]:
        """The pair ids of a pair shard, ascending (empty for a shard of single frames)."""
        return sorted({i // 2 for i in self._ids}) if self.is_pairs else []

    def _check_pair_root(self) -> None:
        has = [k for k in _PAIR_ROOT_KEYS if k in self.root_attrs]
        if self.is_pairs:
            flow, dt = self.root_attrs.get("flow"), self.root_attrs.get("dt_s")
            if not (isinstance(flow, str) and flow) or not (
                isinstance(dt, float) and math.isfinite(dt) and dt > 0
            ):
                raise CorruptShardError(
                    self.path,
                    None,
                    f"schema 2 needs root attributes flow and dt_s > 0 (got {flow!r}, {dt!r})",
                )
        elif has:
            raise CorruptShardError(
                self.path,
                None,
                f"root attribute {has[0]!r} in a schema 1 shard (pairs are schema 2)",
            )

    def ids(self) -> list[int]:
        """The sample ids in the shard, ascending."""
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, sample_id: object) -> bool:
        return sample_id in self._id_set

    def __iter__(self) -> Iterator[Sample]:
        for i in self._ids:
            yield self.read(i)

    def read(self, sample_id: int, rows: tuple[int, int] | None = None) -> Sample:
        """The sample ``sample_id`` (KeyError when the shard has none). Raises
        :class:`CorruptShardError` when its data cannot be read or break the layout.

        ``rows`` (r0, r1): only raw rows r0 .. r1 - 1 are needed (a window of the sensor); an
        HDF5 shard then reads only the chunks that hold them (its raw is chunked by rows) and
        the rest of the returned raw is 0. Other formats read the whole image."""
        if isinstance(sample_id, bool) or not isinstance(sample_id, numbers.Integral):
            raise TypeError(f"sample id must be an integer (got {sample_id!r})")
        sample_id = int(sample_id)
        if sample_id not in self._id_set:
            raise KeyError(f"{self.path}: no sample {sample_id}")
        try:
            return self._read(sample_id, rows) if rows is not None else self._read(sample_id)
        except (CorruptShardError, MissingFilterError):
            raise
        except (OSError, ValueError, KeyError, TypeError, RuntimeError, struct.error) as exc:
            raise CorruptShardError(self.path, sample_id, f"cannot read: {exc}") from exc

    def _read(self, sample_id: int, rows: tuple[int, int] | None = None) -> Sample:  # pragma: no cover
        raise NotImplementedError

    def _layout_problems(self) -> list[tuple[int | None, str]]:
        """Members that the schema does not have (checked by :func:`verify_shard`)."""
        return []

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.path} ({self.format}, {len(self)} samples)>"


def _sample_from(
    sample_id: int, raw: Any, particles: Any, meta: dict[str, Any], attrs: dict[str, Any]
) -> Sample:
    for name, arr, ndim in (("raw", raw, 2), ("particles", particles, 2)):
        if arr.dtype != np.float32 or arr.ndim != ndim:
            raise ValueError(f"{name} is {arr.dtype} with shape {arr.shape}, expected 2-D float32")
    missing = [n for n in _SAMPLE_FIELDS if n not in meta]
    if missing:
        raise ValueError(f"missing attribute {missing[0]!r}")
    if not isinstance(meta["concentration_ppm"], float):
        raise ValueError(f"concentration_ppm is not a float ({meta['concentration_ppm']!r})")
    return Sample(
        id=sample_id,
        raw=raw,
        particles=particles,
        seed=meta["seed"],
        concentration_ppm=meta["concentration_ppm"],
        renderer=meta["renderer"],
        rays_per_particle=meta["rays_per_particle"],
        attrs=attrs,
    )


def _root_attrs(f: h5py.File, path: Path) -> dict[str, Any]:
    """The root attributes of an HDF5 shard as Python values (:func:`_scalar`); one that cannot
    be read (damaged metadata, text that is not UTF-8) is a :class:`CorruptShardError` naming it."""
    out: dict[str, Any] = {}
    key = None
    try:
        for key in f.attrs:
            out[key] = _scalar(f.attrs[key])
    except UnicodeDecodeError as exc:
        raise CorruptShardError(
            path, None, f"root attribute {key!r} is not UTF-8 text (byte {exc.start})"
        ) from None
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise CorruptShardError(path, None, f"cannot read the root attributes: {exc}") from exc
    return out


def _parse_id(name: str) -> int | None:
    if not name.isdigit() or not name.isascii() or str(int(name)) != name:
        return None
    return int(name)


class _H5Reader(ShardReader):
    format = "hdf5"

    def __init__(self, path: Path):
        super().__init__(path)
        try:
            f = h5py.File(path, "r", locking=False)
        except OSError as exc:
            raise CorruptShardError(path, None, f"cannot open as HDF5: {exc}") from exc
        with f:
            _check_links(f, path)  # first: a lookup through an external link opens the other file
            attrs = _root_attrs(f, path)
            _check_schema(path, attrs.get("schema_version"))
            if not isinstance(attrs.get("config_toml"), str):
                raise CorruptShardError(
                    path, None, "root attribute config_toml missing or not a string"
                )
            self.schema_version = attrs.pop("schema_version")
            self.config_toml = attrs.pop("config_toml")
            self.compression = attrs.pop("compression", "")
            if self.compression not in ("zstd", "gzip"):
                raise CorruptShardError(
                    path,
                    None,
                    f"root attribute compression is {self.compression!r}, not zstd or gzip",
                )
            self.root_attrs = attrs
            if "samples" not in f or not isinstance(f["samples"], h5py.Group):
                raise CorruptShardError(path, None, "no /samples group")
            ids = []
            for name in f["samples"]:
                sid = _parse_id(name)
                if sid is None:
                    raise CorruptShardError(
                        path, None, f"/samples/{name} is not a decimal sample id"
                    )
                ids.append(sid)
            self._set_ids(ids)

    def _open_handle(self) -> h5py.File:
        if self.compression == "zstd" and not _zstd_readable():
            raise MissingFilterError(
                f"{self.path} is Zstd-compressed and the HDF5 Zstd filter is missing: "
                "pip install hdf5plugin"
            )
        f = h5py.File(self.path, "r", locking=False)
        try:  # again: the file may have been replaced since the reader was made
            _check_links(f, self.path)
        except CorruptShardError:
            f.close()
            raise
        return f

    def _read(self, sample_id: int, rows: tuple[int, int] | None = None) -> Sample:
        g = self._handle_here()["samples"][str(sample_id)]
        if not isinstance(g, h5py.Group):
            raise ValueError(f"/samples/{sample_id} is not a group")
        raw, particles = g["raw"], g["particles"]
        if not isinstance(raw, h5py.Dataset) or not isinstance(particles, h5py.Dataset):
            raise ValueError("raw and particles must be datasets")
        for ds in (raw, particles):  # virtual or stored outside: refused before a byte is read
            escape = dataset_escape(ds)
            if escape is not None:
                raise CorruptShardError(self.path, sample_id, str(escape))
        if rows is None or raw.ndim != 2:
            raw_a = raw[()]
        else:  # only the chunks of the rows asked for; the rest stays 0
            r0, r1 = max(0, int(rows[0])), min(raw.shape[0], int(rows[1]))
            raw_a = np.zeros(raw.shape, dtype=raw.dtype)
            if r1 > r0:
                raw_a[r0:r1] = raw[r0:r1]
        part_a = particles[()]
        meta = {k: _scalar(v) for k, v in g.attrs.items()}
        core = {n: meta.pop(n) for n in _SAMPLE_FIELDS if n in meta}
        return _sample_from(sample_id, raw_a, part_a, core, meta)

    def _layout_problems(self) -> list[tuple[int | None, str]]:
        problems: list[tuple[int | None, str]] = []
        f = self._handle_here()
        extra_root = sorted(set(f) - {"samples"})
        if extra_root:
            problems.append((None, f"unexpected root member {extra_root[0]!r}"))
        for sid in self._ids:
            extra = sorted(set(f["samples"][str(sid)]) - {"raw", "particles"})
            if extra:
                problems.append((sid, f"unexpected member {extra[0]!r}"))
        return problems


def _check_links(f: h5py.File, path: str | os.PathLike[str]) -> None:
    """CorruptShardError when a link of the shard leads into another file (an external link;
    ``lfsim.common.hdf5``): a shard is read only from itself. The datasets (virtual, external
    storage) are checked as each sample is read (``_H5Reader._read``): opening all of them here
    would cost ~40 us each."""
    escape = find_escape(f, datasets=False)
    if escape is not None:
        raise CorruptShardError(path, None, str(escape))


def _check_schema(path: Path, version: Any) -> None:
    if version is None:
        raise CorruptShardError(path, None, "no schema_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise CorruptShardError(path, None, f"schema_version is not an integer ({version!r})")
    if version not in READABLE_SCHEMA_VERSIONS:
        readable = " and ".join(str(v) for v in READABLE_SCHEMA_VERSIONS)
        raise CorruptShardError(
            path, None, f"schema version {version}; this code reads versions {readable}"
        )


# -- EXR ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ExrPart:
    """Where one part of a multi-part EXR file lies (header bytes and chunk offsets)."""

    index: int  # the part number
    header: bytes  # the part's attribute list, with its terminating NUL
    offsets: tuple[int, ...]
    attrs: dict[str, Any]  # lfsim.* attributes, JSON-decoded, without the prefix


def _exr_structure(raw: bytes, size: int) -> tuple[int, dict[str, _ExrPart]]:
    """Parse the headers and offset tables of a multi-part scanline EXR file.

    ``raw`` is the start of a file of ``size`` bytes. Returns the version field and the parts
    by name, in file order. Raises ValueError when ``raw`` is too short or the structure is not
    what :func:`write_shard` writes.
    """
    if raw[:4] != _EXR_MAGIC:
        raise ValueError("not an OpenEXR file")
    (version,) = struct.unpack_from("<i", raw, 4)
    if not version & _EXR_MULTIPART or version & (_EXR_TILED | _EXR_DEEP):
        raise ValueError(f"not a multi-part scanline EXR file (version field {version:#x})")
    pos = 8
    headers: list[tuple[bytes, dict[str, tuple[str, bytes]]]] = []
    while True:
        if pos >= len(raw):
            raise ValueError("header list ends early")
        if raw[pos] == 0:  # the empty header that ends the list
            pos += 1
            break
        start = pos
        attrs: dict[str, tuple[str, bytes]] = {}
        while True:
            end = raw.index(b"\0", pos)
            name = raw[pos:end].decode("utf-8")
            pos = end + 1
            if not name:
                break
            end = raw.index(b"\0", pos)
            typ = raw[pos:end].decode("utf-8")
            (n,) = struct.unpack_from("<i", raw, end + 1)
            pos = end + 5
            if n < 0 or pos + n > len(raw):
                raise ValueError(f"attribute {name!r} runs past the end of the file")
            attrs[name] = (typ, raw[pos : pos + n])
            pos += n
        headers.append((raw[start:pos], attrs))
    parts: dict[str, _ExrPart] = {}
    for header, attrs in headers:
        if (
            attrs.get("name", ("", b""))[0] != "string"
            or attrs.get("chunkCount", ("", b""))[0] != "int"
        ):
            raise ValueError("a part without name or chunkCount")
        name = attrs["name"][1].decode("utf-8")
        (count,) = struct.unpack("<i", attrs["chunkCount"][1])
        if count < 1 or pos + 8 * count > len(raw):
            raise ValueError(f"part {name!r}: offset table runs past the end of the file")
        offsets = struct.unpack_from(f"<{count}Q", raw, pos)
        pos += 8 * count
        if any(o < pos or o + 12 > size for o in offsets):
            raise ValueError(f"part {name!r}: chunk offsets outside the file (truncated?)")
        lf = {}
        for key, (typ, value) in attrs.items():
            if key.startswith(_EXR_PREFIX):
                if typ != "string":
                    raise ValueError(f"part {name!r}: attribute {key[:60]!r} is {typ}, not string")
                lf[key[len(_EXR_PREFIX) :]] = json.loads(value.decode("utf-8"))
        if name in parts:
            raise ValueError(f"two parts named {name!r}")
        parts[name] = _ExrPart(len(parts), header, tuple(offsets), lf)
    return version, parts


class _ExrReader(ShardReader):
    format = "exr"

    def __init__(self, path: Path):
        super().__init__(path)
        self.compression = "zip"
        size = path.stat().st_size
        with open(path, "rb") as fh:
            # the headers and offset tables are small: read more until they parse
            n = 1 << 16
            while True:
                fh.seek(0)
                buf = fh.read(n)
                try:
                    self._version, self._parts = _exr_structure(buf, size)
                    break
                except (ValueError, struct.error) as exc:  # incl. Unicode and JSON errors
                    if len(buf) >= size:
                        raise CorruptShardError(path, None, f"bad EXR structure: {exc}") from exc
                    n *= 4
        names = list(self._parts)
        if not names:
            raise CorruptShardError(path, None, "no parts")
        first = self._parts[names[0]].attrs
        version = first.get("schema_version")
        _check_schema(path, version)
        if not isinstance(first.get("config_toml"), str):
            raise CorruptShardError(path, None, "lfsim.config_toml missing or not a string")
        self.schema_version = version
        self.config_toml = first["config_toml"]
        self.root_attrs = {k[len("root.") :]: v for k, v in first.items() if k.startswith("root.")}
        ids = []
        self._stray: list[str] = []
        for name in names:
            kind, _, tail = name.partition("_")
            sid = _parse_id(tail)
            if kind == "sample" and sid is not None:
                ids.append(sid)
                if f"particles_{sid}" not in self._parts:
                    raise CorruptShardError(path, sid, f"part particles_{sid} missing")
            elif kind == "particles" and sid is not None:
                if f"sample_{sid}" not in self._parts:
                    raise CorruptShardError(path, sid, f"part sample_{sid} missing")
            else:
                self._stray.append(name)
        self._set_ids(ids)

    def _open_handle(self) -> Any:
        return open(self.path, "rb")

    def _decode_part(self, name: str) -> dict[str, np.ndarray]:
        """The channels of one part: its chunks copied into a single-part EXR file in memory,
        decoded by OpenEXR (so only this part is read and decompressed)."""
        part = self._parts[name]
        fh = self._handle_here()
        index = part.index
        chunks = []
        for off in part.offsets:
            fh.seek(off)
            head = fh.read(12)
            if len(head) < 12:
                raise CorruptShardError(
                    self.path, None, f"part {name}: chunk past the end of the file"
                )
            pnum, y, n = struct.unpack("<iii", head)
            if pnum != index or n < 0:
                raise ValueError(f"part {name}: chunk at {off} belongs to part {pnum}")
            data = fh.read(n)
            if len(data) < n:
                raise ValueError(f"part {name}: file truncated inside a chunk")
            chunks.append(struct.pack("<ii", y, n) + data)
        start = 8 + len(part.header) + 8 * len(chunks)
        offsets = np.cumsum([start] + [len(c) for c in chunks[:-1]], dtype=np.uint64)
        blob = b"".join(
            [
                _EXR_MAGIC,
                struct.pack("<i", self._version & ~_EXR_MULTIPART),
                part.header,
                offsets.astype("<u8").tobytes(),
                *chunks,
            ]
        )
        # num_threads=0: decode in this thread (safe in forked workers)
        f = OpenEXR.File(io.BytesIO(blob), separate_channels=True, num_threads=0)
        # OpenEXR reports a chunk it cannot decode on stderr and returns no part
        if len(f.parts) != 1:
            raise ValueError(f"part {name}: OpenEXR cannot decode its pixel data")
        out = {c: ch.pixels for c, ch in f.parts[0].channels.items()}
        if any(not isinstance(v, np.ndarray) for v in out.values()):
            raise ValueError(f"part {name}: OpenEXR returned channels without pixels")
        return out

    def _read(self, sample_id: int, rows: tuple[int, int] | None = None) -> Sample:  # rows: whole image
        image = self._decode_part(f"sample_{sample_id}")
        if set(image) != {"Y"}:
            raise ValueError(f"sample_{sample_id} has channels {sorted(image)}, expected ['Y']")
        table = self._decode_part(f"particles_{sample_id}")
        if set(table) != set(PARTICLE_COLUMNS):
            raise ValueError(f"particles_{sample_id} has channels {sorted(table)}")
        pattrs = self._parts[f"particles_{sample_id}"].attrs
        n = pattrs.get("particle_count")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"particle_count is {n!r}")
        cols = [table[c] for c in PARTICLE_COLUMNS]
        if any(c.shape != (1, max(n, 1)) for c in cols):
            raise ValueError(
                f"particle channels have shape {cols[0].shape}, expected (1, {max(n, 1)})"
            )
        particles = (
            np.stack([c[0, :n] for c in cols], axis=1) if n else np.zeros((0, 5), np.float32)
        )
        particles = particles.astype(cols[0].dtype, copy=False)
        attrs = self._parts[f"sample_{sample_id}"].attrs
        if attrs.get("id") != sample_id or pattrs.get("id") != sample_id:
            raise ValueError(
                f"lfsim.id attributes disagree with the part names ({attrs.get('id')!r})"
            )
        meta = {n_: attrs[n_] for n_ in _SAMPLE_FIELDS if n_ in attrs}
        extra = {k[len("attrs.") :]: v for k, v in attrs.items() if k.startswith("attrs.")}
        return _sample_from(sample_id, image["Y"], particles, meta, extra)

    def _layout_problems(self) -> list[tuple[int | None, str]]:
        return [(None, f"unexpected part {name!r}") for name in self._stray]


def open_shard(path: str | os.PathLike[str]) -> ShardReader:
    """Open a shard for reading; the format is detected from the file's first bytes.

    Reads only the metadata (and closes the file again). Raises FileNotFoundError when there
    is no file, :class:`CorruptShardError` when it is neither format, cannot be parsed or has
    another schema version.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        magic = fh.read(8)
    reader: ShardReader | None = None
    if magic == _H5_SIGNATURE:
        reader = _H5Reader(path)
    elif magic[:4] == _EXR_MAGIC:
        reader = _ExrReader(path)
    if reader is not None:
        reader._check_pair_root()
        return reader
    hint = f" (extension {path.suffix})" if path.suffix else ""
    raise CorruptShardError(
        path, None, f"neither an HDF5 nor an OpenEXR file{hint}: starts {magic!r}"
    )


def verify_shard(
    path: str | os.PathLike[str],
    expected_ids: Sequence[int] | None = None,
    *,
    check_sample: Callable[[Sample], None] | None = None,
) -> None:
    """Check a whole shard; raise :class:`CorruptShardError` on the first problem.

    Checks: the file opens and has schema version 1 or 2; it holds at least one
    sample, exactly ``expected_ids`` when given, and nothing the schema does not have; every
    sample reads completely (catches truncation) with the right dtypes and shapes; raw images all
    have one shape, are finite and lie in [0, 1]; particle tables are finite.

    ``check_sample(sample)``, when given, is called on every sample once it has passed these
    checks (in the same pass, so each sample is read once); what it raises propagates unchanged
    (``lfsim render`` checks there that a kept shard belongs to its run).
    """
    if expected_ids is not None:
        expected = [int(i) for i in expected_ids]
        if len(set(expected)) != len(expected):
            raise ValueError("expected_ids has duplicates")
    with open_shard(path) as reader:
        try:
            tomllib.loads(reader.config_toml)
        except tomllib.TOMLDecodeError as exc:
            raise CorruptShardError(path, None, f"config_toml is not TOML: {exc}") from None
        ids = reader.ids()
        if not ids:
            raise CorruptShardError(path, None, "no samples")
        if expected_ids is not None:
            have, want = set(ids), set(expected)
            missing = sorted(want - have)
            if missing:
                raise CorruptShardError(
                    path, missing[0], f"missing ({len(missing)} of {len(want)} expected ids absent)"
                )
            extra = sorted(have - want)
            if extra:
                raise CorruptShardError(path, extra[0], f"not expected ({len(extra)} extra ids)")
        try:
            problems = reader._layout_problems()
        except (OSError, KeyError, ValueError) as exc:
            raise CorruptShardError(path, None, f"cannot read the layout: {exc}") from exc
        if problems:
            raise CorruptShardError(path, *problems[0])
        shape = None
        frames = []
        for sid in ids:
            s = reader.read(sid)
            frames.append(_Frame(s.id, s.attrs))
            if shape is None:
                shape = s.raw.shape
            elif s.raw.shape != shape:
                raise CorruptShardError(path, sid, f"raw shape {s.raw.shape} differs from {shape}")
            problem = _check_values(s)
            if problem:
                raise CorruptShardError(path, sid, problem)
            if check_sample is not None:
                check_sample(s)
        if reader.is_pairs:
            problem = _pair_problem(frames, reader.root_attrs)
            if problem:
                raise CorruptShardError(path, None, problem)
        else:
            for f in frames:
                stray = [k for k in _PAIR_SAMPLE_KEYS if k in f.attrs]
                if stray:
                    raise CorruptShardError(
                        path,
                        f.id,
                        f"attribute {stray[0]!r} in a schema 1 shard (pairs are schema 2)",
                    )


@dataclass(frozen=True)
class _Frame:
    id: int
    attrs: dict[str, Any]


class PairNotFoundError(KeyError):
    """:func:`read_pair` found no such pair (or no pair shard); ``str()`` is the message."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _shard_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted(
            p for p in path.iterdir() if p.name.startswith("shard-") and p.suffix in (".h5", ".exr")
        )
        if not files:
            raise FileNotFoundError(f"{path}: no shard-*.h5 or shard-*.exr files")
        return files
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    return [path]


def read_pair(path_or_dir: str | os.PathLike[str], pair_id: int) -> dict[str, Any]:
    """Both frames of image pair ``pair_id`` from a pair shard (schema 2), or from the shard
    that holds it in a folder of shards (``lfsim render --flow ... --out DIR``).

    Returns a dict: ``raw_a``, ``raw_b`` (float32 (rows, cols) raw images, frames A and B),
    ``particles_a``, ``particles_b`` (float32 (P, 5) particle tables, ``PARTICLE_COLUMNS``; B's
    particles are A's advected by the flow over dt, less those that left the volume, plus those
    that came in), ``dt_s`` (float, s), ``flow`` (the flow spec, ``lfsim.fields.flows.parse_flow``
    reads it), ``pair_id``, ``config_toml`` (the camera config), ``path`` (the shard file),
    ``sample_a``, ``sample_b`` (the two :class:`Sample` objects, attrs included).

    Raises FileNotFoundError (no such file, or no shards in the folder),
    :class:`PairNotFoundError` (a KeyError: no pair ``pair_id``, or no pair shard: the message
    says which pairs there are), :class:`CorruptShardError` (a damaged shard).
    """
    if isinstance(pair_id, bool) or not isinstance(pair_id, numbers.Integral) or pair_id < 0:
        raise PairNotFoundError(f"pair id must be an integer >= 0 (got {pair_id!r})")
    pair_id = int(pair_id)
    path = Path(path_or_dir)
    seen: list[tuple[int, int]] = []
    any_pairs = False
    for f in _shard_files(path):
        with open_shard(f) as r:
            if not r.is_pairs:
                continue
            any_pairs = True
            pairs = r.pair_ids()
            if pairs:
                seen.append((pairs[0], pairs[-1]))
            if 2 * pair_id in r and 2 * pair_id + 1 in r:
                a, b = r.read(2 * pair_id), r.read(2 * pair_id + 1)
                for s, frame in ((a, 0), (b, 1)):
                    if s.attrs.get("pair_id") != pair_id or s.attrs.get("frame") != frame:
                        raise CorruptShardError(
                            f,
                            s.id,
                            f"is not frame {frame} of pair {pair_id} ({s.attrs.get('pair_id')!r}, {s.attrs.get('frame')!r})",
                        )
                return {
                    "raw_a": a.raw,
                    "raw_b": b.raw,
                    "particles_a": a.particles,
                    "particles_b": b.particles,
                    "dt_s": float(r.dt_s),
                    "flow": r.flow,
                    "pair_id": pair_id,
                    "config_toml": r.config_toml,
                    "path": str(f),
                    "sample_a": a,
                    "sample_b": b,
                }
    if not any_pairs:
        raise PairNotFoundError(
            f"{path}: holds no image pairs (schema 1 shards of single frames; render pairs with "
            "lfsim render --flow SPEC --dt S)"
        )
    have = ", ".join(f"{lo}..{hi}" if lo != hi else f"{lo}" for lo, hi in sorted(seen))
    raise PairNotFoundError(f"{path}: no pair {pair_id} (pairs there: {have or 'none'})")
