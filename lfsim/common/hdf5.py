"""HDF5 inputs are read only from the file named (docs/reliability.md, "Inputs: confined to the
files named").

HDF5 lets one file make its reader open others: an **external link** (``h5py.ExternalLink``: a
name in this file for an object in another), a **virtual dataset** (its data mapped from datasets
of other files) and **external storage** (a dataset whose bytes lie in other raw files,
``Dataset.external``). h5py follows all three silently, so an input whose ``raw`` is one of them
made a command read a file the user never named, with exit status 0. :func:`find_escape` walks
an open file's links once (``H5Lvisit``: external links are seen, never followed) and opens each
dataset's creation properties (its layout and external files) and returns the first such object;
every reader of an HDF5 input calls it right after opening the file, before it looks anything up
(a lookup through an external link opens the other file already). Soft links within the file
are allowed.

The cost is a walk of the file's links and one property list per dataset: well under a ms for a
raw image, a VIEWS.h5 or a volume. A shard opens ~40 us per dataset (~15 ms for 100 samples), so
its reader checks the links at open (~0.5 ms) and each dataset as it reads it
(:func:`dataset_escape`, ~4 us next to ~1 ms for the read).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import h5py

from lfsim.common.errors import BadInput

__all__ = ["REFUSED", "Escape", "find_escape", "dataset_escape", "check_confined"]

#: the end of every refusal
REFUSED = "refused (an input is read only from the file named)"


@dataclass(frozen=True)
class Escape:
    """An object of an HDF5 file whose data would be read from another file.

    Attributes:
        name: the object's path in the file (``/raw``, ``/samples/3/raw``).
        what: what it is (``an external link to other.h5:/raw``).
    """

    name: str
    what: str

    def __str__(self) -> str:
        return f"{self.name} is {self.what}: {REFUSED}"

    @property
    def reason(self) -> str:
        """``what`` and the refusal, for messages that name the object themselves."""
        return f"{self.what}: {REFUSED}"


def _text(b: Any) -> str:
    return b.decode("utf-8", "backslashreplace") if isinstance(b, bytes) else str(b)


def _dataset_escape(name: str, dcpl: Any) -> Escape | None:
    if dcpl.get_layout() == h5py.h5d.VIRTUAL:
        n = dcpl.get_virtual_count()
        src = (
            f" mapped from {_text(dcpl.get_virtual_filename(0))}:"
            f"{_text(dcpl.get_virtual_dsetname(0))}"
            if n
            else ""
        )
        more = f" (and {n - 1} more)" if n > 1 else ""
        return Escape(name, f"a virtual dataset{src}{more}")
    n = dcpl.get_external_count()
    if n:
        first = _text(dcpl.get_external(0)[0])
        more = f" (and {n - 1} more)" if n > 1 else ""
        return Escape(name, f"a dataset stored in the external file {first}{more}")
    return None


def dataset_escape(ds: h5py.Dataset) -> Escape | None:
    """:class:`Escape` when the open dataset ``ds`` is virtual (``ds.is_virtual``) or has
    external storage (``ds.external``): h5py's cached creation properties, ~4 us. What a reader
    that checked only the links at open calls on each dataset before reading it
    (:class:`lfsim.data.shards.ShardReader`)."""
    name = ds.name or "?"
    if ds.is_virtual:
        maps = ds.virtual_sources()
        src = f" mapped from {maps[0].file_name}:{maps[0].dset_name}" if maps else ""
        more = f" (and {len(maps) - 1} more)" if len(maps) > 1 else ""
        return Escape(name, f"a virtual dataset{src}{more}")
    ext = ds.external
    if ext:
        more = f" (and {len(ext) - 1} more)" if len(ext) > 1 else ""
        return Escape(name, f"a dataset stored in the external file {_text(ext[0][0])}{more}")
    return None


def find_escape(f: h5py.Group, datasets: bool = True) -> Escape | None:
    """The first object below ``f`` (an open ``h5py.File`` or group) that reads another file: an
    external link (or another non-soft, non-hard link), a virtual dataset, or a dataset with
    external storage; None when everything lies in this file. Never follows a link out.

    ``datasets=False`` checks the links only (one ``H5Lvisit``, no object opened: ~0.2 ms for a
    shard of 40 samples, where opening every dataset costs ~40 us each); the caller then checks
    each dataset it reads with :func:`dataset_escape`."""
    gid = f.id
    base = f.name.rstrip("/")
    found: list[Escape] = []
    hard: list[bytes] = []

    def visit(name: bytes, info: Any) -> bool | None:
        kind = info.type
        if kind == h5py.h5l.TYPE_HARD:
            hard.append(name)
            return None
        if kind == h5py.h5l.TYPE_SOFT:
            return None  # a name for an object of this file (checked under its own name)
        where = f"{base}/{_text(name)}"
        if kind == h5py.h5l.TYPE_EXTERNAL:
            filename, target = gid.links.get_val(name)
            found.append(Escape(where, f"an external link to {_text(filename)}:{_text(target)}"))
        else:
            found.append(Escape(where, f"a user-defined link (type {kind})"))
        return True

    gid.links.visit(visit, info=True)
    if found or not datasets:
        return found[0] if found else None
    for name in hard:  # (a dataset with two hard links is checked twice: harmless)
        oid = h5py.h5o.open(gid, name)
        try:
            if not isinstance(oid, h5py.h5d.DatasetID):
                continue
            escape = _dataset_escape(f"{base}/{_text(name)}", oid.get_create_plist())
            if escape is not None:
                return escape
        finally:
            oid.close()
    return None


def check_confined(f: h5py.Group, path: Any, error: type[Exception] = BadInput) -> None:
    """Raise ``error("PATH: /raw is an external link to other.h5:/raw: refused ...")`` when
    :func:`find_escape` finds an object of ``f`` that reads another file."""
    escape = find_escape(f)
    if escape is not None:
        raise error(f"{path}: {escape}")
