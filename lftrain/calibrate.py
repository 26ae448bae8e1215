"""Sub-image centres from a white image: the grid's pitch and offset, as users of a real camera
must measure them (their MLA is never exactly where the drawings say).

The model is the decoder's (:class:`lftrain.decode.SubimageGrid`): per axis, the sub-image of
lens k is centred at ``centre_px + pitch_px (k - (n - 1)/2)`` in pixel-index coordinates
(pixel (row, col) centred at (col, row)). Estimation, from a white (uniformly lit) image:

0. **Is it white?** The share of lit pixels (above 10 % of the 99.9th percentile) must be at
   least half the share the sub-image discs cover (:func:`check_white`): a particle image,
   which lights a few per cent of the sensor, is refused with both figures.
1. **Coarse grid, per axis.** The column (row) sums of the image are periodic with the
   sub-image pitch. The pitch is the period whose Fourier coefficient has the largest modulus,
   searched within +-5 % of the nominal pitch (a scan fine enough that the phase drifts by less
   than 1/20 cycle across the sensor, then golden-section refinement); the phase of that
   coefficient gives the grid offset. The lens on the axis is the grid line nearest the nominal
   centre, so the nominal centre must be right to within half a pitch (9 px).
2. **Per-lens centroids.** Each sub-image's intensity centroid inside a window of one pitch
   around the current grid position. Pixels cut by the window's edge count with the fraction of
   their area inside it, so the windows of neighbouring lenses partition the image and a window
   centred on a symmetric sub-image gives an unbiased centroid. Lenses whose window leaves the
   sensor, or that hold less than half the median light (vignetted), are not used.
3. **Fit.** Least squares of the centroids on the lens indices, per axis: ``x = centre_x +
   pitch_x (kx - kc) + rot_x (ky - kc)`` and likewise for y, with outliers beyond 5 robust sigma
   (and 0.5 px) dropped; the windows are re-centred on the fit and steps 2-3 repeated until the
   grid moves by less than 1e-6 px. The decoder uses the axis-aligned part; the cross terms
   (``rotation_px_per_lens``) report an MLA rotated against the sensor.
4. **Diameter.** The mean light per lens over the used lenses, in units of fully lit pixels, is the
   sub-image's area: ``d = 2 sqrt(mean / pi)``; ``n_p = floor(d)``.

On the paper camera's exact white image the centres come out within ~1e-3 px of the geometry
(``tests/lftrain/test_calibrate.py`` requires 0.05 px; ``docs/decode.md``).

A calibration is saved as JSON (:meth:`Calibration.save`) and read back by :func:`load_calibration`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lfsim.grids import sensor_shape
from lftrain.decode import SubimageGrid

__all__ = ["Calibration", "CalibrationError", "calibrate_white", "load_calibration", "FORMAT"]

FORMAT = "lftrain-calibration"
VERSION = 1

#: relative half-width of the pitch search around the nominal pitch
_PITCH_SEARCH = 0.05


class CalibrationError(ValueError):
    """A calibration file or white image that cannot be used; names the file and the field."""

    def __init__(self, source: str | os.PathLike[str] | None, field_name: str, message: str):
        self.source = str(source) if source is not None else "<calibration>"
        self.field = field_name
        super().__init__(f"{self.source}: {field_name}: {message}")


@dataclass(frozen=True)
class Calibration:
    """A measured sub-image grid with its fit statistics."""

    grid: SubimageGrid
    #: d centre_x / d ky and d centre_y / d kx (px per lens): 0 for an MLA aligned with the sensor
    rotation_px_per_lens: tuple[float, float]
    #: rms and max distance of the per-lens centroids from the axis-aligned grid (px)
    residual_rms_px: float
    residual_max_px: float
    lenses_used: int
    iterations: int
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        g = self.grid
        return {
            "format": FORMAT,
            "version": VERSION,
            "pixels": list(g.pixels),
            "lenses": list(g.lenses),
            "pitch_px": list(g.pitch_px),
            "centre_px": list(g.centre_px),
            "subimage_diameter_px": g.diameter_px,
            "views_per_axis": g.views_per_axis,
            "rotation_px_per_lens": list(self.rotation_px_per_lens),
            "residual_rms_px": self.residual_rms_px,
            "residual_max_px": self.residual_max_px,
            "lenses_used": self.lenses_used,
            "iterations": self.iterations,
            "source": self.source,
            "conventions": "pixel-index coordinates: pixel (row, col) is centred at (x, y) = "
            "(col, row); lens k's sub-image centre = centre_px + pitch_px * (k - (lenses - 1) / 2)",
            **self.extra,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the calibration as JSON, atomically."""
        from lfsim.io import write_bytes

        write_bytes(path, (json.dumps(self.to_json(), indent=2) + "\n").encode("utf-8"))


