"""Series of raw images (a folder, a glob) through one per-image job: one output per image in a
folder, or one HDF5 file holding all; finished outputs are kept when the command runs again
(``docs/images.md``, "Series").

* **Outputs**: ``--out DIR`` gets ``DIR/<stem>.h5`` per source ``<stem>.<ext>`` (plus side
  files such as ``<stem>.vti``); ``--out ALL.h5`` (a name ending in ``.h5`` / ``.hdf5``) one file
  whose main dataset is stacked along a new first axis (``views[i]``, ``volume[i]``), with the
  source file names in the dataset ``sources`` (and ``source_path``, ``source_sha256``,
  ``source_bytes``, ``inputs``).
* **What is finished**: every per-image output is written atomically (:mod:`lfsim.common.io`) and
  records its source (:func:`lftrain.data.images.source_record`: name, size, SHA-256 of the bytes)
  and the options that made it (:func:`lftrain.data.images.options_digest`). A rerun keeps an
  output whose records match and redoes one whose source or options changed, saying so. A file
  at an output's name that lftrain did not write as part of a series is refused (exit 2), never
  overwritten.
* **One HDF5 for all** is assembled from per-image parts kept in a hidden folder beside it
  (``.ALL.h5.parts/``), so a stopped run resumes from the finished parts; the parts are removed
  once ALL.h5 is written. A rerun takes the rows of the existing ALL.h5 whose records match.
* **Ctrl-C / SIGTERM**: only whole outputs exist at any moment (exit 130 / 143); the same
  command resumes. One series at a time writes into an output (a lock file beside it).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from lfsim.common.errors import BadInput, environment_failure
from lfsim.common.hdf5 import check_confined
from lfsim.common.io import hdf5_bytes, hold_lock, write_bytes
from lfsim.common.names import check_plain_name
from lftrain.data.images import options_digest, source_record
from lftrain.data.shards import read_input_bytes

__all__ = ["SINGLE_FILE_SUFFIXES", "SeriesPlan", "SeriesJob", "plan_series", "run_series"]

#: an --out with one of these suffixes is one HDF5 file holding the whole series
SINGLE_FILE_SUFFIXES = (".h5", ".hdf5")
#: what a refused output name (one that would leave --out) tells the user to do
_RENAME = "rename the input (its output is named after it, inside --out)"
#: attributes of a per-image output that differ from image to image -> their dataset in ALL.h5
_PER_ITEM = {
    "source": "sources",
    "input": "inputs",
    "source_path": "source_path",
    "source_bytes": "source_bytes",
    "source_sha256": "source_sha256",
    "seconds": "seconds",
}


@dataclass(frozen=True)
class SeriesPlan:
    """The sources of a series and where their outputs go.

    Attributes:
        sources: the input files, in natural order.
        out: ``--out`` (a folder, or one HDF5 file when ``single_file``).
        single_file: whether ``out`` is one HDF5 file for all.
        stems: each source's output name without suffix (its file name's stem).
        folder: where the per-image outputs go (``out``, or the parts folder beside ALL.h5).
    """

    sources: tuple[Path, ...]
    out: Path
    single_file: bool
    stems: tuple[str, ...]
    folder: Path

    def output(self, i: int, suffix: str = ".h5") -> Path:
        """The per-image output of source ``i`` (``suffix``: ``.h5``, ``.vti``, ``.png``): always
        directly in ``folder`` (a name that would leave it is BadInput, naming the source)."""
        name = check_plain_name(f"{self.stems[i]}{suffix}", f"--input {self.sources[i]}", _RENAME)
        return self.folder / name


def plan_series(
    sources: list[Path], out: str, inputs: tuple = (), stems: list[str] | None = None
) -> SeriesPlan:
    """The plan of a series into ``out``; refuses (BadInput) two sources of one stem (their
    outputs would collide), an ``out`` that is one of the sources or inputs, and an output folder
    that is a file or an ALL.h5 that is a folder. ``stems``: the output names when they are not
    the sources' file stems (``lftrain piv``: one output per pair, several pairs per file)."""
    out_p = Path(out)
    single = out_p.suffix.lower() in SINGLE_FILE_SUFFIXES
    if single and out_p.is_dir():
        raise BadInput(f"--out {out} is a folder; name a file (ALL.h5) or a folder without .h5")
    if not single and out_p.exists() and not out_p.is_dir():
        raise BadInput(
            f"--out {out} is a file: a series writes one output per image into a folder "
            "(or give a name ending in .h5 for one file holding all)"
        )
    if single and out_p.exists():  # a folder or glob that matches ALL.h5 itself: not an input
        sources = [s for s in sources if not (s.exists() and os.path.samefile(s, out_p))]
        if not sources:
            raise BadInput(f"--input matches only --out {out} itself")
    if not single and out_p.is_dir():
        for src in sources:
            if os.path.samefile(src.parent, out_p):
                raise BadInput(
                    f"--out {out} is the folder of the input {src}: its outputs would be read as "
                    "inputs on the next run; write them into another folder"
                )
    for src in [*sources, *(Path(i) for i in inputs if i)]:
        if src.exists() and out_p.exists() and os.path.samefile(src, out_p):
            raise BadInput(f"--out {out} is the command's own input {src}: write elsewhere")
    seen: dict[str, Path] = {}
    given, stems = stems, []
    for i, src in enumerate(sources):
        stem = src.stem if given is None else given[i]
        if stem in seen:
            raise BadInput(
                f"--input: {seen[stem]} and {src} would both write {stem}.h5: rename one or "
                "narrow the glob"
            )
        seen[stem] = src
        check_plain_name(f"{stem}.h5", f"--input {src}", _RENAME)  # before any work
        stems.append(stem)
    folder = out_p.parent / f".{out_p.name}.parts" if single else out_p
    return SeriesPlan(tuple(sources), out_p, single, tuple(stems), folder)


