"""Reading what lfsim wrote: the shard format (re-exported from :mod:`lfsim.data.shards`, the one
contract between the packages, ``docs/shards.md``) and raw images from other files.

:func:`read_raw` accepts what ``python -m lftrain decode --input`` does: a sample of an HDF5 or
EXR shard, or any HDF5 file with a 2-D dataset ``raw`` at its root (``python -m lfsim white``
writes one).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from lfsim.camera.load import parse_config
from lfsim.common.finite import nonfinite
from lfsim.common.hdf5 import find_escape
from lfsim.common.settings import ConfigError
from lfsim.data.shards import (
    PARTICLE_COLUMNS,
    SCHEMA_VERSION,
    CorruptShardError,
    MissingFilterError,
    Sample,
    ShardReader,
    open_shard,
    verify_shard,
)

__all__ = [
    "PARTICLE_COLUMNS",
    "SCHEMA_VERSION",
    "CorruptShardError",
    "MissingFilterError",
    "Sample",
    "ShardReader",
    "open_shard",
    "verify_shard",
    "InputError",
    "read_input_bytes",
    "RawInput",
    "read_raw",
    "check_finite_raw",
    "check_confined",
    "shard_files",
    "config_from_toml",
]

_H5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"


class InputError(ValueError):
    """An input file that cannot be used; ``str()`` reads ``FILE: WHAT: message``."""

    def __init__(self, path: str | os.PathLike[str], what: str, message: str):
        self.path = str(path)
        self.what = what
        super().__init__(f"{self.path}: {what}: {message}")


def check_confined(f: h5py.File, path: str | os.PathLike[str]) -> None:
    """:class:`InputError` naming the file and the object when the open HDF5 input ``f`` would
    make its reader open another file: an external link, a virtual dataset, a dataset with
    external storage (:func:`lfsim.common.hdf5.find_escape`; an input is read only from the file
    named). Call it right after opening, before any lookup (one through an external link opens
    the other file)."""
    escape = find_escape(f)
    if escape is not None:
        raise InputError(path, escape.name, escape.reason)


def read_input_bytes(path: str | os.PathLike[str], n: int | None = None) -> bytes:
    """The first ``n`` bytes of an input file (all of it for ``None``), or
    :class:`InputError` naming the file where it cannot be read."""
    try:
        with open(path, "rb") as fh:
            return fh.read() if n is None else fh.read(n)
    except OSError as exc:
        raise InputError(path, "<file>", f"cannot read: {exc.strerror or exc}") from None


@dataclass(frozen=True)
class RawInput:
    """A raw image and where it came from."""

    raw: np.ndarray  # (rows, cols) float32
    config_toml: str | None  # the config it was made with, when the file says
    description: str  # "FILE sample 17" / "FILE:/raw"
    sample: Sample | None  # the shard sample, when it came from a shard


def config_from_toml(text: str, source: str):
    """Parse a config embedded in a file (a shard's ``config_toml``); text that is not TOML is
    a :class:`ConfigError` naming ``source`` (the file and the attribute), like a bad field."""
    if not isinstance(text, str):
        raise ConfigError(source, "<toml>", f"not text (got {type(text).__name__})")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "<toml>", f"invalid TOML: {exc}") from None
    return parse_config(data, source)


def _from_shard(path: Path, sample: int | None) -> RawInput:
    reader = open_shard(path)
    with reader:
        ids = reader.ids()
        if sample is None:
            if len(ids) != 1:
                shown = ", ".join(map(str, ids[:8])) + (" ..." if len(ids) > 8 else "")
                raise InputError(
                    path,
                    "sample",
                    f"the shard holds {len(ids)} samples ({shown}): pick one with --sample",
                )
            sample = ids[0]
        if sample not in reader:
            raise InputError(
                path, "sample", f"no sample {sample} (the shard holds {ids[0]} ... {ids[-1]})"
            )
        s = reader.read(sample)
        check_finite_raw(s.raw, path, f"sample {sample}: raw")
        return RawInput(s.raw, reader.config_toml, f"{path} sample {sample}", s)


def check_finite_raw(raw: np.ndarray, path: str | os.PathLike[str], what: str) -> None:
    """A raw image with no NaN or Inf pixel, else :class:`InputError` naming the file, the
    sample (``what``) and how many pixels are bad: decode, reconstruct, calibrate and MART would
    otherwise give NaN views, an all-NaN volume or all-zero views without a word."""
    why = nonfinite(raw, "pixels")
    if why:
        raise InputError(path, what, f"{why}: a damaged image")


def read_raw(path: str | os.PathLike[str], sample: int | None = None) -> RawInput:
    """Read a raw image from a shard sample or an HDF5 file with a root ``raw`` dataset.

    Args:
        path: an HDF5 / EXR shard, or an HDF5 file with a 2-D ``raw`` dataset at its root.
        sample: the sample id in a shard (may be omitted when the shard holds one sample).

    Raises:
        InputError: the file is missing, of another kind, has no such sample or no 2-D ``raw``.
        CorruptShardError: a shard that cannot be read.
    """
    path = Path(path)
    magic = read_input_bytes(path, 8)
    if magic[:4] == _EXR_MAGIC:
        return _from_shard(path, sample)
    if magic != _H5_SIGNATURE:
        raise InputError(path, "<file>", "neither an HDF5 file nor an OpenEXR shard")
    try:
        with h5py.File(path, "r", locking=False) as f:
            check_confined(f, path)
            is_shard = "samples" in f and "schema_version" in f.attrs
            if not is_shard:
                if sample is not None:
                    raise InputError(path, "sample", "--sample applies to shards only")
                if "raw" not in f or not isinstance(f["raw"], h5py.Dataset):
                    raise InputError(path, "raw", "no dataset 'raw' at the root (and not a shard)")
                ds = f["raw"]
                if ds.ndim != 2 or ds.dtype.kind not in "fiu":
                    raise InputError(
                        path,
                        "raw",
                        f"must be a 2-D real array (got {ds.dtype} with shape {ds.shape})",
                    )
                raw = np.asarray(ds[()], dtype=np.float32)
                cfg = f.attrs.get("config_toml")
                try:
                    cfg = cfg.decode() if isinstance(cfg, bytes) else cfg
                except UnicodeDecodeError as exc:
                    raise InputError(
                        path, "config_toml", f"not UTF-8 text (byte {exc.start}): a damaged file"
                    ) from None
                cfg = cfg if isinstance(cfg, str) else None
                check_finite_raw(raw, path, "raw")
                return RawInput(raw, cfg, f"{path}:/raw", None)
    except OSError as exc:
        raise InputError(path, "<file>", f"cannot read as HDF5: {exc}") from None
    return _from_shard(path, sample)


def shard_files(source: str | os.PathLike[str]) -> list[Path]:
    """The shards under ``source``: a shard file, or a folder's ``shard-*.h5`` / ``shard-*.exr``."""
    p = Path(source)
    if p.is_dir():
        files = sorted(
            q for q in p.iterdir() if q.name.startswith("shard-") and q.suffix in (".h5", ".exr")
        )
        if not files:
            raise InputError(p, "<folder>", "no shard-*.h5 / shard-*.exr files")
        return files
    if not p.exists():
        raise InputError(p, "<file>", "no such file or folder")
    return [p]