def load_calibration(path: str | os.PathLike[str]) -> SubimageGrid:
    """The :class:`SubimageGrid` of a calibration file; :class:`CalibrationError` names the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(path, "<file>", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CalibrationError(
            path, "<file>", f"not UTF-8 text ({exc.reason} at byte {exc.start}): not a calibration"
        ) from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(path, "<json>", f"invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CalibrationError(path, "<json>", "must be a JSON object")
    if data.get("format") != FORMAT:
        raise CalibrationError(path, "format", f"must be {FORMAT!r} (got {data.get('format')!r})")
    if data.get("version") != VERSION:
        raise CalibrationError(path, "version", f"must be {VERSION} (got {data.get('version')!r})")

    def pair(name: str, kind: type) -> tuple[Any, Any]:
        v = data.get(name)
        ok = isinstance(v, list) and len(v) == 2
        ok = ok and all(
            not isinstance(x, bool) and isinstance(x, int if kind is int else int | float)
            for x in v
        )
        if not ok:
            what = "integers" if kind is int else "numbers"
            raise CalibrationError(path, name, f"must be a list of two {what} (got {v!r})")
        return tuple(v)  # type: ignore[return-value]

    pitch, centre = pair("pitch_px", float), pair("centre_px", float)
    lenses, pixels = pair("lenses", int), pair("pixels", int)
    d = data.get("subimage_diameter_px")
    if isinstance(d, bool) or not isinstance(d, int | float):
        raise CalibrationError(path, "subimage_diameter_px", f"must be a number (got {d!r})")
    n_p = data.get("views_per_axis", 0)
    if isinstance(n_p, bool) or not isinstance(n_p, int):
        raise CalibrationError(path, "views_per_axis", f"must be an integer (got {n_p!r})")
    try:
        grid = SubimageGrid(
            pitch_px=pitch,
            centre_px=centre,
            lenses=lenses,
            pixels=pixels,
            diameter_px=float(d),
            views_per_axis=n_p,
        )
    except ValueError as exc:
        raise CalibrationError(path, "<grid>", str(exc)) from None
    off = grid.off_sensor()
    if off:
        raise CalibrationError(path, "centre_px", off)
    return grid


#: a pixel is lit above this fraction of the image's 99.9th percentile (robust to hot pixels)
LIT_LEVEL = 0.1
#: a white image must light at least this share of the pixels its sub-image discs cover
MIN_LIT_SHARE = 0.5


def lit_fraction(image: np.ndarray) -> float:
    """The fraction of pixels above :data:`LIT_LEVEL` of the image's 99.9th percentile."""
    top = float(np.percentile(image, 99.9))
    if top <= 0:
        top = float(image.max())
    return float(np.mean(image > LIT_LEVEL * top)) if top > 0 else 0.0


def check_white(image: np.ndarray, nominal: SubimageGrid, source: str = "") -> float:
    """Step 0: refuse an image that is not a white image. A white image lights the sub-image
    disc of every lens: ``lenses * pi (d / 2)^2 / pixels`` of the sensor (78 % on the shipped
    cameras; 83 % measured, the discs' rims included). A particle image lights a few per cent
    (4-12 % on the tiny camera at 0.2-1 ppm), so an image lighting less than
    :data:`MIN_LIT_SHARE` of the expected share is refused, naming both figures. Returns the
    lit fraction."""
    rows, cols = image.shape
    nx, ny = nominal.lenses
    expected = min(1.0, nx * ny * math.pi * nominal.radius_px**2 / (rows * cols))
    lit = lit_fraction(image)
    if lit < MIN_LIT_SHARE * expected:
        raise CalibrationError(
            source or None,
            "raw",
            f"not a white image: {100 * lit:.1f} % of the pixels are lit (above "
            f"{100 * LIT_LEVEL:g} % of the 99.9th percentile), where a white image of this camera "
            f"lights about {100 * expected:.0f} % (the sub-image discs of {nx} x {ny} lenses, "
            f"{nominal.diameter_px:.1f} px across); under {100 * MIN_LIT_SHARE * expected:.0f} % "
            "is refused. Calibrate from a uniformly lit image (python -m lfsim white, or a photo "
            "of a diffuse white target)",
        )
    return lit


# --------------------------------------------------------------------------------------------
# step 1: coarse pitch and phase from the profile


def _fourier(profile: np.ndarray, x: np.ndarray, pitch: float) -> complex:
    return complex(np.dot(profile, np.exp(-2j * np.pi * x / pitch)))