@dataclass
class SeriesJob:
    """What a command does per image.

    Attributes:
        prog: ``lftrain decode`` / ``lftrain reconstruct`` (named in messages).
        options: the options that make an output what it is (recorded; a change redoes it).
        work: ``work(source, data, attrs, out, sides)`` writes the output ``out`` (HDF5,
            atomically, with the attributes ``attrs`` added) and its side files ``sides``
            ({suffix: path}); ``data`` is the source's bytes. Returns a one-line summary.
        stack: the dataset stacked along a new first axis in ALL.h5 (``views``, ``volume``).
        sides: side-file suffixes per image (``.vti``, ``.png``); refused with ALL.h5.
        read: ``read(i, source) -> (data, record)``, the data handed to ``work`` and the
            source record (:func:`lftrain.data.images.source_record`'s keys, and ``label``
            naming the item in messages) of item ``i``; None: the file's bytes and their record.
        unit: what an item is called in the bar and the summary ("image", "pair").
        finish: ``finish(outputs)`` with every item's output path (in order), after the last
            item and still holding the lock (``lftrain piv``: the statistics of the series).
    """

    prog: str
    options: dict[str, Any]
    work: Callable[[Path, bytes, dict[str, Any], Path, dict[str, Path]], str]
    stack: str
    sides: tuple[str, ...] = ()
    counts: dict[str, int] = field(default_factory=lambda: {"done": 0, "kept": 0, "redone": 0})
    read: Callable[[int, Path], tuple[Any, dict[str, Any]]] | None = None
    unit: str = "image"
    finish: Callable[[list[Path]], None] | None = None


