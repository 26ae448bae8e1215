"""The vector field as data with coordinates: volumes in (VOLUME.h5 of ``lftrain reconstruct``),
the field out (FIELD.h5, a VTK ImageData file with the vectors, a picture of slices).

FIELD.h5 (format ``lftrain-piv-field``, version 1; docs/piv.md):

* ``x_mm`` (gx,), ``y_mm`` (gy,), ``z_mm`` (gz,): the window centres, a regular grid in the
  volume's object-space coordinates (docs/conventions.md);
* ``u_vox``, ``v_vox``, ``w_vox`` (gz, gy, gx) float32: the displacement along x, y, z from
  frame A to frame B, voxels per frame, validated (outliers replaced);
* ``u_mm_s``, ``v_mm_s``, ``w_mm_s``: the same in mm/s, when dt is known;
* ``u_sigma_vox``, ``v_sigma_vox``, ``w_sigma_vox`` (gz, gy, gx) float32: the standard
  uncertainty (1 sigma, voxels) of each component from the correlation statistics
  (:mod:`lftrain.piv.uncertainty`; Wieneke 2015); **NaN** for a vector that was replaced
  (flags != 0): the estimate is of a correlation, and a replaced vector has none;
* ``peak`` (the normalised correlation peak, <= 1), ``peak_ratio`` (first over second peak),
  ``flags`` (uint8 bits: 1 outlier replaced, 2 no correlation replaced, 4 left NaN);
* ``particles_per_window`` (gz, gy, gx) float32: the particles in each final window, estimated
  from the volumes (:func:`count_particles`: local maxima above a threshold, the mean of frames A
  and B; per pair for an ensemble);
* attributes: ``window`` and ``overlap``, ``passes``, ``windows`` (every pass's), ``step_vox``,
  ``interpolation``, ``predictor_filter``, ``median_threshold``, ``median_eps_vox``, ``dt_s``
  (when known),
  ``spacing_mm`` (the voxel), ``source_a``, ``source_b``, ``outliers``, ``seconds``,
  ``uncertainty`` ("wieneke-2015" or "none"), ``particles_per_window`` (the mean over the
  vectors) and ``particles_per_window_source``, ``pairs`` (1, or the pairs of an ensemble).
"""

from __future__ import annotations

import io
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from lfsim.common.errors import BadInput
from lfsim.common.finite import nonfinite
from lfsim.common.hdf5 import check_confined, find_escape
from lfsim.common.io import hdf5_bytes, write_bytes
from lfsim.common.plots import pyplot
from lftrain.common.vtk import image_data_bytes
from lftrain.piv.core import (
    FLAG_NO_PEAK,
    FLAG_OUTLIER,
    PassResult,
    PIVSettings,
    WindowGrid,
    correlate_ensemble,
    correlate_volumes,
)

__all__ = [
    "FORMAT",
    "VERSION",
    "Volume",
    "VectorField",
    "read_volume",
    "check_pair",
    "piv",
    "piv_ensemble",
    "count_particles",
    "particles_per_window",
    "density_warning",
    "MIN_PARTICLES_PER_WINDOW",
    "field_bytes",
    "write_field",
    "read_field",
    "field_vti_bytes",
    "slices_png_bytes",
]

FORMAT = "lftrain-piv-field"
VERSION = 1
#: two grids are the same when origins and spacings agree to this (mm): far below a voxel, above
#: float32 rounding of attributes
_GRID_TOL_MM = 1e-6


@dataclass(frozen=True)
class Volume:
    """A volume [iz, iy, ix] with its grid: ``origin_mm`` the centre of voxel (0, 0, 0) and
    ``spacing_mm`` the voxel size, both (x, y, z)."""

    data: np.ndarray
    origin_mm: tuple[float, float, float]
    spacing_mm: tuple[float, float, float]
    source: str = ""


