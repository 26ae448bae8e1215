"""A series of image pairs through ``lftrain piv``: volumes, then a field per pair, then the
ensemble statistics (docs/piv.md, "Series and formats"; docs/recording-to-fields.md).

* **Pairs** (:class:`PairSource`): every pair of a pair shard or a folder of them (``lfsim render
  --flow``, :func:`shard_pairs`), or a real camera's frames (:func:`frame_pairs`): two lists
  (``--frames-a``, ``--frames-b``, paired in natural order), one list taken in twos (``--pairing
  pairs``: 1+2, 3+4, ..., PIVlab's "pairwise"), in a sliding sequence (``sequence``: 1+2, 2+3,
  ..., time-resolved), or one double-frame file per pair (``double``: a 2-page TIFF, page 0 frame
  A, or one image of twice the sensor's rows, frame A on top).
* **Resumable** through :func:`lftrain.data.series.run_series` (the machinery of decode's and
  reconstruct's series): each pair's FIELD.h5 records its source (the pair's pixels: SHA-256)
  and the options that made it; a rerun keeps finished pairs, redoes changed ones; Ctrl-C keeps
  the whole ones (each output written atomically); one series per folder (a lock).
* **Statistics** (:func:`statistics_bytes`, ``statistics.h5`` in the folder): recomputed from the
  pairs' field files whenever the series finishes (also when every pair was kept), written
  atomically.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lfsim.common.errors import BadInput
from lfsim.common.io import hdf5_bytes, output_file, write_bytes
from lfsim.common.names import check_plain_name
from lftrain.data.images import expand_inputs, load_raw, read_image
from lftrain.data.shards import read_input_bytes
from lftrain.piv import field as field_module
from lftrain.piv.core import FLAG_NO_PEAK, FLAG_OUTLIER, FLAG_UNREPLACED
from lftrain.piv.field import (
    VectorField,
    Volume,
    field_bytes,
    field_vti_bytes,
    read_field,
    slices_png_bytes,
)
from lftrain.piv.formats import SUFFIXES, field_data, format_bytes, vti_bytes

__all__ = [
    "STATISTICS",
    "STATISTICS_FORMAT",
    "PAIRINGS",
    "PairSource",
    "shard_pairs",
    "frame_pairs",
    "read_frame_pair",
    "side_suffixes",
    "write_field_outputs",
    "pair_record",
    "statistics_bytes",
    "write_statistics",
    "summary",
    "ENSEMBLE",
    "EnsembleVolumes",
    "ensemble_digest",
    "ensemble_kept",
]

#: the statistics file of a series, in its folder
STATISTICS = "statistics.h5"
STATISTICS_FORMAT = "lftrain-piv-statistics"
#: the names a pair's output may not take (the series' own files)
_RESERVED = {"statistics", "ensemble"}
#: how one list of frames makes pairs (--pairing)
PAIRINGS = ("pairs", "sequence", "double")
#: a vector that is not an outlier, not replaced and finite is valid (statistics)
_INVALID = FLAG_OUTLIER | FLAG_NO_PEAK | FLAG_UNREPLACED


@dataclass(frozen=True)
class PairSource:
    """One pair of a series: ``stem`` its output name, ``path`` the file it comes from (the
    shard, frame A's file, the double-frame file), ``label`` what messages call it; a shard's
    ``pair_id``, or frame B's file ``path_b``, or ``double`` for a double-frame file."""

    stem: str
    path: Path
    label: str
    pair_id: int | None = None
    path_b: Path | None = None
    double: bool = False


def _stem(name: str, where: str) -> str:
    check_plain_name(f"{name}.h5", where, "rename the input (its output is named after it)")
    if name.lower() in _RESERVED:
        raise BadInput(
            f"{where}: its output would be {name}.h5, the series' own file: rename the input"
        )
    return name


def shard_pairs(path: str | os.PathLike[str], what: str = "--input") -> list[PairSource]:
    """Every pair of a pair shard or a folder of them, in id order: outputs ``pair-00000`` ...
    (the pair id, so a shard's pairs keep their names whatever else the folder holds)."""
    from lftrain.piv.flows_protocol import list_pairs  # heavy: torch (flows_protocol's imports)

    inp = list_pairs(path, what)
    return [
        PairSource(
            _stem(f"pair-{pid:05d}", f"{what} {f}"), Path(f), f"{Path(f).name} pair {pid}", pid
        )
        for f, pid, _ in inp.pairs
    ]


def _files(text: str, what: str) -> list[Path]:
    files = expand_inputs(text, what)
    if files is None:
        p = Path(text)
        if not p.is_file():
            raise BadInput(f"{what} {text}: no such file, folder or matching glob")
        files = [p]
    images = [f for f in files if f.suffix.lower() in (".tif", ".tiff", ".png")]
    if not images:
        raise BadInput(f"{what} {text}: no TIFF or PNG frames")
    return images


def frame_pairs(
    frames_a: str | None = None,
    frames_b: str | None = None,
    frames: str | None = None,
    pairing: str = "pairs",
) -> list[PairSource]:
    """The pairs of a real camera's frames (module docstring): ``frames_a`` with ``frames_b``
    (same count), or ``frames`` with ``pairing``. Each output is named after its frame A's file
    stem (a double-frame file's stem). BadInput naming the option for counts that do not pair."""
    if frames is not None:
        if frames_a or frames_b:
            raise BadInput("--frames and --frames-a/--frames-b: give one list or two, not both")
        files = _files(frames, "--frames")
        if pairing == "double":
            return [
                PairSource(_stem(f.stem, f"--frames {f}"), f, f.name, double=True) for f in files
            ]
        if pairing == "pairs":
            if len(files) % 2:
                raise BadInput(
                    f"--frames {frames}: {len(files)} frames, an odd count: --pairing pairs takes "
                    "them two by two (1+2, 3+4, ...); the last has no partner"
                )
            ab = [(files[i], files[i + 1]) for i in range(0, len(files), 2)]
        elif pairing == "sequence":
            if len(files) < 2:
                raise BadInput(f"--frames {frames}: one frame; a pair needs two")
            ab = list(zip(files[:-1], files[1:], strict=True))
        else:
            raise BadInput(f"--pairing {pairing}: one of {', '.join(PAIRINGS)}")
    else:
        if not (frames_a and frames_b):
            raise BadInput("--frames-a and --frames-b go together")
        a, b = _files(frames_a, "--frames-a"), _files(frames_b, "--frames-b")
        if len(a) != len(b):
            raise BadInput(
                f"--frames-a {frames_a}: {len(a)} frames, --frames-b {frames_b}: {len(b)}: "
                "frame A and frame B pair in natural order, one each"
            )
        ab = list(zip(a, b, strict=True))
    out, seen = [], {}
    for fa, fb in ab:
        stem = _stem(fa.stem, f"--frames {fa}")
        if stem in seen:
            raise BadInput(f"--frames: {seen[stem]} and {fa} would both write {stem}.h5")
        seen[stem] = fa
        out.append(PairSource(stem, fa, f"{fa.name} + {fb.name}", path_b=fb))
    return out


def _pages(src: PairSource, data: bytes) -> tuple[Any, Any]:
    """Frames A and B of a double-frame file as :class:`lftrain.data.images.ImageFile`: a TIFF of
    exactly 2 pages, or one image (TIFF, PNG) of an even number of rows, A the top half."""
    import tifffile  # heavy: tifffile

    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        try:
            with tifffile.TiffFile(io.BytesIO(data)) as tf:
                pages = len(tf.pages)
                if pages == 2:
                    parts = []
                    for page in tf.pages:
                        buf = io.BytesIO()  # each page as a one-page TIFF: read_image checks it
                        tifffile.imwrite(
                            buf, page.asarray(), photometric=page.photometric,
                            bitspersample=page.bitspersample if page.dtype.kind == "u" else None,
                        )  # fmt: skip
                        parts.append(read_image(src.path, buf.getvalue()))
                    return parts[0], parts[1]
        except BadInput:
            raise
        except Exception as exc:  # noqa: BLE001 - tifffile raises many kinds; the file is named
            raise BadInput(f"--frames {src.path}: cannot read as TIFF: {exc}") from None
        if pages > 2:
            raise BadInput(
                f"--frames {src.path}: a TIFF of {pages} pages; a double-frame file holds 2 "
                "(frame A, frame B)"
            )
    image = read_image(src.path, data)
    rows = image.pixels.shape[0]
    if rows % 2:
        raise BadInput(
            f"--frames {src.path}: one image of {rows} rows (odd): --pairing double takes a "
            "2-page TIFF or one image of frames A (top) and B (bottom) stacked"
        )
    top, bottom = image.pixels[: rows // 2], image.pixels[rows // 2 :]
    return (type(image)(top, image.fmt, image.path, image.bits_per_sample),
            type(image)(bottom, image.fmt, image.path, image.bits_per_sample))  # fmt: skip


def read_frame_pair(src: PairSource, norm) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(frame A, frame B, source record) of a frame pair, both normalised by ``norm``
    (:class:`lftrain.data.images.Normalisation`: bit depth, dark, white); the record's
    ``source_sha256`` is of both files' bytes (A then B), so a changed frame redoes the pair."""
    data_a = read_input_bytes(src.path)
    h = hashlib.sha256(data_a)
    size = len(data_a)
    if src.double:
        a_img, b_img = _pages(src, data_a)
        raw = []
        for what, img in (("A", a_img), ("B", b_img)):
            r = norm.apply(norm.unit(img), f"{src.path} frame {what}")
            raw.append(np.asarray(r, dtype=np.float32))
        raw_a, raw_b = raw
    else:
        data_b = read_input_bytes(src.path_b)
        h.update(b"\0frame B\0")
        h.update(data_b)
        size += len(data_b)
        raw_a = np.asarray(load_raw(src.path, None, norm, data_a).raw, dtype=np.float32)
        raw_b = np.asarray(load_raw(src.path_b, None, norm, data_b).raw, dtype=np.float32)
    record = {
        "source": src.label,
        "source_path": str(src.path) + (f" + {src.path_b}" if src.path_b else ""),
        "source_bytes": size,
        "source_sha256": h.hexdigest(),
        "label": src.label,
    }
    return raw_a, raw_b, record


def pair_record(src: PairSource, pair: dict) -> dict[str, Any]:
    """The source record of a shard's pair: the SHA-256 of both raw images, both particle
    tables (the truth method reads them), dt and the camera config."""
    h = hashlib.sha256()
    for key in ("raw_a", "raw_b", "particles_a", "particles_b"):
        a = np.ascontiguousarray(pair[key])
        h.update(f"{key}:{a.dtype.str}:{a.shape}\0".encode())
        h.update(a.tobytes())
    h.update(f"dt_s={pair['dt_s']!r}\0{pair['config_toml']}".encode())
    return {
        "source": src.label,
        "source_path": str(src.path),
        "source_bytes": int(pair["raw_a"].nbytes + pair["raw_b"].nbytes),
        "source_sha256": h.hexdigest(),
        "label": src.label,
    }


# --------------------------------------------------------------------------------------------
# a field and its side files


def side_suffixes(formats: Sequence[str], vti: bool, png: bool) -> tuple[str, ...]:
    """The side files of a field besides FIELD.h5: one suffix per format (``.nc``, ``.dat``,
    ``.mat``), ``.vti``, ``.png``."""
    out = [SUFFIXES[f] for f in formats if f != "h5"]
    return (*out, *([".vti"] if vti else []), *([".png"] if png else []))


def write_field_outputs(
    out: str | os.PathLike[str],
    vf: VectorField,
    sides: dict[str, Path],
    *,
    png_component: str = "v",
    inputs: Sequence = (),
    title: str = "",
) -> None:
    """FIELD.h5 at ``out`` and its side files ({suffix: path}: ``.nc``, ``.dat``, ``.mat`` of
    :mod:`lftrain.piv.formats`, ``.vti``, ``.png``). The side files are written to temporary
    files first and renamed into place after FIELD.h5: all of them or none."""
    payload = field_bytes(vf)
    formats = {v: k for k, v in SUFFIXES.items()}
    data = field_data(payload) if any(s in formats for s in sides) else None
    with contextlib.ExitStack() as stack:
        for suffix, path in sides.items():
            what = f"--format {formats[suffix]}" if suffix in formats else f"--{suffix[1:]}"
            tmp = stack.enter_context(output_file(path, what=what, inputs=inputs))
            if suffix in formats:
                tmp.write_bytes(format_bytes(formats[suffix], data, title))
            elif suffix == ".vti":
                tmp.write_bytes(field_vti_bytes(vf))
            else:
                tmp.write_bytes(slices_png_bytes(vf, png_component))
        field_module.write_field(out, vf, inputs=inputs)


# --------------------------------------------------------------------------------------------
# statistics


def _read(path: Path, names: Sequence[str]) -> dict[str, Any]:
    try:
        d = read_field(path)
    except OSError as exc:
        raise BadInput(f"{path}: not a readable FIELD.h5 ({exc})") from None
    missing = [n for n in ("x_mm", "y_mm", "z_mm", *names) if n not in d]
    if missing:
        raise BadInput(f"{path}: not a FIELD.h5 of lftrain piv (no {', '.join(missing)})")
    return d


def statistics_bytes(fields: Sequence[Path]) -> bytes:
    """statistics.h5 (docs/piv.md, "Series and formats") of the field files ``fields``, in
    memory: the ensemble mean ``u_mean_vox`` ..., the RMS fluctuations ``u_rms_vox`` ..., the
    Reynolds stresses ``uu_vox2``, ``vv_vox2``, ``ww_vox2``, ``uv_vox2``, ``uw_vox2``,
    ``vw_vox2`` (means of the products of the fluctuations, population: divided by the count),
    the same in mm/s and (mm/s)² (``u_mean_mm_s``, ``uu_mm2_s2`` ...) when every pair has the
    same dt, and ``valid_count`` (pairs whose vector there is valid: not flagged, finite); every
    statistic is over the valid vectors only, NaN where none is. BadInput naming the file for a
    field of another grid."""
    if not fields:
        raise ValueError("no fields")
    comps = ("u_vox", "v_vox", "w_vox")
    first = _read(Path(fields[0]), comps)
    grid = [np.asarray(first[k]) for k in ("x_mm", "y_mm", "z_mm")]
    stacks: dict[str, list[np.ndarray]] = {c: [] for c in comps}
    valid, dts = [], []
    for path in fields:
        d = first if path == fields[0] else _read(Path(path), comps)
        for k, g in zip(("x_mm", "y_mm", "z_mm"), grid, strict=True):
            if np.shape(d[k]) != g.shape or not np.allclose(d[k], g, rtol=0, atol=1e-9):
                raise BadInput(
                    f"{path}: {k} differs from {fields[0]}'s: the statistics of a series need "
                    "one grid (same camera, windows and overlap)"
                )
        ok = np.ones(d["u_vox"].shape, bool)
        if "flags" in d:
            ok &= (np.asarray(d["flags"]) & _INVALID) == 0
        for c in comps:
            stacks[c].append(np.asarray(d[c], dtype=np.float64))
            ok &= np.isfinite(stacks[c][-1])
        valid.append(ok)
        dts.append(float(d["attrs"]["dt_s"]) if "dt_s" in d["attrs"] else None)
    ok = np.stack(valid)
    count = ok.sum(axis=0)
    spacing = np.asarray(first["attrs"].get("spacing_mm", (np.nan,) * 3), dtype=np.float64)
    dt = dts[0] if dts[0] is not None and all(t == dts[0] for t in dts) else None
    values = {c[0]: np.where(ok, np.stack(stacks[c]), 0.0) for c in comps}
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = {c: values[c].sum(axis=0) / count for c in "uvw"}
        fluct = {c: np.where(ok, values[c] - mean[c], 0.0) for c in "uvw"}
        cov = {
            a + b: (fluct[a] * fluct[b]).sum(axis=0) / count
            for a, b in (("u", "u"), ("v", "v"), ("w", "w"), ("u", "v"), ("u", "w"), ("v", "w"))
        }
    scale = {c: spacing[i] / dt if dt else None for i, c in enumerate("uvw")}
    out: dict[str, np.ndarray] = {}
    for c in "uvw":
        out[f"{c}_mean_vox"] = mean[c]
    for c in "uvw":
        out[f"{c}_rms_vox"] = np.sqrt(cov[c + c])
    for k, v in cov.items():
        out[f"{k}_vox2"] = v
    if dt:
        for c in "uvw":
            out[f"{c}_mean_mm_s"] = mean[c] * scale[c]
        for c in "uvw":
            out[f"{c}_rms_mm_s"] = np.sqrt(cov[c + c]) * scale[c]
        for k, v in cov.items():
            out[f"{k}_mm2_s2"] = v * scale[k[0]] * scale[k[1]]

    def fill(f) -> None:
        for k, g in zip(("x_mm", "y_mm", "z_mm"), grid, strict=True):
            f.create_dataset(k, data=np.asarray(g, dtype=np.float64))
        for k, v in out.items():
            f.create_dataset(k, data=np.where(count > 0, v, np.nan).astype(np.float32))
        f.create_dataset("valid_count", data=count.astype(np.int32))
        f.create_dataset("fields", data=[Path(p).name for p in fields], dtype=h5py.string_dtype())
        a = first["attrs"]
        attrs = {
            "format": STATISTICS_FORMAT,
            "version": 1,
            "pairs": len(fields),
            "layout": "arrays [iz, iy, ix] over the window centres x_mm, y_mm, z_mm; mean, rms "
            "and Reynolds stresses (covariances of the fluctuations, divided by the count) over "
            "the valid vectors of the pairs (flags 0, finite); valid_count: how many",
        }
        for k in ("window", "overlap", "passes", "windows", "step_vox", "spacing_mm", "method",
                  "input", "flow", "run", "interpolation"):  # fmt: skip
            if k in a:
                attrs[k] = a[k]
        if dt:
            attrs["dt_s"] = dt
        f.attrs.update(attrs)

    return hdf5_bytes(fill)


def write_statistics(
    folder: Path,
    fields: Sequence[Path],
    formats: Sequence[str] = ("h5",),
    inputs: Sequence = (),
    vti: bool = False,
) -> Path:
    """statistics.h5 (:func:`statistics_bytes`) in ``folder`` and its other formats beside it
    (``statistics.nc`` ...; with ``vti`` also ``statistics.vti``,
    :func:`lftrain.piv.formats.vti_bytes`), the side files renamed into place after it;
    returns its path."""
    path = Path(folder) / STATISTICS
    payload = statistics_bytes(fields)
    data = field_data(payload)
    with contextlib.ExitStack() as stack:
        for fmt in formats:
            if fmt == "h5":
                continue
            side = path.with_suffix(SUFFIXES[fmt])
            tmp = stack.enter_context(output_file(side, what=f"--format {fmt}", inputs=inputs))
            tmp.write_bytes(format_bytes(fmt, data, "lftrain piv statistics"))
        if vti:
            tmp = stack.enter_context(output_file(path.with_suffix(".vti"), what="--vti"))
            tmp.write_bytes(vti_bytes(data))
        write_bytes(path, payload, inputs=inputs)
    return path


def summary(path: Path) -> str:
    """One line about statistics.h5: pairs, valid share, the mean of the mean field."""
    with h5py.File(path, "r") as f:
        n = int(f.attrs["pairs"])
        count = f["valid_count"][()]
        unit = "mm_s" if "u_mean_mm_s" in f else "vox"
        means = [float(np.nanmean(f[f"{c}_mean_{unit}"][()])) for c in "uvw"]
    share = 100.0 * count.sum() / max(count.size * n, 1)
    label = "mm/s" if unit == "mm_s" else "voxels"
    return (
        f"{n} pairs, {share:.1f} % of the vectors valid; mean u, v, w over the field "
        f"{', '.join(f'{m:+.4g}' for m in means)} {label} -> {path}"
    )


# --------------------------------------------------------------------------------------------
# the ensemble correlation (--ensemble)

#: the ensemble field of a series, in its folder
ENSEMBLE = "ensemble.h5"


class EnsembleVolumes:
    """The volume pairs of a series kept for :func:`lftrain.piv.field.piv_ensemble`, one
    ``<stem>.npz`` per pair in the hidden folder ``.ensemble-volumes/`` of the series (each
    written atomically, tagged with its pair's source and options records so that a stale one
    is never used); :meth:`sequence` reads them back one pair at a time; :meth:`remove` once
    ensemble.h5 is written."""

    def __init__(self, folder: Path):
        self.folder = Path(folder) / ".ensemble-volumes"

    def _path(self, stem: str) -> Path:
        return self.folder / f"{stem}.npz"

    def save(self, stem: str, a: Any, b: Any, tag: str) -> None:
        buf = io.BytesIO()
        np.savez(
            buf, a=a.data, b=b.data, origin=np.asarray(a.origin_mm), spacing=np.asarray(a.spacing_mm),
            tag=np.asarray(tag), sources=np.asarray([a.source, b.source]),
        )  # fmt: skip
        write_bytes(self._path(stem), buf.getvalue())

    def has(self, stem: str, tag: str) -> bool:
        try:
            with np.load(self._path(stem)) as z:
                return str(z["tag"]) == tag
        except (OSError, ValueError, KeyError):
            return False

    def sequence(self, stems: Sequence[str]):
        store = self

        class _Pairs(Sequence):
            def __len__(self) -> int:
                return len(stems)

            def __getitem__(self, i):
                with np.load(store._path(stems[i])) as z:
                    origin, spacing = tuple(z["origin"].tolist()), tuple(z["spacing"].tolist())
                    sa, sb = (str(s) for s in z["sources"])
                    return Volume(z["a"], origin, spacing, sa), Volume(z["b"], origin, spacing, sb)

        return _Pairs()

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def ensemble_digest(fields: Sequence[Path]) -> str:
    """SHA-256 of the pairs' source and options records, in order: ensemble.h5 is kept while
    this is the one it records."""
    h = hashlib.sha256()
    for p in fields:
        with h5py.File(p, "r") as f:
            h.update(
                f"{f.attrs.get('source_sha256', '')}:{f.attrs.get('options_sha256', '')}\0".encode()
            )
    return h.hexdigest()


def ensemble_kept(path: Path, digest: str, sides: Sequence[Path]) -> bool:
    """Whether ensemble.h5 at ``path`` (and its side files) is there and of these pairs."""
    if not path.is_file() or not all(Path(s).is_file() for s in sides):
        return False
    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs.get("ensemble_sha256", "")) == digest
    except OSError:
        return False