def _read_record(path: Path) -> dict[str, Any] | None:
    """The series record of an existing output (its attributes), or None when it holds none
    (not a series output of lftrain) or cannot be read as HDF5."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            check_confined(f, path)  # BadInput: a previous output is read only from itself
            a = f.attrs
            if "options_sha256" not in a or "source_sha256" not in a:
                return None
            return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in a.items()}
    except (OSError, ValueError):
        return None


def _verdict(
    record: dict[str, Any] | None, sha: str, options_sha: str, path: Path, prog: str
) -> str:
    """ "kept" (same source and options), "source" / "options" (which changed)."""
    if record is None:
        raise BadInput(
            f"{path}: already there and not an output of a '{prog}' series (no source/options "
            "record): move it away or write elsewhere; it is not overwritten"
        )
    if str(record.get("source_sha256")) != sha:
        return "source"
    if str(record.get("options_sha256")) != options_sha:
        return "options"
    return "kept"


@contextlib.contextmanager
def _lock(plan: SeriesPlan, prog: str) -> Iterator[None]:
    where = plan.out.parent if plan.single_file else plan.out
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise environment_failure(exc, exc.filename or where) from None
    name = f".{plan.out.name}.lock" if plan.single_file else ".lftrain-series.lock"
    with hold_lock(where / name, what=f"--out {plan.out}: another {prog} series is writing it"):
        yield


def run_series(plan: SeriesPlan, job: SeriesJob, *, progress: bool | None = None) -> str:
    """Run ``job`` over the plan's sources (a tqdm bar on stderr; ``progress=None``: only on a
    terminal); returns the closing summary line. Finished outputs are kept (module docstring)."""
    if plan.single_file and job.sides:
        raise BadInput(
            f"{', '.join('--' + s.lstrip('.') for s in job.sides)} with one HDF5 for the whole "
            f"series ({plan.out}): give --out a folder to have them per image"
        )
    options_json, options_sha = options_digest(job.options)
    previous = _previous_rows(plan, job) if plan.single_file else {}
    rows: list[tuple[str, Any]] = []  # per source: ("part", path) or ("previous", index)
    with _lock(plan, job.prog):
        bar = tqdm(
            plan.sources, desc=job.prog.split()[-1], unit=job.unit, file=sys.stderr,
            disable=(not progress) if progress is not None else None, dynamic_ncols=True,
        )  # fmt: skip
        for i, src in enumerate(bar):
            if job.read is None:
                data = read_input_bytes(src)
                rec = source_record(src, data)
            else:
                data, rec = job.read(i, src)
            out = plan.output(i)
            sides = {s: plan.output(i, s) for s in job.sides}
            prev = previous.get(rec["source"])
            if prev is not None and prev[0] == rec["source_sha256"] and prev[1] == options_sha:
                rows.append(("previous", prev[2]))
                job.counts["kept"] += 1
                continue
            why = None
            if prev is not None:  # in the previous ALL.h5, from another image or options
                why = "source" if prev[0] != rec["source_sha256"] else "options"
            if out.exists():
                why = _verdict(_read_record(out), rec["source_sha256"], options_sha, out, job.prog)
                if why == "kept" and all(p.exists() for p in sides.values()):
                    rows.append(("part", out))
                    job.counts["kept"] += 1
                    continue
            was = out if out.exists() else plan.out
            attrs = {**rec, "options": options_json, "options_sha256": options_sha}
            line = job.work(src, data, attrs, out, sides)
            rows.append(("part", out))
            if why in ("source", "options"):
                job.counts["redone"] += 1
                what = f"the {job.unit}" if why == "source" else "the options"
                bar.write(
                    f"{job.prog}: {rec.get('label', src)}: redone ({what} changed since {was} "
                    "was written)",
                    file=sys.stderr,
                )
            else:
                job.counts["done"] += 1
            if line and not bar.disable:
                bar.set_postfix_str(line, refresh=False)
        bar.close()
        if job.finish is not None:
            job.finish([plan.output(i) for i in range(len(plan.sources))])
        if plan.single_file:
            _combine(plan, job, rows, options_json, options_sha)
    c, n = job.counts, len(plan.sources)
    kept = f", {c['kept']} kept (finished before: same {job.unit} and options)" if c["kept"] else ""
    redone = f", {c['redone']} redone ({job.unit} or options changed)" if c["redone"] else ""
    return f"{job.prog}: {n} {job.unit}s: {c['done']} done now{redone}{kept} -> {plan.out}"


# --------------------------------------------------------------------------------------------
# one HDF5 for all


def _previous_rows(plan: SeriesPlan, job: SeriesJob) -> dict[str, tuple[str, str, int]]:
    """{source name: (source_sha256, options_sha256, row)} of an existing ALL.h5; refuses a
    file there that is not one (naming it)."""
    if not plan.out.exists():
        return {}
    try:
        with h5py.File(plan.out, "r", locking=False) as f:
            check_confined(f, plan.out)
            if "sources" not in f or "options_sha256" not in f.attrs or job.stack not in f:
                raise OSError
            names = [_text(v) for v in f["sources"][()]]
            shas = [_text(v) for v in f["source_sha256"][()]]
            opt = _text(f.attrs["options_sha256"])
    except (OSError, ValueError):
        raise BadInput(
            f"{plan.out}: already there and not a '{job.prog}' series file (no sources/options "
            "record): move it away or write elsewhere; it is not overwritten"
        ) from None
    return {n: (s, opt, i) for i, (n, s) in enumerate(zip(names, shas, strict=True))}


def _text(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _combine(
    plan: SeriesPlan, job: SeriesJob, rows: list[tuple[str, Any]], options_json: str, sha: str
) -> None:
    """Write ALL.h5 from the parts and the kept rows of the previous ALL.h5 (in memory, then
    atomically: :func:`lfsim.common.io.write_bytes`); then remove the parts folder. Nothing is written
    when every row is the previous file's, in the same order."""
    if all(kind == "previous" for kind, _ in rows) and [r for _, r in rows] == list(
        range(len(rows))
    ):
        with h5py.File(plan.out, "r", locking=False) as f:
            check_confined(f, plan.out)
            if len(f["sources"]) == len(rows):
                shutil.rmtree(plan.folder, ignore_errors=True)
                return
    with contextlib.ExitStack() as stack:
        old = stack.enter_context(h5py.File(plan.out, "r", locking=False)) if any(
            k == "previous" for k, _ in rows
        ) else None  # fmt: skip
        if old is not None:
            check_confined(old, plan.out)
        parts = {}

        def item(i: int):
            kind, ref = rows[i]
            if kind == "previous":
                g = old
                data = g[job.stack][ref]
                per = {k: g[d][ref] for k, d in _PER_ITEM.items() if d in g}
                return g, data, per
            if ref not in parts:
                parts[ref] = stack.enter_context(h5py.File(ref, "r", locking=False))
                check_confined(parts[ref], ref)
            g = parts[ref]
            per = {k: g.attrs[k] for k in _PER_ITEM if k in g.attrs}
            return g, g[job.stack][()], per

        first, data0, _ = item(0)

        def fill(f) -> None:
            n = len(rows)
            shape = data0.shape
            chunks = (1, *(1,) * max(len(shape) - 2, 0), *shape[-2:]) if len(shape) >= 2 else None
            ds = f.create_dataset(
                job.stack, shape=(n, *shape), dtype=data0.dtype, chunks=chunks,
                compression="gzip", compression_opts=4,
            )  # fmt: skip
            per_item: dict[str, list] = {k: [] for k in _PER_ITEM}
            for i in range(n):
                g, data, per = item(i)
                if data.shape != shape:
                    raise BadInput(
                        f"--out {plan.out}: {plan.sources[i]} gives {job.stack} of shape "
                        f"{data.shape}, {plan.sources[0]} {shape}: one file holds images of one "
                        "camera and options; give --out a folder instead"
                    )
                ds[i] = data
                for k in _PER_ITEM:
                    per_item[k].append(per.get(k))
            for name, obj in first.items():  # shared datasets (uv, lens_x, ...) from the first
                if name not in (job.stack, *_PER_ITEM.values()) and isinstance(obj, h5py.Dataset):
                    f.create_dataset(name, data=obj[()])
            for k, values in per_item.items():
                if all(v is None for v in values):
                    continue
                key = _PER_ITEM[k]
                if k == "source_bytes":
                    f.create_dataset(key, data=np.asarray(values, dtype=np.int64))
                elif k == "seconds":
                    f.create_dataset(key, data=np.asarray(values, dtype=np.float64))
                else:
                    f.create_dataset(
                        key, data=[_text(v) for v in values], dtype=h5py.string_dtype()
                    )
            attrs = {k: v for k, v in first.attrs.items() if k not in _PER_ITEM}
            attrs.update(
                {
                    "options": options_json,
                    "options_sha256": sha,
                    "count": n,
                    "series_layout": f"{job.stack}[i] is the output of sources[i] (the source "
                    "file names; source_path, source_sha256, source_bytes, inputs alike)",
                }
            )
            f.attrs.update(attrs)

        payload = hdf5_bytes(fill)
    write_bytes(plan.out, payload)
    shutil.rmtree(plan.folder, ignore_errors=True)