def read_volume(path: str | os.PathLike[str], what: str = "--a") -> Volume:
    """VOLUME.h5 as ``lftrain reconstruct`` writes it (:func:`lftrain.lfdnn.reconstruct.write_volume`:
    dataset ``volume`` [iz, iy, ix], attributes ``origin_mm``, ``spacing_mm``); BadInput naming
    ``what`` and the file when it is not one, or has a voxel that is not finite."""
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"{what} {p}: no such file")
    try:
        with h5py.File(p, "r") as f:
            escape = find_escape(f)  # first: a lookup through an external link opens the other file
            if escape is not None:
                raise BadInput(f"{what} {p}: {escape}")
            if "volume" not in f or not isinstance(f["volume"], h5py.Dataset):
                raise BadInput(
                    f"{what} {p}: no 'volume' dataset (a VOLUME.h5 of lftrain reconstruct?)"
                )
            if f["volume"].dtype.kind not in "fiu":
                raise BadInput(
                    f"{what} {p}: 'volume' is {f['volume'].dtype}, not real numbers (a VOLUME.h5 "
                    "of lftrain reconstruct holds float32)"
                )
            data = np.asarray(f["volume"][()], dtype=np.float32)
            attrs = {k: f.attrs[k] for k in ("origin_mm", "spacing_mm") if k in f.attrs}
    except OSError as exc:
        raise BadInput(f"{what} {p}: not an HDF5 file ({exc})") from None
    if data.ndim != 3:
        raise BadInput(f"{what} {p}: 'volume' is {data.ndim}-D, not a volume [z, y, x]")
    grid = []
    for key in ("origin_mm", "spacing_mm"):
        if key not in attrs:
            raise BadInput(f"{what} {p}: no '{key}' attribute (the grid in mm)")
        try:
            v = np.asarray(attrs[key], dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise BadInput(
                f"{what} {p}: '{key}' must be 3 finite numbers (x, y, z), got {attrs[key]!r}"
            ) from None
        if v.size != 3 or not np.all(np.isfinite(v)):
            raise BadInput(
                f"{what} {p}: '{key}' must be 3 finite numbers (x, y, z), got {v.tolist()}"
            )
        grid.append(tuple(float(x) for x in v))
    if any(s <= 0 for s in grid[1]):
        raise BadInput(f"{what} {p}: 'spacing_mm' must be > 0, got {list(grid[1])}")
    why = nonfinite(data, "voxels")
    if why:
        raise BadInput(f"{what} {p}: {why} (a damaged volume)")
    return Volume(data, grid[0], grid[1], str(p))  # type: ignore[arg-type]


def check_pair(a: Volume, b: Volume) -> None:
    """BadInput naming both files when the volumes are not on one grid (shape, origin, spacing)."""
    def shape(v: Volume) -> str:
        nz, ny, nx = v.data.shape
        return f"{nx} x {ny} x {nz}"

    if a.data.shape != b.data.shape:
        raise BadInput(
            f"--b {b.source}: {shape(b)} voxels (x y z), --a {a.source} {shape(a)}: "
            "the volumes must be on one grid"
        )
    for key in ("origin_mm", "spacing_mm"):
        va, vb = getattr(a, key), getattr(b, key)
        if not np.allclose(va, vb, rtol=0, atol=_GRID_TOL_MM):
            raise BadInput(
                f"--b {b.source}: {key} {list(vb)}, --a {a.source} {list(va)}: "
                "the volumes must be on one grid"
            )


@dataclass
class VectorField:
    """A 3-D vector field on window centres: coordinates (mm, 1-D each), the displacement
    ``disp_vox`` (3, gz, gy, gx) = (u, v, w) along (x, y, z) in voxels per frame, ``flags``,
    ``peak``, ``peak_ratio`` (gz, gy, gx); ``dt_s`` the frame separation when known."""

    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    disp_vox: np.ndarray
    flags: np.ndarray
    peak: np.ndarray
    peak_ratio: np.ndarray
    spacing_mm: tuple[float, float, float]
    settings: PIVSettings
    windows: list[tuple[int, int, int]]
    step_vox: tuple[int, int, int]  # (x, y, z)
    dt_s: float | None = None
    seconds: float = 0.0
    meta: dict = field(default_factory=dict)
    #: (3, gz, gy, gx) (u, v, w) voxels of the last pass before the outlier replacement
    raw_disp_vox: np.ndarray | None = None
    #: (3, gz, gy, gx) the standard uncertainty (1 sigma) of u, v, w in voxels
    #: (:mod:`lftrain.piv.uncertainty`); NaN where the vector was replaced; None: not computed
    sigma_vox: np.ndarray | None = None
    #: (gz, gy, gx) particles per final window, estimated from the volumes (per pair)
    particles_per_window: np.ndarray | None = None
    particles_source: str = "volume maxima"
    #: pairs correlated (1, or the pairs of an ensemble: :func:`piv_ensemble`)
    pairs: int = 1

    @property
    def velocity_mm_s(self) -> np.ndarray | None:
        """(3, gz, gy, gx) mm/s, or None without dt: u_vox * voxel_x / dt, ..."""
        if self.dt_s is None:
            return None
        h = np.asarray(self.spacing_mm, dtype=np.float64)[:, None, None, None]
        return self.disp_vox * h / self.dt_s

    @property
    def outliers(self) -> int:
        """Vectors replaced (outliers and windows without correlation)."""
        return int(np.count_nonzero(self.flags & (FLAG_OUTLIER | FLAG_NO_PEAK)))


def piv(
    a: Volume,
    b: Volume,
    settings: PIVSettings | None = None,
    dt_s: float | None = None,
    *,
    workers: int = -1,
) -> VectorField:
    """Correlate ``a`` -> ``b`` (:func:`lftrain.piv.core.correlate_volumes`; ``settings`` None:
    the defaults) and put the field on the volumes' grid in mm. ValueError for a dt that is
    not > 0 and finite."""
    settings = settings or PIVSettings()
    if dt_s is not None and not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt must be > 0 and finite (got {dt_s})")
    t0 = time.perf_counter()
    passes = correlate_volumes(a.data, b.data, settings, workers=workers)
    ppw = 0.5 * sum(particles_per_window(v.data, passes[-1].grid) for v in (a, b))
    return _field(passes, a, settings, dt_s, t0, ppw, {"source_a": a.source, "source_b": b.source})


def _field(passes: list[PassResult], a: Volume, settings, dt_s, t0, ppw, meta) -> VectorField:
    """The last pass of ``passes`` on the grid of volume ``a`` in mm, as a VectorField."""
    last = passes[-1]
    g = last.grid
    coords = [
        a.origin_mm[i] + a.spacing_mm[i] * g.centres(2 - i) for i in range(3)
    ]  # x from array axis 2, ...
    disp = last.disp_zyx[::-1].copy()  # (dz, dy, dx) -> (u, v, w)
    return VectorField(
        *coords,
        disp_vox=disp,
        flags=last.flags,
        peak=last.peak,
        peak_ratio=last.ratio,
        spacing_mm=a.spacing_mm,
        settings=settings,
        windows=[p.window_xyz for p in passes],
        step_vox=tuple(g.step_zyx[::-1]),  # type: ignore[arg-type]
        dt_s=dt_s,
        seconds=time.perf_counter() - t0,
        meta=meta,
        raw_disp_vox=None if last.raw_disp_zyx is None else last.raw_disp_zyx[::-1].copy(),
        sigma_vox=None if last.sigma_zyx is None else last.sigma_zyx[::-1].copy(),
        particles_per_window=np.asarray(ppw, dtype=np.float32),
        pairs=last.pairs,
    )


def piv_ensemble(
    pairs: Sequence[tuple[Volume, Volume]],
    settings: PIVSettings | None = None,
    dt_s: float | None = None,
    *,
    workers: int = -1,
) -> VectorField:
    """The ensemble correlation of many pairs of one steady flow
    (:func:`lftrain.piv.core.correlate_ensemble`: every pass's correlation planes averaged over
    the pairs before the peak search) as one VectorField on the first pair's grid in mm.

    Args:
        pairs: a sequence of ``(frame A, frame B)`` :class:`Volume` pairs, all on one grid
            (shape, origin, spacing: :func:`check_pair`); it is indexed once per pass (and
            once more for the particle count), so a sequence that reads its volumes from disk
            in ``__getitem__`` holds one pair in memory at a time.
        settings: the correlator's (None: the defaults).
        dt_s: the frame separation (s), for mm/s.

    Returns:
        the field (``pairs`` = the number of pairs; ``particles_per_window`` the mean per pair;
        ``sigma_vox`` the uncertainty of the ensemble field). Raises ValueError for no pairs or
        a dt that is not > 0 and finite, BadInput (naming the files) for pairs not on one grid,
        and what :func:`lftrain.piv.core.correlate_ensemble` raises.
    """
    settings = settings or PIVSettings()
    if dt_s is not None and not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt must be > 0 and finite (got {dt_s})")
    if len(pairs) == 0:
        raise ValueError("no pairs to correlate")
    t0 = time.perf_counter()
    first = pairs[0][0]

    class _Arrays(Sequence):
        def __len__(self) -> int:
            return len(pairs)

        def __getitem__(self, i):
            va, vb = pairs[i]
            check_pair(first, va)
            check_pair(va, vb)
            return va.data, vb.data

    passes = correlate_ensemble(_Arrays(), settings, workers=workers)
    grid = passes[-1].grid
    ppw = 0.0
    for va, vb in pairs:  # type: ignore[misc]
        ppw = ppw + 0.5 * (particles_per_window(va.data, grid) + particles_per_window(vb.data, grid))
    meta = {"source_a": first.source, "source_b": pairs[0][1].source,
            "sources": "; ".join(f"{va.source} -> {vb.source}" for va, vb in pairs)}  # fmt: skip
    return _field(passes, first, settings, dt_s, t0, ppw / len(pairs), meta)


#: fewer particles than this in most windows: the correlation peak is unreliable (DESIGN.md
#: §8: a reliable peak needs roughly 7-10; below 5 most vectors are noise or outliers)
MIN_PARTICLES_PER_WINDOW = 5.0
#: a local maximum counts as a particle when it is above this share of the bright particles'
#: level (the 99th percentile of the volume's positive local maxima): noise N(mu, mu^2) of
#: mu = 0.05 on a volume of max 1 stays below it, a particle's voxelised peak (0.5-1 of the
#: brightest, by its sub-voxel position) above
_PARTICLE_THRESHOLD = 0.3


def count_particles(volume: np.ndarray, threshold: float = _PARTICLE_THRESHOLD) -> np.ndarray:
    """(nz, ny, nx) bool: the voxels that are a particle's peak, estimated from the volume
    alone: local maxima (3 x 3 x 3) above ``threshold`` times the 99th percentile of the
    positive local maxima. An estimate: particles closer than a voxel or two merge, and a
    reconstruction's ghosts count as particles (they are what the correlation sees)."""
    from scipy import ndimage  # heavy: scipy

    v = np.asarray(volume, dtype=np.float32)
    peak = (v >= ndimage.maximum_filter(v, size=3, mode="constant", cval=-np.inf)) & (v > 0)
    if not peak.any():
        return peak
    level = float(np.percentile(v[peak], 99))
    return peak & (v > threshold * level)


def particles_per_window(volume: np.ndarray, grid: WindowGrid) -> np.ndarray:
    """(gz, gy, gx) float32: the particles (:func:`count_particles`) in every window of ``grid``
    (:class:`lftrain.piv.core.WindowGrid`, array order), by a summed-volume table."""
    c = np.pad(count_particles(volume).astype(np.int64), ((1, 0), (1, 0), (1, 0)))
    c = c.cumsum(0).cumsum(1).cumsum(2)
    lo = [np.asarray(st) for st in grid.starts]
    hi = [st + w for st, w in zip(lo, grid.win_zyx, strict=True)]
    out = 0
    for corner in range(8):
        idx = [hi[a] if (corner >> a) & 1 else lo[a] for a in range(3)]
        sign = (-1) ** (3 - bin(corner).count("1"))
        out = out + sign * c[np.ix_(*idx)]
    return np.asarray(out, dtype=np.float32)


def density_warning(vf: VectorField) -> str | None:
    """One line starting ``warning:`` when most windows hold fewer than
    :data:`MIN_PARTICLES_PER_WINDOW` particles (for an ensemble: the particles of all its pairs
    together, which the averaged correlation sees), saying what to change; None otherwise or
    without a count."""
    if vf.particles_per_window is None or vf.particles_per_window.size == 0:
        return None
    per = np.asarray(vf.particles_per_window, dtype=np.float64) * max(1, int(vf.pairs))
    if np.mean(per < MIN_PARTICLES_PER_WINDOW) <= 0.5:
        return None
    win = "x".join(str(int(w)) for w in vf.settings.window)
    pairs = f" over {vf.pairs} pairs" if vf.pairs > 1 else ""
    return (
        f"warning: most interrogation windows hold fewer than {MIN_PARTICLES_PER_WINDOW:g} "
        f"particles (median {np.median(per):.1f} per {win}-voxel window{pairs}, "
        f"{vf.particles_source}): the vectors are unreliable; use a larger --window, more pairs "
        "with --ensemble, or a higher seeding concentration C"
    )


def field_bytes(vf: VectorField) -> bytes:
    """FIELD.h5 (module docstring) as bytes, built in memory (:func:`lfsim.common.io.hdf5_bytes`)."""
    s = vf.settings

    def fill(f) -> None:
        for name, v in (("x_mm", vf.x_mm), ("y_mm", vf.y_mm), ("z_mm", vf.z_mm)):
            f.create_dataset(name, data=np.asarray(v, dtype=np.float64))
        for c, name in enumerate("uvw"):
            f.create_dataset(f"{name}_vox", data=vf.disp_vox[c].astype(np.float32))
        vel = vf.velocity_mm_s
        if vel is not None:
            for c, name in enumerate("uvw"):
                f.create_dataset(f"{name}_mm_s", data=vel[c].astype(np.float32))
        if vf.sigma_vox is not None:
            for c, name in enumerate("uvw"):
                f.create_dataset(f"{name}_sigma_vox", data=vf.sigma_vox[c].astype(np.float32))
        if vf.particles_per_window is not None:
            f.create_dataset("particles_per_window",
                             data=np.asarray(vf.particles_per_window, dtype=np.float32))  # fmt: skip
        f.create_dataset("peak", data=vf.peak.astype(np.float32))
        f.create_dataset("peak_ratio", data=vf.peak_ratio.astype(np.float32))
        f.create_dataset("flags", data=vf.flags.astype(np.uint8))
        attrs = {
            "format": FORMAT,
            "version": VERSION,
            "layout": "arrays [iz, iy, ix] over the window centres x_mm, y_mm, z_mm (object "
            "space, docs/conventions.md); u, v, w along x, y, z from frame A to frame B; "
            "flags: 1 outlier replaced, 2 no correlation replaced, 4 left NaN",
            "window": list(s.window),
            "overlap": float(s.overlap),
            "passes": int(s.passes),
            "windows": np.asarray(vf.windows, dtype=np.int64),
            "step_vox": list(vf.step_vox),
            "interpolation": s.interpolation,
            "predictor_filter": s.predictor_filter or "none",
            "outlier_detection": bool(s.outlier_detection),
            "median_threshold": float(s.median_threshold),
            "median_eps_vox": float(s.median_eps_vox),
            "spacing_mm": list(vf.spacing_mm),
            "outliers": vf.outliers,
            "seconds": float(vf.seconds),
            "uncertainty": "wieneke-2015" if vf.sigma_vox is not None else "none",
            "pairs": int(vf.pairs),
            **{k: str(v) for k, v in vf.meta.items()},
        }
        if vf.dt_s is not None:
            attrs["dt_s"] = float(vf.dt_s)
        if vf.particles_per_window is not None and vf.particles_per_window.size:
            attrs["particles_per_window"] = float(np.mean(vf.particles_per_window))
            attrs["particles_per_window_source"] = vf.particles_source
        f.attrs.update(attrs)

    return hdf5_bytes(fill)


def write_field(path: str | os.PathLike[str], vf: VectorField, inputs=()) -> None:
    """FIELD.h5, atomically (:func:`lfsim.common.io.write_bytes`: nothing half-written)."""
    write_bytes(path, field_bytes(vf), inputs=inputs)


def read_field(path: str | os.PathLike[str]) -> dict:
    """FIELD.h5 back as a dict: every dataset (numpy arrays) and ``attrs``."""
    with h5py.File(path, "r") as f:
        check_confined(f, path)
        out = {k: f[k][()] for k in f}
        out["attrs"] = {k: f.attrs[k] for k in f.attrs}
    return out


def field_vti_bytes(vf: VectorField) -> bytes:
    """A VTK ImageData file (.vti: :func:`lftrain.common.vtk.image_data_bytes`) on the window
    centres: the point vectors ``velocity_mm_s`` (with dt) or ``displacement_vox`` (the active
    vectors: ParaView's glyphs and stream tracer take them), both when dt is known, the vector
    ``sigma_vox`` (the uncertainty of u, v, w in voxels; NaN where replaced), and the scalars
    ``peak_ratio``, ``flags`` and ``particles_per_window``."""
    gz, gy, gx = vf.flags.shape
    vel = vf.velocity_mm_s
    arrays = []  # point data with x fastest: [iz, iy, ix, component]
    if vel is not None:
        arrays.append(("velocity_mm_s", np.moveaxis(vel, 0, -1), 3))
    arrays.append(("displacement_vox", np.moveaxis(vf.disp_vox, 0, -1), 3))
    if vf.sigma_vox is not None:
        arrays.append(("sigma_vox", np.moveaxis(vf.sigma_vox, 0, -1), 3))
    if vf.particles_per_window is not None:
        arrays.append(("particles_per_window", vf.particles_per_window, 1))
    arrays.append(("peak_ratio", np.nan_to_num(vf.peak_ratio, nan=0.0, posinf=1e6), 1))
    arrays.append(("flags", vf.flags.astype(np.float32), 1))
    h = [
        float(vf.x_mm[1] - vf.x_mm[0]) if gx > 1 else vf.spacing_mm[0] * vf.step_vox[0],
        float(vf.y_mm[1] - vf.y_mm[0]) if gy > 1 else vf.spacing_mm[1] * vf.step_vox[1],
        float(vf.z_mm[1] - vf.z_mm[0]) if gz > 1 else vf.spacing_mm[2] * vf.step_vox[2],
    ]
    o = [float(vf.x_mm[0]), float(vf.y_mm[0]), float(vf.z_mm[0])]
    vectors = "velocity_mm_s" if vel is not None else "displacement_vox"
    return image_data_bytes(
        (gz, gy, gx), o, h, arrays, vectors=vectors, scalars="peak_ratio"
    )


def slices_png_bytes(vf: VectorField, component: str = "v", slices: int = 5) -> bytes:
    """A picture like the paper's Fig. 14: x–y slices at ``slices`` depths (evenly spread over the
    z grid), the colour one component (``u``, ``v``, ``w`` or ``mag``; mm/s with dt, else
    voxels), arrows the in-plane (u, v); flagged vectors are marked with a cross."""
    plt = pyplot()
    vel = vf.velocity_mm_s
    data = vel if vel is not None else vf.disp_vox
    unit = "mm/s" if vel is not None else "voxels"
    if component == "mag":
        scal = np.sqrt(np.sum(data**2, axis=0))
    else:
        scal = data["uvw".index(component)]
    gz = data.shape[1]
    ks = sorted({int(round(v)) for v in np.linspace(0, gz - 1, min(slices, gz))})
    finite = scal[np.isfinite(scal)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi <= lo:
        hi = lo + 1e-9
    fig, axes = plt.subplots(1, len(ks), figsize=(3.2 * len(ks) + 1.2, 3.6), squeeze=False)
    ext = [vf.x_mm[0], vf.x_mm[-1], vf.y_mm[0], vf.y_mm[-1]]
    im = None
    X, Y = np.meshgrid(vf.x_mm, vf.y_mm)
    for ax, k in zip(axes[0], ks, strict=True):
        im = ax.imshow(scal[k], origin="lower", extent=ext, vmin=lo, vmax=hi, cmap="viridis",
                       interpolation="bilinear", aspect="equal")  # fmt: skip
        ax.quiver(X, Y, data[0, k], data[1, k], color="white", pivot="mid", width=0.006)
        bad = vf.flags[k] != 0
        if bad.any():
            ax.plot(X[bad], Y[bad], "rx", ms=4)
        ax.set_title(f"z = {vf.z_mm[k]:.2f} mm", fontsize=9)
        ax.set_xlabel("x (mm)")
    axes[0][0].set_ylabel("y (mm)")
    label = "|u|" if component == "mag" else component
    fig.colorbar(im, ax=list(axes[0]), shrink=0.85, label=f"{label} ({unit})")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