def _coarse_axis(
    profile: np.ndarray, nominal_pitch: float, nominal_centre: float
) -> tuple[float, float]:
    """(pitch, centre of the grid line nearest ``nominal_centre``) from a periodic profile."""
    n = profile.size
    x = np.arange(n, dtype=np.float64)
    prof = profile - profile.mean()
    lo, hi = nominal_pitch * (1 - _PITCH_SEARCH), nominal_pitch * (1 + _PITCH_SEARCH)
    # steps small enough that the phase across the sensor moves < 1/20 cycle: dP < P^2 / (20 n)
    step = nominal_pitch**2 / (20 * n)
    grid = np.arange(lo, hi + step, step)
    phases = np.exp(-2j * np.pi * x[None, :] / grid[:, None])
    power = np.abs(phases @ prof)
    i = int(np.argmax(power))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    gr = (math.sqrt(5) - 1) / 2
    c, d = b - gr * (b - a), a + gr * (b - a)
    fc, fd = abs(_fourier(prof, x, c)), abs(_fourier(prof, x, d))
    for _ in range(60):
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = abs(_fourier(prof, x, c))
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = abs(_fourier(prof, x, d))
    pitch = 0.5 * (a + b)
    # the profile peaks on the grid lines: F = |F| exp(-2 pi i x0 / P) for lines at x0 + m P
    x0 = -np.angle(_fourier(prof, x, pitch)) * pitch / (2 * np.pi)
    centre = x0 + pitch * round((nominal_centre - x0) / pitch)
    return pitch, centre


# --------------------------------------------------------------------------------------------
# step 2: windowed centroids


def _window_weights(centres: np.ndarray, half: float, n_pix: int):
    """Per lens: pixel indices (K, W) and the fraction of each pixel inside [c - half, c + half]."""
    first = np.floor(centres - half + 0.5).astype(np.int64)
    width = int(math.ceil(2 * half)) + 2
    idx = first[:, None] + np.arange(width)[None, :]
    lo = np.maximum(idx - 0.5, (centres - half)[:, None])
    hi = np.minimum(idx + 0.5, (centres + half)[:, None])
    frac = np.clip(hi - lo, 0.0, 1.0)
    inside = (idx.min(axis=1) >= 0) & (idx.max(axis=1) < n_pix)
    return np.clip(idx, 0, n_pix - 1), frac, inside


def _centroids(white: np.ndarray, cx: np.ndarray, cy: np.ndarray, px: float, py: float):
    """Light (M0) and centroids of every lens (ky, kx), windows of one pitch around (cx, cy).

    ``cx`` (Ky, Kx) and ``cy`` (Ky, Kx) are the current centre estimates; returns M0, X, Y
    (Ky, Kx) and whether each window lies on the sensor.
    """
    rows, cols = white.shape
    Ky, Kx = cx.shape
    m0 = np.zeros((Ky, Kx))
    mx = np.zeros((Ky, Kx))
    my = np.zeros((Ky, Kx))
    usable = np.zeros((Ky, Kx), dtype=bool)
    for ky in range(Ky):
        ix, fx, okx = _window_weights(cx[ky], px / 2, cols)  # (Kx, Wx)
        iy, fy, oky = _window_weights(cy[ky], py / 2, rows)  # (Kx, Wy)
        patch = white[iy[:, :, None], ix[:, None, :]]  # (Kx, Wy, Wx)
        wpatch = patch * fy[:, :, None] * fx[:, None, :]
        m0[ky] = wpatch.sum(axis=(1, 2))
        mx[ky] = (wpatch * ix[:, None, :]).sum(axis=(1, 2))
        my[ky] = (wpatch * iy[:, :, None]).sum(axis=(1, 2))
        usable[ky] = okx & oky
    with np.errstate(invalid="ignore", divide="ignore"):
        return m0, mx / m0, my / m0, usable


# --------------------------------------------------------------------------------------------
# step 3: the fit


def _fit(values: np.ndarray, along: np.ndarray, cross: np.ndarray):
    """Least squares of ``values`` on [1, along-index, cross-index]: (coefficients, residuals)."""
    design = np.column_stack([np.ones_like(along), along, cross])
    coef, *_ = np.linalg.lstsq(design, values, rcond=None)
    return coef, values - design @ coef


