"""A vector field (FIELD.h5) or a series' statistics (statistics.h5) in the formats other PIV
tools read: NetCDF-4 (xarray, pivpy), Tecplot ASCII, MATLAB ``.mat`` (docs/piv.md, "Series and
formats").

The writers are generic: they take every per-vector array of the HDF5 file (every dataset of the
shape of the grid, (gz, gy, gx)), so a dataset the correlator adds to FIELD.h5 flows through to
every format without a change here. Each array keeps its FIELD.h5 name; the grid's coordinates
are ``x``, ``y``, ``z`` (mm, the window centres), and ``u``, ``v``, ``w`` are the velocity in mm/s
when the file has it (dt known), else the displacement in voxels per frame (their ``units``
attribute says which). Units come from the names (:func:`units_of`: ``_vox`` voxels, ``_mm_s``
mm/s, ``_vox2`` voxel², ``_mm2_s2`` (mm/s)², ``_mm`` mm; the rest dimensionless).

* **NetCDF-4** (``.nc``): written with h5py in the netCDF-4 data model, as netCDF-C and h5netcdf
  write it (HDF5 dimension scales ``z``, ``y``, ``x`` with ``_Netcdf4Dimid``, the variables'
  ``DIMENSION_LIST`` and ``_Netcdf4Coordinates``, the root's ``_NCProperties``, creation order
  tracked), so ``xarray.open_dataset`` (engine h5netcdf or netcdf4) opens it with no lftrain
  code; every variable has ``units`` and ``long_name``; the HDF5 file's attributes become global
  attributes (booleans as 0/1).
* **Tecplot ASCII** (``.dat``): ``TITLE``, ``VARIABLES = "x [mm]" "y [mm]" "z [mm]" "u [mm/s]"
  ...``, ``DATASETAUXDATA`` with dt and the window, one ``ZONE I= J= K= DATAPACKING=POINT`` with
  x varying fastest; float32 arrays with 9 significant digits (exact for float32), missing
  vectors as ``nan``.
* **MATLAB** (``.mat``, :func:`scipy.io.savemat`, version 5, compressed): the same variable
  names, arrays indexed ``(iz, iy, ix)`` like FIELD.h5, plus the structs ``units`` and ``attrs``.
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lfsim.common.errors import BadInput
from lfsim.common.hdf5 import check_confined
from lftrain.common.vtk import image_data_bytes

__all__ = [
    "FORMATS",
    "SUFFIXES",
    "FieldData",
    "parse_formats",
    "field_data",
    "units_of",
    "long_name_of",
    "primary_names",
    "format_bytes",
    "netcdf_bytes",
    "tecplot_bytes",
    "mat_bytes",
    "vti_bytes",
    "read_tecplot",
    "suffix_paths",
]

#: the formats of ``--format`` and the suffix each is written with (beside --out)
SUFFIXES = {"h5": ".h5", "netcdf": ".nc", "tecplot": ".dat", "mat": ".mat"}
FORMATS = tuple(SUFFIXES)
_SPELLINGS = {"hdf5": "h5", "nc": "netcdf", "netcdf4": "netcdf", "dat": "tecplot", "matlab": "mat"}

_COMPONENT = {"u": "x", "v": "y", "w": "z"}


@dataclass
class FieldData:
    """A field file's grid and its per-vector arrays: ``x_mm`` (gx,), ``y_mm`` (gy,), ``z_mm``
    (gz,), ``arrays`` {name: (gz, gy, gx) array} in the file's order, ``attrs`` the file's
    attributes."""

    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.z_mm.size, self.y_mm.size, self.x_mm.size)


def parse_formats(text: str | None, what: str = "--format") -> tuple[str, ...]:
    """``h5,netcdf,tecplot,mat`` (a comma list, any case; ``nc``, ``dat``, ``matlab`` also read)
    as a tuple in the order given, duplicates dropped; None or empty: ``("h5",)``. BadInput
    naming ``what`` for anything else."""
    if text is None or not text.strip():
        return ("h5",)
    out: list[str] = []
    for part in text.split(","):
        key = part.strip().lower()
        key = _SPELLINGS.get(key, key)
        if key not in SUFFIXES:
            raise BadInput(
                f"{what} {text}: {part.strip()!r} is not a format; give a comma list of "
                f"{', '.join(FORMATS)}"
            )
        if key not in out:
            out.append(key)
    return tuple(out)


def field_data(source: str | os.PathLike[str] | bytes | dict) -> FieldData:
    """The grid and per-vector arrays of a FIELD.h5 / statistics.h5: its path, its bytes (as
    :func:`lftrain.piv.field.field_bytes` builds them), or :func:`lftrain.piv.field.read_field`'s
    dict. A per-vector array is any dataset of shape (len z_mm, len y_mm, len x_mm)."""
    if isinstance(source, dict):
        return _from_dict(source)
    if isinstance(source, bytes | bytearray):
        with h5py.File(io.BytesIO(bytes(source)), "r") as f:
            return _from_dict({**{k: f[k][()] for k in f}, "attrs": dict(f.attrs)})
    with h5py.File(source, "r") as f:
        check_confined(f, source)
        return _from_dict({**{k: f[k][()] for k in f}, "attrs": dict(f.attrs)})


def _from_dict(d: dict) -> FieldData:
    for key in ("x_mm", "y_mm", "z_mm"):
        if key not in d:
            raise ValueError(f"not a vector field file: no '{key}'")
    x, y, z = (np.asarray(d[k], dtype=np.float64).ravel() for k in ("x_mm", "y_mm", "z_mm"))
    shape = (z.size, y.size, x.size)
    arrays = {
        k: np.asarray(v)
        for k, v in d.items()
        if k not in ("attrs", "x_mm", "y_mm", "z_mm") and np.shape(v) == shape
    }
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in d.get("attrs", {}).items()}
    return FieldData(x, y, z, arrays, attrs)


# --------------------------------------------------------------------------------------------
# names, units


def units_of(name: str) -> str:
    """The unit of a dataset by its name's suffix (UDUNITS spelling, which CF and xarray's
    users read): ``_mm2_s2`` mm2 s-2, ``_vox2`` voxel2, ``_mm_s`` mm s-1, ``_vox`` voxel (per
    frame: the displacement between the frames), ``_mm`` / ``x``, ``y``, ``z`` mm, ``_s``
    s; anything else "1" (dimensionless: flags, peaks, counts)."""
    for suffix, unit in (
        ("_mm2_s2", "mm2 s-2"),
        ("_vox2", "voxel2"),
        ("_mm_s", "mm s-1"),
        ("_vox", "voxel"),
        ("_mm", "mm"),
        ("_s", "s"),
    ):
        if name.endswith(suffix):
            return unit
    return "mm" if name in ("x", "y", "z") else "1"


#: how Tecplot's variable names show a unit (its users read "mm/s", not UDUNITS)
_PLAIN_UNITS = {"mm s-1": "mm/s", "mm2 s-2": "mm^2/s^2", "voxel2": "voxel^2"}

_KNOWN = {
    "peak": "normalised correlation peak R0",
    "peak_ratio": "correlation peak ratio (first over second peak)",
    "flags": "vector flags: 1 outlier replaced, 2 no correlation replaced, 4 left NaN",
    "valid_count": "valid vectors per position over the pairs (outliers excluded)",
    "particles_per_window": "particles per interrogation window",
}


def long_name_of(name: str) -> str:
    """A ``long_name`` for a dataset: the known ones (``u_vox``, ``u_mm_s``, ``peak`` ...,
    the statistics' ``u_mean_vox``, ``u_rms_vox``, ``uv_vox2`` ...) in words, others their name
    with spaces."""
    if name in _KNOWN:
        return _KNOWN[name]
    if name in ("x", "y", "z"):
        return f"{name}, window centre (object space)"
    m = re.fullmatch(r"([uvw])(?:_(mean|rms|sigma))?_(vox|mm_s)", name)
    if m:
        comp, stat, unit = m.groups()
        what = "displacement" if unit == "vox" else "velocity"
        base = f"{what} along {_COMPONENT[comp]}"
        return {
            None: base,
            "mean": f"mean {base}",
            "rms": f"rms fluctuation of the {base}",
            "sigma": f"uncertainty (1 sigma) of the {base}",
        }[stat]
    m = re.fullmatch(r"([uvw])([uvw])_(vox2|mm2_s2)", name)
    if m:
        a, b, _ = m.groups()
        return f"Reynolds stress <{a}'{b}'> (covariance of the fluctuations)"
    if name in ("u", "v", "w"):
        return f"velocity or displacement along {_COMPONENT[name]} (see units)"
    return name.replace("_", " ")


def primary_names(data: FieldData) -> tuple[str, str, str] | None:
    """The datasets ``u``, ``v``, ``w`` stand for: the velocity in mm/s when there is one, else
    the displacement in voxels (the mean ones for statistics); None when there are none."""
    for middle in ("", "_mean"):
        for unit in ("_mm_s", "_vox"):
            names = tuple(f"{c}{middle}{unit}" for c in "uvw")
            if all(n in data.arrays for n in names):
                return names  # type: ignore[return-value]
    return None


def _variables(data: FieldData) -> list[tuple[str, np.ndarray, str, str]]:
    """(name, array, units, long_name) of every variable the formats write: ``u``, ``v``, ``w``
    (:func:`primary_names`) first, then every per-vector array under its own name."""
    out = []
    primary = primary_names(data)
    if primary is not None:
        for c, src in zip("uvw", primary, strict=True):
            long = long_name_of(src)
            out.append((c, data.arrays[src], units_of(src), f"{long} (= {src})"))
    for name, arr in data.arrays.items():
        out.append((name, arr, units_of(name), long_name_of(name)))
    return out


# --------------------------------------------------------------------------------------------
# writers


def format_bytes(fmt: str, data: FieldData, title: str = "") -> bytes:
    """The file of ``fmt`` (:data:`FORMATS` but h5, which is FIELD.h5 itself) as bytes."""
    if fmt == "netcdf":
        return netcdf_bytes(data, title)
    if fmt == "tecplot":
        return tecplot_bytes(data, title)
    if fmt == "mat":
        return mat_bytes(data)
    raise ValueError(f"no writer for format {fmt!r} here")


def _attr_value(v: Any) -> Any:
    """An HDF5 attribute as a netCDF-4 attribute: text as a string, booleans as int8 0/1,
    numbers and numeric arrays as they are; None when netCDF has no type for it."""
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    if isinstance(v, str):
        return v
    if isinstance(v, bool | np.bool_):
        return np.int8(bool(v))
    a = np.asarray(v)
    if a.dtype.kind == "b":
        return a.astype(np.int8)
    if a.dtype.kind in "iuf":
        return a.ravel() if a.ndim else a[()]  # netCDF attributes are 1-D
    if a.dtype.kind in "OUS":
        return ", ".join(x.decode() if isinstance(x, bytes) else str(x) for x in a.ravel())
    return None


def netcdf_bytes(data: FieldData, title: str = "") -> bytes:
    """A NetCDF-4 file (module docstring) as bytes."""
    buf = io.BytesIO()
    with h5py.File(buf, "w", track_order=True, libver="earliest") as f:
        f.attrs["_NCProperties"] = np.bytes_(
            f"version=2,lftrain=1,hdf5={h5py.version.hdf5_version},h5py={h5py.version.version}"
        )
        f.attrs["Conventions"] = "CF-1.8"
        f.attrs["title"] = title or str(data.attrs.get("format", "lftrain piv"))
        for k, v in data.attrs.items():
            val = _attr_value(v)
            if val is not None and k not in ("Conventions", "title") and not k.startswith("_"):
                f.attrs[k] = val
        dims = (("z", data.z_mm), ("y", data.y_mm), ("x", data.x_mm))
        for dimid, (name, values) in enumerate(dims):
            ds = f.create_dataset(name, data=np.asarray(values, dtype=np.float64), track_order=True)
            ds.make_scale(name)
            ds.attrs["_Netcdf4Dimid"] = np.int32(dimid)
            ds.attrs["units"] = "mm"
            ds.attrs["long_name"] = long_name_of(name)
            ds.attrs["axis"] = name.upper()
        for name, arr, unit, long in _variables(data):
            arr = np.asarray(arr)
            if arr.dtype == np.bool_:
                arr = arr.astype(np.uint8)
            kw = {"fillvalue": np.nan} if arr.dtype.kind == "f" else {}
            ds = f.create_dataset(name, data=arr, track_order=True, **kw)
            for i, (dim, _) in enumerate(dims):
                ds.dims[i].attach_scale(f[dim])
            ds.attrs["_Netcdf4Coordinates"] = np.arange(3, dtype=np.int32)
            if arr.dtype.kind == "f":
                ds.attrs["_FillValue"] = np.array(np.nan, dtype=arr.dtype)
            ds.attrs["units"] = unit
            ds.attrs["long_name"] = long
    return buf.getvalue()


def _tecplot_text(v: Any) -> str:
    return str(v).replace('"', "'").replace("\n", " ")


def tecplot_bytes(data: FieldData, title: str = "") -> bytes:
    """A Tecplot ASCII file (module docstring) as bytes."""
    names = ["x [mm]", "y [mm]", "z [mm]"]
    cols = []
    for name, arr, unit, _ in _variables(data):
        plain = _PLAIN_UNITS.get(unit, unit)
        names.append(name if unit == "1" else f"{name} [{plain}]")
        cols.append(np.asarray(arr))
    gz, gy, gx = data.shape
    zz, yy, xx = np.meshgrid(data.z_mm, data.y_mm, data.x_mm, indexing="ij")
    columns = [xx.ravel(), yy.ravel(), zz.ravel()] + [c.ravel() for c in cols]  # x fastest
    fmts = ["%.12g"] * 3 + [_number_format(c) for c in cols]
    lines = [
        f'TITLE = "{_tecplot_text(title or data.attrs.get("format", "lftrain piv"))}"',
        "VARIABLES = " + " ".join(f'"{n}"' for n in names),
    ]
    for key in ("dt_s", "window", "overlap", "passes", "method", "pairs", "source_a", "source_b"):
        if key in data.attrs:
            v = data.attrs[key]
            v = " ".join(map(str, np.ravel(v))) if np.ndim(v) else v
            lines.append(f'DATASETAUXDATA {key} = "{_tecplot_text(v)}"')
    lines.append(f'ZONE T="{_tecplot_text(title or "field")}", I={gx}, J={gy}, K={gz}, '
                 "DATAPACKING=POINT")  # fmt: skip
    buf = io.StringIO()
    buf.write("\n".join(lines) + "\n")
    table = np.column_stack([c.astype(np.float64) for c in columns])
    np.savetxt(buf, table, fmt=fmts, delimiter=" ")
    return buf.getvalue().encode("ascii")


def _number_format(a: np.ndarray) -> str:
    if a.dtype.kind in "iub":
        return "%d"
    return "%.9g" if a.dtype.itemsize <= 4 else "%.17g"


def mat_bytes(data: FieldData) -> bytes:
    """A MATLAB v5 file (module docstring) as bytes."""
    from scipy.io import savemat  # heavy: scipy

    out: dict[str, Any] = {c: getattr(data, f"{c}_mm") for c in "xyz"}
    units = {c: "mm" for c in "xyz"}
    for name, arr, unit, _ in _variables(data):
        out[name] = np.asarray(arr)
        units[name] = unit
    out["units"] = units
    attrs = {}
    for k, v in data.attrs.items():
        val = _attr_value(v)
        if val is not None and re.fullmatch(r"[A-Za-z]\w{0,62}", k):
            attrs[k] = val
    out["attrs"] = attrs
    buf = io.BytesIO()
    savemat(buf, out, do_compression=True, oned_as="column")
    return buf.getvalue()


def vti_bytes(data: FieldData) -> bytes:
    """A VTK ImageData file (.vti: :func:`lftrain.common.vtk.image_data_bytes`) on the grid of
    ``data``: every per-vector array as point data, float32, and each triplet ``u<X>``,
    ``v<X>``, ``w<X>`` also as one 3-component vector named ``<X>`` without its leading
    underscore (``mean_mm_s``, ``rms_vox`` ...; the :func:`primary_names` triplet the active
    vectors). Used for statistics.h5; a single field's .vti is
    :func:`lftrain.piv.field.field_vti_bytes`."""
    arrays, active = [], None
    primary = primary_names(data)
    for name in data.arrays:
        if name[:2] == "u_" and all(f"{c}{name[1:]}" in data.arrays for c in "vw"):
            vec = np.stack([data.arrays[f"{c}{name[1:]}"] for c in "uvw"], axis=-1)
            arrays.append((name[2:], vec, 3))
            if primary is not None and name == primary[0]:
                active = name[2:]
    arrays += [(name, arr, 1) for name, arr in data.arrays.items()]
    coords = (data.x_mm, data.y_mm, data.z_mm)
    h = [float(c[1] - c[0]) if c.size > 1 else 1.0 for c in coords]
    o = [float(c[0]) for c in coords]
    return image_data_bytes(data.shape, o, h, arrays, vectors=active)


# --------------------------------------------------------------------------------------------
# reading Tecplot back (tests, docs)


def read_tecplot(
    path: str | os.PathLike[str] | bytes,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A Tecplot ASCII file of :func:`tecplot_bytes` back: (header {``title``, ``variables``
    [names with units], ``zone`` {I, J, K, DATAPACKING, T}, ``aux`` {...}}, {variable name
    without unit: (K, J, I) array}). Reads POINT data of one zone only."""
    text = path.decode() if isinstance(path, bytes) else Path(path).read_text()
    header: dict[str, Any] = {"aux": {}}
    lines = text.splitlines()
    i = 0
    for i, line in enumerate(lines):  # noqa: B007 - i is the first data line after the loop
        s = line.strip()
        if s.startswith("TITLE"):
            header["title"] = s.split("=", 1)[1].strip().strip('"')
        elif s.startswith("VARIABLES"):
            header["variables"] = re.findall(r'"([^"]*)"', s.split("=", 1)[1])
        elif s.startswith("DATASETAUXDATA"):
            k, v = s[len("DATASETAUXDATA") :].split("=", 1)
            header["aux"][k.strip()] = v.strip().strip('"')
        elif s.startswith("ZONE"):
            zone = dict(re.findall(r'(\w+)\s*=\s*("[^"]*"|[^,\s]+)', s[4:]))
            header["zone"] = {k: v.strip('"') for k, v in zone.items()}
        elif s:
            break
    z = header["zone"]
    ni, nj, nk = int(z["I"]), int(z["J"]), int(z["K"])
    table = np.loadtxt(io.StringIO("\n".join(lines[i:])), ndmin=2)
    names = [re.sub(r"\s*\[.*\]$", "", n) for n in header["variables"]]
    if table.shape != (ni * nj * nk, len(names)):
        raise ValueError(
            f"{path}: {table.shape} values, the header says {ni * nj * nk} x {len(names)}"
        )
    return header, {n: table[:, c].reshape(nk, nj, ni) for c, n in enumerate(names)}


def suffix_paths(out: str | os.PathLike[str], formats: Iterable[str]) -> dict[str, Path]:
    """{format: path} of the files of ``formats`` beside ``out`` (``out`` with each suffix; h5 is
    ``out`` itself)."""
    p = Path(out)
    return {fmt: (p if fmt == "h5" else p.with_suffix(SUFFIXES[fmt])) for fmt in formats}