def calibrate_white(
    white: np.ndarray,
    nominal: SubimageGrid,
    *,
    source: str = "",
    max_iterations: int = 20,
) -> Calibration:
    """Estimate the sub-image grid from a white image (module docstring).

    Args:
        white: (rows, cols) white image, ``white[row, col]``, a fully lit pixel ~1 (any positive
            scale works for the centres; the diameter assumes 1).
        nominal: the grid expected from the drawings (lens counts, approximate pitch and centre,
            diameter): :meth:`SubimageGrid.from_camera` of the config.
        source: recorded in the result (the white image's file).
        max_iterations: of steps 2-3.

    Returns:
        :class:`Calibration`. Raises :class:`CalibrationError` when the image does not fit the
        nominal grid or too few lenses are usable.
    """
    white = np.asarray(white, dtype=np.float64)
    rows, cols = sensor_shape(nominal.pixels)
    if white.shape != (rows, cols):
        raise CalibrationError(
            source or None,
            "raw",
            f"white image is {white.shape[0]} x {white.shape[1]} but the config's sensor is {rows} x {cols}",
        )
    if not np.all(np.isfinite(white)) or float(white.max()) <= 0:
        raise CalibrationError(source or None, "raw", "white image must be finite with some light")
    check_white(white, nominal, source)
    # 1. coarse grid from the profiles (x from column sums, y from row sums)
    pitch_x, centre_x = _coarse_axis(white.sum(axis=0), nominal.pitch_px[0], nominal.centre_px[0])
    pitch_y, centre_y = _coarse_axis(white.sum(axis=1), nominal.pitch_px[1], nominal.centre_px[1])
    nx, ny = nominal.lenses
    kx = np.arange(nx) - (nx - 1) / 2
    ky = np.arange(ny) - (ny - 1) / 2
    KX, KY = np.meshgrid(kx, ky)  # (ny, nx)
    coef_x = np.array([centre_x, pitch_x, 0.0])
    coef_y = np.array([centre_y, pitch_y, 0.0])
    keep = np.ones(KX.shape, dtype=bool)
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        cx = coef_x[0] + coef_x[1] * KX + coef_x[2] * KY
        cy = coef_y[0] + coef_y[1] * KY + coef_y[2] * KX
        m0, X, Y, usable = _centroids(white, cx, cy, coef_x[1], coef_y[1])
        good = usable & np.isfinite(X) & np.isfinite(Y) & (m0 > 0)
        if good.sum() < 4:
            break
        good &= m0 >= 0.5 * np.median(m0[good])
        good &= keep
        if good.sum() < 4:
            break
        fx, rx = _fit(X[good], KX[good], KY[good])
        fy, ry = _fit(Y[good], KY[good], KX[good])
        resid = np.hypot(rx, ry)
        mad = 1.4826 * np.median(np.abs(resid - np.median(resid)))
        bad = resid > max(5 * mad, 0.5)
        if bad.any():
            idx = np.argwhere(good)[bad]
            keep[idx[:, 0], idx[:, 1]] = False
        moved = max(
            float(np.max(np.abs((fx[0] + fx[1] * KX + fx[2] * KY) - cx))),
            float(np.max(np.abs((fy[0] + fy[1] * KY + fy[2] * KX) - cy))),
        )
        coef_x, coef_y = fx, fy
        if moved < 1e-6 and not bad.any():
            break
    cx = coef_x[0] + coef_x[1] * KX + coef_x[2] * KY
    cy = coef_y[0] + coef_y[1] * KY + coef_y[2] * KX
    m0, X, Y, usable = _centroids(white, cx, cy, coef_x[1], coef_y[1])
    good = usable & np.isfinite(X) & np.isfinite(Y) & keep & (m0 > 0)
    if good.sum() < 4:
        raise CalibrationError(
            source or None,
            "raw",
            f"only {int(good.sum())} sub-images could be measured: is this a white image of this camera?",
        )
    good &= m0 >= 0.5 * np.median(m0[good])
    # axis-aligned grid through the same centroids (the decoder's model)
    ax_x, *_ = np.linalg.lstsq(
        np.column_stack([np.ones(good.sum()), KX[good]]), X[good], rcond=None
    )
    ax_y, *_ = np.linalg.lstsq(
        np.column_stack([np.ones(good.sum()), KY[good]]), Y[good], rcond=None
    )
    res = np.hypot(
        X[good] - (ax_x[0] + ax_x[1] * KX[good]), Y[good] - (ax_y[0] + ax_y[1] * KY[good])
    )
    diameter = 2.0 * math.sqrt(float(np.mean(m0[good])) / math.pi)
    grid = SubimageGrid(
        pitch_px=(float(ax_x[1]), float(ax_y[1])),
        centre_px=(float(ax_x[0]), float(ax_y[0])),
        lenses=nominal.lenses,
        pixels=nominal.pixels,
        diameter_px=diameter,
    )
    return Calibration(
        grid=grid,
        rotation_px_per_lens=(float(coef_x[2]), float(coef_y[2])),
        residual_rms_px=float(np.sqrt(np.mean(res**2))),
        residual_max_px=float(res.max()),
        lenses_used=int(good.sum()),
        iterations=iterations,
        source=source,
    )
