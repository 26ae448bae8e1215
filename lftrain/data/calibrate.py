"""Sub-image centres from a white image: the rotated, shifted lattice of a real microlens array
(and, where measured to help, a smooth residual field), as a real camera's user must measure it.

The model is the decoder's (:class:`lftrain.data.decode.SubimageGrid`, ``docs/calibration.md``):
lens (kx, ky)'s sub-image centre, in pixel-index coordinates (x, y) = (col, row) with pixel
(row, col) centred at (col, row), is

    c(kx, ky) = centre_px + R(rotation_deg) @ (pitch_px[0] (kx - (nx-1)/2),
                                               pitch_px[1] (ky - (ny-1)/2)) + residual_px[ky, kx]

with ``R(t) = [[cos t, -sin t], [sin t, cos t]]`` on (x, y) (+x turned towards +y: the sign of
``[mla] rotation_deg``, ``docs/conventions.md`` "Misaligned MLA"). Estimation:

0. **Is it white?** The image must have the config's sensor shape, be finite, and light at least
   half the share of pixels that the sub-image discs cover (:func:`check_white`).
1. **Coarse lattice, in 2-D.** The image (its central 1024 x 1024 px at most), divided by its
   local mean over two pitches (which flattens vignetting) and Hann-windowed, has a 2-D Fourier
   transform whose strongest peaks within +-8 % of the nominal pitch frequency and within
   +-20 deg of the nominal lattice axes are the lattice's two reciprocal vectors k1, k2
   (parabolic sub-bin interpolation of log |F|). Their phases give a lattice node, and the node
   nearest the nominal centre starts the fit (step 4 names the lenses). A peak under
   :data:`MIN_PEAK_RATIO` times the ring's median is "no sub-image grid found".
2. **Per-lens centres: a template fit.** Each sub-image is fitted by least squares (Gauss-Newton)
   with ``background + (b0 + bx u + by v) * area(disc(c, R) ∩ pixel)``: the exact area of the
   disc of radius R centred at c that each pixel sees (:func:`lfsim.camera.geometry.disc_rect_area`;
   its derivative in c is a difference of chord lengths, also exact), times a brightness that
   may tilt linearly across the lens (vignetting; u, v = offsets / R), over a constant
   background (a black level). Pixels within reach of a neighbour's disc are left out, so the
   model is exact on every pixel used; pixels that deviate from it by more than
   max(6 robust sigma, :data:`PIXEL_REJECT` x b0) (hot, dead) are dropped and the fit repeated.
   The radius R is one for all lenses, the least-squares best over the central lenses
   (golden-section search within +-10 % of the nominal). A template missing the central
   sub-images by over :data:`MAX_MISFIT` of their brightness (rms) is "no sub-image grid found".
3. **Grow outward.** Steps 2 and a robust affine fit of the centres on the lens indices are done
   on the lenses within 3, 10 and 30 lenses of the centre, then on all, each stage starting from
   the previous stage's lattice: a coarse error of 0.1 deg never reaches the outer lenses.
4. **Naming.** The central lens is the node nearest the nominal centre, unless the array's border
   shows on the sensor: then index shifts of -1, 0, 1 per axis are scored by lit nodes inside
   the array and dark nodes beyond it (:func:`_name_lenses`), before the last stage.
5. **The lattice.** Centres are fitted with the model above (centre, two pitches, rotation:
   Gauss-Newton) over the lenses whose disc lies wholly on the sensor, not dark (brightness under
   half the median of its 7 x 7 neighbours) and whose fit converged; lenses farther from the
   model than max(6 x the median distance, :data:`OUTLIER_FLOOR_PX`) are dropped and the fit
   repeated until none is. A rotation moving no lens by :data:`ROTATION_SNAP_PX` is 0.
6. **Residual field** (``residual_field="auto"``): a smooth field, Legendre polynomials of degrees
   2 ... :data:`FIELD_DEGREE` in the normalised lens indices per component, fitted jointly with
   the lattice, is kept only when an F-test finds it significant (p < 1e-6) and it moves some
   lens by at least :data:`FIELD_MIN_PX`. The analytic camera has none; ``docs/calibration.md``
   has the measurements that chose this rule.
7. **Diameter**: 2R; ``views_per_axis = floor(2R)``.

A calibration is saved as JSON version 2 (:meth:`Calibration.save`; every field in
``docs/calibration.md``); :func:`load_calibration` reads versions 1 (axis-aligned) and 2 and
returns the :class:`SubimageGrid`; :func:`check_calibration` refuses the calibration of another
camera, naming the field.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.polynomial import legendre
from tqdm import tqdm

from lfsim.camera.geometry import disc_rect_area
from lfsim.camera.grids import sensor_shape
from lfsim.camera.optics import Camera
from lfsim.common.io import write_bytes
from lftrain.data.decode import SubimageGrid

__all__ = [
    "Calibration",
    "CalibrationError",
    "calibrate_white",
    "check_calibration",
    "check_white",
    "load_calibration",
    "FORMAT",
    "VERSION",
]

FORMAT = "lftrain-calibration"
VERSION = 2
#: versions :func:`load_calibration` reads (1: the axis-aligned grid of earlier releases)
READ_VERSIONS = (1, 2)

#: relative half-width of the ring of pitch frequencies searched in the 2-D spectrum
_PITCH_SEARCH = 0.08
#: half-width of the sectors about the nominal lattice axes searched for the peaks (deg)
_ANGLE_SEARCH_DEG = 20.0
#: side of the central crop whose spectrum gives the coarse lattice (px)
_FFT_CROP = 1024
#: the lattice's spectral peak must exceed the ring's median modulus by this factor
MIN_PEAK_RATIO = 20.0
#: a pixel deviating from the template by more than this fraction of the lens's brightness (and
#: 6 robust sigma) is dropped as hot or dead
PIXEL_REJECT = 0.1
#: the template fits' median rms residual, as a fraction of the lenses' brightness, above which
#: the image is not a white image of this camera (2 % noise + shot noise at 8 bits: 0.021)
MAX_MISFIT = 0.2
#: the blurred template is tried when the sharp one misses the central lenses by more than
#: this fraction of their brightness (rms per pixel; the small camera's exact image 1.5e-4), and
#: kept when its mean squared residual is under BLUR_GAIN times the sharp one's (on a sharp image
#: the sharp template is exact, so the blurred one never beats it)
BLUR_TRIAL = 0.005
BLUR_GAIN = 0.9
#: a lens darker than this fraction of its neighbours' median brightness is "dark"
DARK_LEVEL = 0.5
#: lenses farther from the fitted lattice than max(6 x median distance, this) are outliers (px)
OUTLIER_FLOOR_PX = 0.02
#: highest total degree of the residual field's Legendre polynomials
FIELD_DEGREE = 4
#: a residual field moving no lens by this much is not kept (px)
FIELD_MIN_PX = 0.01
#: p-value of the F-test that keeps a residual field
FIELD_P_VALUE = 1e-6
#: a fitted rotation moving no lens by this much is reported as exactly 0 (px): a quarter of the
#: 0.002 px the aligned exact case must meet; the grid is then separable (the decoder's fast path)
ROTATION_SNAP_PX = 5e-4
#: stages of the outward growth (Chebyshev radius in lenses); the last is every lens
_STAGES = (3, 10, 30)
#: lenses fitted at once (memory: ~20 arrays of chunk x 23 x 23 float64)
_CHUNK = 2048

#: why a lens is not used in the lattice fit (Calibration.status codes)
STATUS = ("used", "off_sensor", "dark", "failed", "outlier")
USED, OFF_SENSOR, DARK, FAILED, OUTLIER = range(5)


class CalibrationError(ValueError):
    """A calibration file or white image that cannot be used; names the file and the field."""

    def __init__(self, source: str | os.PathLike[str] | None, field_name: str, message: str):
        self.source = str(source) if source is not None else "<calibration>"
        self.field = field_name
        super().__init__(f"{self.source}: {field_name}: {message}")


# --------------------------------------------------------------------------------------------
# the residual field: Legendre polynomials in the normalised lens indices


def _field_terms(degree: int) -> list[tuple[int, int]]:
    """(i, j) of P_i(s) P_j(t) with 2 <= i + j <= degree (degrees 0, 1 are the lattice's)."""
    return [(i, d - i) for d in range(2, degree + 1) for i in range(d, -1, -1)]


def _field_basis(lenses: tuple[int, int], terms: list[tuple[int, int]]) -> np.ndarray:
    """(ny, nx, T): P_i(s) P_j(t), ``s = (kx - (nx-1)/2) / max((nx-1)/2, 1)``, t likewise."""
    nx, ny = lenses
    s = (np.arange(nx) - (nx - 1) / 2) / max((nx - 1) / 2, 1)
    t = (np.arange(ny) - (ny - 1) / 2) / max((ny - 1) / 2, 1)
    deg = max([0] + [max(i, j) for i, j in terms])
    vs, vt = legendre.legvander(s, deg), legendre.legvander(t, deg)  # (nx, deg+1), (ny, deg+1)
    out = np.empty((ny, nx, len(terms)))
    for n, (i, j) in enumerate(terms):
        out[:, :, n] = vt[:, j][:, None] * vs[:, i][None, :]
    return out


@dataclass(frozen=True)
class ResidualField:
    """A smooth per-lens correction: ``residual[ky, kx] = sum_n coefficients_px[n] P_i(s) P_j(t)``
    for ``terms[n] = (i, j)`` (Legendre polynomials; s, t the lens indices scaled to [-1, 1])."""

    terms: tuple[tuple[int, int], ...]
    coefficients_px: np.ndarray  # (T, 2) px, (x, y)

    def evaluate(self, lenses: tuple[int, int]) -> np.ndarray:
        """(ny, nx, 2) float64 px."""
        return _field_basis(lenses, list(self.terms)) @ self.coefficients_px

    def to_json(self) -> dict[str, Any]:
        return {
            "basis": "legendre",
            "terms": [list(t) for t in self.terms],
            "coefficients_px": self.coefficients_px.tolist(),
        }


# --------------------------------------------------------------------------------------------
# the result


@dataclass(frozen=True)
class Calibration:
    """A measured sub-image lattice with its fit statistics.

    Attributes:
        grid: the centre model (:class:`SubimageGrid`, rotation and residual field included).
        measured_px: (ny, nx, 2) float64, each lens's template-fit centre (col, row) px; NaN where
            none was measured (off the sensor, failed).
        status: (ny, nx) int8, :data:`STATUS` index per lens (0 = used in the lattice fit).
        residual_rms_px, residual_max_px: distance of the used lenses' measured centres from the
            model (px).
        iterations: of the final lattice fit's outlier rejection.
        field_test: the residual field's decision (F statistic, threshold, its largest shift,
            kept or not).
        source: the white image's file.
        extra: further JSON fields (provenance, comparisons with the geometry).
    """

    grid: SubimageGrid
    measured_px: np.ndarray
    status: np.ndarray
    residual_rms_px: float
    residual_max_px: float
    iterations: int
    residual_field: ResidualField | None = None
    field_test: dict[str, Any] = field(default_factory=dict)
    coarse: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def lenses_used(self) -> int:
        return int(np.sum(self.status == USED))

    def excluded(self) -> dict[str, int]:
        """Lenses not used in the lattice fit, counted by reason."""
        return {STATUS[k]: int(np.sum(self.status == k)) for k in range(1, len(STATUS))}

    def to_json(self) -> dict[str, Any]:
        g = self.grid
        listed = [
            [int(kx), int(ky), STATUS[int(self.status[ky, kx])]]
            for ky, kx in np.argwhere((self.status != USED) & (self.status != OFF_SENSOR))
        ]
        return {
            "format": FORMAT,
            "version": VERSION,
            "pixels": list(g.pixels),
            "lenses": list(g.lenses),
            "centre_px": list(g.centre_px),
            "pitch_px": list(g.pitch_px),
            "rotation_deg": g.rotation_deg,
            "subimage_diameter_px": g.diameter_px,
            "views_per_axis": g.views_per_axis,
            "residual_field": None
            if self.residual_field is None
            else self.residual_field.to_json(),
            "fit": {
                "residual_rms_px": self.residual_rms_px,
                "residual_max_px": self.residual_max_px,
                "lenses_used": self.lenses_used,
                "lenses_excluded": self.excluded(),
                "excluded_lenses": listed,
                "iterations": self.iterations,
                "residual_field_test": self.field_test,
                "coarse": self.coarse,
            },
            "source": self.source,
            "conventions": "pixel-index coordinates: pixel (row, col) is centred at (x, y) = "
            "(col, row); lens (kx, ky)'s sub-image centre = centre_px + R(rotation_deg) @ "
            "(pitch_px[0] (kx - (nx-1)/2), pitch_px[1] (ky - (ny-1)/2)) + residual field, "
            "R(t) = [[cos t, -sin t], [sin t, cos t]] turning +x towards +y",
            **self.extra,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the calibration as JSON, atomically (:func:`lfsim.common.io.write_bytes`)."""
        write_bytes(path, (json.dumps(self.to_json(), indent=2) + "\n").encode("utf-8"))


# --------------------------------------------------------------------------------------------
# reading and checking


def _number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)


def load_calibration(path: str | os.PathLike[str]) -> SubimageGrid:
    """The :class:`SubimageGrid` of a calibration file (version 1: axis-aligned, rotation 0;
    version 2: rotation and residual field); :class:`CalibrationError` names the field."""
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
    version = data.get("version")
    if isinstance(version, bool) or version not in READ_VERSIONS:
        raise CalibrationError(
            path, "version", f"must be one of {list(READ_VERSIONS)} (got {version!r})"
        )

    def pair(name: str, kind: type) -> tuple[Any, Any]:
        v = data.get(name)
        ok = isinstance(v, list) and len(v) == 2
        ok = ok and all(_number(x) and (kind is not int or isinstance(x, int)) for x in v)
        if not ok:
            what = "integers" if kind is int else "finite numbers"
            raise CalibrationError(path, name, f"must be a list of two {what} (got {v!r})")
        return tuple(v)  # type: ignore[return-value]

    pitch, centre = pair("pitch_px", float), pair("centre_px", float)
    lenses, pixels = pair("lenses", int), pair("pixels", int)
    d = data.get("subimage_diameter_px")
    if not _number(d):
        raise CalibrationError(path, "subimage_diameter_px", f"must be a number (got {d!r})")
    n_p = data.get("views_per_axis", 0)
    if isinstance(n_p, bool) or not isinstance(n_p, int):
        raise CalibrationError(path, "views_per_axis", f"must be an integer (got {n_p!r})")
    rotation, residual = 0.0, None
    if version >= 2:
        rotation = data.get("rotation_deg")
        if not _number(rotation):
            raise CalibrationError(path, "rotation_deg", f"must be a number (got {rotation!r})")
        residual = _read_field(path, data.get("residual_field", None), lenses)
    try:
        grid = SubimageGrid(
            pitch_px=pitch,
            centre_px=centre,
            lenses=lenses,
            pixels=pixels,
            diameter_px=float(d),
            views_per_axis=n_p,
            rotation_deg=float(rotation),
            residual_px=residual,
        )
    except ValueError as exc:
        raise CalibrationError(path, "<grid>", str(exc)) from None
    off = _mostly_off_sensor(grid)
    if off:
        raise CalibrationError(path, "centre_px", off)
    return grid


def _read_field(path: Path, spec: Any, lenses: tuple[int, int]) -> np.ndarray | None:
    if spec is None:
        return None
    name = "residual_field"
    if not isinstance(spec, dict) or spec.get("basis") != "legendre":
        raise CalibrationError(path, name, "must be null or an object with basis 'legendre'")
    terms, coef = spec.get("terms"), spec.get("coefficients_px")
    ok_terms = isinstance(terms, list) and all(
        isinstance(t, list)
        and len(t) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 12 for v in t)
        for t in terms
    )
    if not ok_terms:
        raise CalibrationError(path, f"{name}.terms", "must be a list of [i, j] degrees (0 ... 12)")
    ok_coef = (
        isinstance(coef, list)
        and len(coef) == len(terms)
        and all(isinstance(c, list) and len(c) == 2 and all(_number(v) for v in c) for c in coef)
    )
    if not ok_coef:
        raise CalibrationError(
            path, f"{name}.coefficients_px", f"must be {len(terms)} pairs of finite numbers (x, y)"
        )
    f = ResidualField(tuple(tuple(t) for t in terms), np.asarray(coef, dtype=np.float64))
    return f.evaluate(lenses)


def _mostly_off_sensor(grid: SubimageGrid) -> str | None:
    """Why a grid cannot describe its sensor: the central lens's sub-image centre off the sensor,
    or fewer than half the lenses' centres on it (a rotated array larger than the sensor has
    some lenses off it: they are fine). None when it can."""
    c = grid.lens_centres_px()
    cols, rows = grid.pixels
    on = (c[..., 0] >= -0.5) & (c[..., 0] <= cols - 0.5) & (c[..., 1] >= -0.5)
    on &= c[..., 1] <= rows - 0.5
    if on.mean() >= 0.5 and _on(grid.centre_px, grid.pixels):
        return None
    return (
        f"only {100 * on.mean():.0f} % of the {on.size} sub-image centres lie on the sensor of "
        f"{cols} x {rows} px (central lens at ({grid.centre_px[0]:.2f}, {grid.centre_px[1]:.2f}) "
        f"px, pitch {grid.pitch_px[0]:g} x {grid.pitch_px[1]:g} px, rotation "
        f"{grid.rotation_deg:g} deg): this grid does not describe this sensor"
    )


def _on(xy: tuple[float, float], pixels: tuple[int, int]) -> bool:
    return -0.5 <= xy[0] <= pixels[0] - 0.5 and -0.5 <= xy[1] <= pixels[1] - 0.5


#: a calibration's pitch and diameter may differ from the camera's by this fraction
CAMERA_TOLERANCE = 0.1


def check_calibration(grid: SubimageGrid, cfg_or_cam: Any, source: Any) -> None:
    """Refuse a calibration (``grid``, read from ``source``) of another camera than
    ``cfg_or_cam`` (a :class:`lfsim.camera.config.Config` or :class:`lfsim.camera.optics.Camera`): its
    ``pixels`` and ``lenses`` must equal the camera's, its ``pitch_px`` and
    ``subimage_diameter_px`` lie within :data:`CAMERA_TOLERANCE` of the optics' (a real MLA is
    off by a fraction of a per cent; another camera's by more). Raises
    :class:`CalibrationError` naming ``source`` and the field."""
    cam = cfg_or_cam if isinstance(cfg_or_cam, Camera) else Camera.from_config(cfg_or_cam)
    ours = "the config's"
    for name, part, theirs, mine in (
        ("pixels", "sensor", grid.pixels, cam.pixels),
        ("lenses", "MLA", grid.lenses, cam.lenses),
    ):
        if tuple(theirs) != tuple(mine):
            raise CalibrationError(
                source,
                name,
                f"{list(theirs)}, but {ours} {part} has {list(mine)} {name}: a calibration of "
                "another camera",
            )
    pitch = cam.subimage_pitch / cam.pixel
    for v in grid.pitch_px:
        if abs(v / pitch - 1) > CAMERA_TOLERANCE:
            raise CalibrationError(
                source,
                "pitch_px",
                f"{list(grid.pitch_px)} px, but the camera's sub-image pitch is {pitch:.4f} px "
                f"(more than {100 * CAMERA_TOLERANCE:g} % apart): a calibration of another camera",
            )
    d = cam.subimage_diameter / cam.pixel
    if abs(grid.diameter_px / d - 1) > CAMERA_TOLERANCE:
        raise CalibrationError(
            source,
            "subimage_diameter_px",
            f"{grid.diameter_px:.4f} px, but the camera's sub-image diameter is {d:.4f} px "
            f"(more than {100 * CAMERA_TOLERANCE:g} % apart): a calibration of another camera",
        )


# --------------------------------------------------------------------------------------------
# step 0: is it a white image?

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
# step 1: the coarse lattice from the 2-D spectrum


def _peak_offset(lm: float, l0: float, lp: float) -> float:
    """Sub-bin offset of a parabola's vertex through (-1, lm), (0, l0), (1, lp)."""
    den = lm - 2 * l0 + lp
    return 0.0 if den >= 0 else float(np.clip(0.5 * (lm - lp) / den, -0.5, 0.5))


def _coarse_lattice(image: np.ndarray, nominal: SubimageGrid, source: str):
    """(c0, A, info): the central lens's centre (x, y) px and the lattice matrix A (2 x 2, columns
    the lattice vectors along kx and ky, px) from the 2-D spectrum of the central crop."""
    from scipy.ndimage import uniform_filter  # heavy: scipy

    rows, cols = image.shape
    pitch = float(np.mean(nominal.pitch_px))
    n = min(rows, cols, _FFT_CROP)
    r0, c0 = (rows - n) // 2, (cols - n) // 2
    crop = image[r0 : r0 + n, c0 : c0 + n]
    size = max(3, int(2 * pitch) | 1)
    local = uniform_filter(crop, size=size, mode="reflect")
    flat = crop / np.maximum(local, 1e-6 * max(float(local.max()), 1e-300)) - 1.0
    hann = np.hanning(n)
    flat = flat * hann[:, None] * hann[None, :]
    spec = np.abs(np.fft.fft2(flat))
    f1 = np.fft.fftfreq(n)
    fy, fx = f1[:, None], f1[None, :]
    f = np.hypot(fx, fy)
    ang = np.arctan2(fy, fx)
    ring = (f >= 1 / (pitch * (1 + _PITCH_SEARCH))) & (f <= 1 / (pitch * (1 - _PITCH_SEARCH)))
    if not ring.any():
        raise CalibrationError(source or None, "raw", "no sub-image grid found (image too small)")
    theta = math.radians(nominal.rotation_deg)
    floor = float(np.median(spec[ring]))
    ks, ratios = [], []
    for axis_angle in (theta, theta + math.pi / 2):
        d = np.angle(np.exp(1j * (ang - axis_angle)))
        sector = ring & (np.abs(d) <= math.radians(_ANGLE_SEARCH_DEG))
        if not sector.any():
            raise CalibrationError(source or None, "raw", "no sub-image grid found")
        iy, ix = np.unravel_index(np.argmax(np.where(sector, spec, -1.0)), spec.shape)
        ratios.append(float(spec[iy, ix]) / max(floor, 1e-300))
        lg = np.log(np.maximum(spec, 1e-300))
        dy = _peak_offset(lg[(iy - 1) % n, ix], lg[iy, ix], lg[(iy + 1) % n, ix])
        dx = _peak_offset(lg[iy, (ix - 1) % n], lg[iy, ix], lg[iy, (ix + 1) % n])
        ks.append((f1[ix] + dx / n, f1[iy] + dy / n))
    info = {"peak_ratio": min(ratios), "crop_px": n}
    if min(ratios) < MIN_PEAK_RATIO:
        raise CalibrationError(
            source or None,
            "raw",
            f"no sub-image grid found: the spectrum's peak near the nominal pitch "
            f"({pitch:.3f} px) is only {min(ratios):.1f} x the median of its ring (a white image "
            f"gives hundreds; under {MIN_PEAK_RATIO:g} is refused): is this a white image of this "
            "camera?",
        )
    K = np.array(ks).T  # columns k1, k2 (cycles / px, (x, y))
    A = np.linalg.inv(K.T)  # lattice vectors: K^T A = I
    # phases at the peaks (direct sums at the interpolated frequencies, full-image coordinates)
    yy, xx = np.mgrid[r0 : r0 + n, c0 : c0 + n]
    t = np.empty(2)
    for j in range(2):
        ph = np.exp(-2j * np.pi * (K[0, j] * xx + K[1, j] * yy))
        t[j] = -np.angle(np.sum(flat * ph)) / (2 * np.pi)
    x0 = A @ t
    cnom = np.array(nominal.centre_px)

    def nearest(x0):
        return x0 + A @ np.round(K.T @ (cnom - x0))

    centre = nearest(x0)
    # the discs are bright at the nodes, dark between them: if not, the phase is a half cell off
    offs = np.array([(i, j) for i in range(-2, 3) for j in range(-2, 3)], dtype=float)

    def mean_at(c):
        p = c[None, :] + offs @ A.T
        ci = np.clip(np.rint(p[:, 0]).astype(int), 0, cols - 1)
        ri = np.clip(np.rint(p[:, 1]).astype(int), 0, rows - 1)
        return float(np.mean(image[ri, ci]))

    half = centre + A @ np.array([0.5, 0.5])
    if mean_at(half) > mean_at(centre):
        centre = nearest(half)
    return centre, A, info


# --------------------------------------------------------------------------------------------
# step 2: the per-lens template fit


def _chord(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, R: float) -> np.ndarray:
    """Length of the chord of the disc (radius R, origin) at abscissa x, within [lo, hi]."""
    s = np.sqrt(np.maximum(R * R - x * x, 0.0))
    return np.maximum(np.minimum(hi, s) - np.maximum(lo, -s), 0.0)


def _pixel_areas(dx: np.ndarray, dy: np.ndarray, R: float):
    """Area of disc(R) ∩ the unit pixel centred at (dx, dy) from the disc's centre, and its
    derivatives in the disc centre's x and y (all of dx's broadcast shape, px^2 and px)."""
    dx, dy = np.broadcast_arrays(dx, dy)
    d = np.hypot(dx, dy)
    area = (d <= R - 0.7072).astype(np.float64)
    gx = np.zeros(d.shape)
    gy = np.zeros(d.shape)
    rim = np.nonzero((d > R - 0.7072) & (d < R + 0.7072))
    if rim[0].size:
        x, y = dx[rim], dy[rim]
        a0, a1, b0, b1 = x - 0.5, x + 0.5, y - 0.5, y + 0.5
        area[rim] = disc_rect_area(a0, a1, b0, b1, R)
        # moving the disc by +h moves the pixel by -h relative to it: dA/dcx = L(a0) - L(a1)
        gx[rim] = _chord(a0, b0, b1, R) - _chord(a1, b0, b1, R)
        gy[rim] = _chord(b0, a0, a1, R) - _chord(b1, a0, a1, R)
    return area, gx, gy


def _blurred_disc(dx: np.ndarray, dy: np.ndarray, R: float, s: float):
    """A disc of radius R with a soft edge, seen by the pixel centred at (dx, dy) from its centre:
    ``Phi((R - d) / s)`` (Phi the normal CDF, d = |(dx, dy)|), and its derivatives in the disc
    centre's x and y. ``s^2 = sigma^2 + 1/12``: a Gaussian blur of sigma plus the pixel box,
    whose projection on any direction has variance 1/12. Centrally symmetric, like the sharp
    template, so the centres stay unbiased; the curvature of the rim (~s^2 / 2R) goes into R."""
    from scipy.special import ndtr  # heavy: scipy

    d = np.hypot(dx, dy)
    z = (R - d) / s
    g = ndtr(z)
    dens = np.exp(-0.5 * z * z) / (math.sqrt(2 * math.pi) * s)
    inv = 1.0 / np.maximum(d, 1e-9)
    return g, dens * dx * inv, dens * dy * inv


@dataclass
class _LensFit:
    centre: np.ndarray  # (K, 2) px
    brightness: np.ndarray  # (K,) b0
    background: np.ndarray  # (K,)
    ssr: np.ndarray  # (K,) sum of squared residuals over the pixels kept
    kept: np.ndarray  # (K,) share of the window's pixels kept
    ok: np.ndarray  # (K,) bool
    rms: np.ndarray  # (K,) rms residual over the pixels kept (image units)


def _fit_lenses(
    image: np.ndarray,
    start: np.ndarray,
    neighbours: np.ndarray,
    R: float,
    *,
    iterations: int = 6,
    margin_px: float = 0.5,
    blur_px: float = 0.0,
    exists: np.ndarray | None = None,
) -> _LensFit:
    """Template fits (module docstring, step 2) of K lenses, chunked.

    Args:
        image: (rows, cols) float64 white image.
        start: (K, 2) starting centres (x, y) px.
        neighbours: (K, 4, 2) the predicted centres of each lens's four lattice neighbours (px);
            pixels closer to one than R + 0.71 + ``margin_px`` are not used.
        R: disc radius (px).
        blur_px: 0 for the sharp disc (exact pixel areas); else the blurred disc's edge width
            (Gaussian sigma, px): :func:`_blurred_disc`, neighbours' tails modelled, not masked.
        exists: (K, 4) bool, whether each of the four neighbours is a lens of the array (the
            blurred template adds only their tails); None: all are.
    """
    K = start.shape[0]
    out = _LensFit(
        np.full((K, 2), np.nan),
        np.full(K, np.nan),
        np.full(K, np.nan),
        np.full(K, np.inf),
        np.zeros(K),
        np.zeros(K, dtype=bool),
        np.full(K, np.nan),
    )
    for lo in range(0, K, _CHUNK):
        sl = slice(lo, min(K, lo + _CHUNK))
        ex = None if exists is None else exists[sl]
        res = _fit_chunk(image, start[sl], neighbours[sl], R, iterations, margin_px, blur_px, ex)
        for name in ("centre", "brightness", "background", "ssr", "kept", "ok", "rms"):
            getattr(out, name)[sl] = getattr(res, name)
    return out


def _fit_chunk(
    image, start, neighbours, R, iterations, margin_px, blur_px=0.0, exists=None
) -> _LensFit:
    """:func:`_fit_lenses` of one chunk. The pixels used are flattened into one list (lens-major),
    and the normal equations summed per lens with sparse sums."""
    rows, cols = image.shape
    Kn = start.shape[0]
    s_edge = math.sqrt(blur_px**2 + 1 / 12) if blur_px else 0.0
    win = R + 1.5 if not blur_px else R + 3 * s_edge
    h = int(math.ceil(win))
    oy, ox = (a.ravel() for a in np.mgrid[-h : h + 1, -h : h + 1])
    near = np.hypot(ox, oy) <= win + 0.7072  # |start - ref| <= 0.71 px
    ox, oy = ox[near], oy[near]
    ref = np.rint(start).astype(np.int64)
    C = ref[:, 0, None] + ox[None]  # (K, Q) columns
    Rw = ref[:, 1, None] + oy[None]  # (K, Q) rows
    valid = (C >= 0) & (C < cols) & (Rw >= 0) & (Rw < rows)
    valid &= np.hypot(C - start[:, 0, None], Rw - start[:, 1, None]) <= win
    if not blur_px:  # the sharp disc: pixels a neighbour's disc reaches are left out
        reach = R + 0.7072 + margin_px
        for j in range(neighbours.shape[1]):
            d = np.hypot(C - neighbours[:, j, 0, None], Rw - neighbours[:, j, 1, None])
            valid &= d >= reach
    lens, q = np.nonzero(valid)  # lens-major: each lens's pixels are contiguous
    X, Y = C[lens, q].astype(np.float64), Rw[lens, q].astype(np.float64)
    tails = 0.0
    if blur_px:  # the blurred neighbours' light, at their predicted centres (8 neighbours)
        n4 = neighbours[lens]  # (P, 4, 2): +a1, -a1, +a2, -a2
        e4 = np.ones((lens.size, 4), dtype=bool) if exists is None else exists[lens]
        c0 = start[lens]
        parts = [(n4[:, j], e4[:, j]) for j in range(4)]
        parts += [(n4[:, i] + n4[:, j] - c0, e4[:, i] & e4[:, j]) for i in (0, 1) for j in (2, 3)]
        tails = np.zeros(lens.size)
        for nb, there in parts:
            tails += there * _blurred_disc(X - nb[:, 0], Y - nb[:, 1], R, s_edge)[0]
    data = image[Rw[lens, q], C[lens, q]]
    u = (X - start[lens, 0]) / R
    v = (Y - start[lens, 1]) / R
    count = np.bincount(lens, minlength=Kn)
    from scipy.sparse import csr_matrix  # heavy: scipy

    indptr = np.concatenate([[0], np.cumsum(count)])

    def per_lens(w):
        return np.bincount(lens, weights=w, minlength=Kn)

    def sums(weights, M):
        """(K, m): per-lens sums of weights * M[:, j] (M: (P, m))."""
        S = csr_matrix((weights, np.arange(lens.size), indptr), shape=(Kn, lens.size))
        return np.asarray(S @ M)

    cx, cy = start[:, 0].copy(), start[:, 1].copy()
    lin = np.zeros((Kn, 4))  # background, b0, bx, by
    weight = np.ones(lens.size)

    def model():
        if blur_px:
            area, gx, gy = _blurred_disc(X - cx[lens], Y - cy[lens], R, s_edge)
            area = area + tails
        else:
            area, gx, gy = _pixel_areas(X - cx[lens], Y - cy[lens], R)
        B = lin[lens, 1] + lin[lens, 2] * u + lin[lens, 3] * v
        return area, gx, gy, B, data - lin[lens, 0] - B * area

    # phase 0: the linear parameters at the start; 1: Gauss-Newton on every pixel kept;
    # 2: hot and dead pixels dropped (judged at phase 1's optimum), Gauss-Newton again
    for phase in (0, 1, 2):
        if phase == 2:
            *_, resid = model()
            r = np.abs(resid)
            order = np.lexsort((r, lens))
            first = np.concatenate([[0], np.cumsum(count)[:-1]])
            med = r[order][np.minimum(first + count // 2, max(lens.size - 1, 0))]
            sigma = 1.4826 * np.where(count > 0, med, 0.0)
            thresh = np.maximum(6 * sigma, PIXEL_REJECT * np.abs(lin[:, 1]))
            weight = (r <= thresh[lens]).astype(np.float64)
        for _ in range(1 if phase == 0 else iterations):
            area, gx, gy, B, resid = model()
            cols_ = [np.ones_like(area), area, u * area, v * area]
            if phase:
                cols_ = [B * gx, B * gy] + cols_
            n = len(cols_)
            J = np.stack(cols_, axis=1)  # (P, n)
            JtJ = np.empty((Kn, n, n))
            for i in range(n):
                JtJ[:, i, :] = sums(weight * J[:, i], J)
            Jtr = sums(weight * resid, J)
            # a tiny ridge keeps lenses without rim pixels (dark, off the sensor) solvable
            ridge = 1e-9 * (1 + np.trace(JtJ, axis1=1, axis2=2))
            JtJ += ridge[:, None, None] * np.eye(n)[None]
            step = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
            if phase == 0:
                lin += step
                break
            dc = step[:, :2]
            big = np.hypot(dc[:, 0], dc[:, 1])
            scale = np.minimum(1.0, 1.0 / np.maximum(big, 1e-300))  # at most 1 px per step
            cx += scale * dc[:, 0]
            cy += scale * dc[:, 1]
            lin += step[:, 2:] * scale[:, None]
            if np.all(big < 1e-4):  # quadratic convergence: the next step is ~1e-7 px
                break
    *_, resid = model()
    ssr = per_lens(weight * resid**2)
    used = per_lens(weight)
    kept = used / np.maximum(count, 1)
    rms = np.sqrt(ssr / np.maximum(used, 1))
    moved = np.hypot(cx - start[:, 0], cy - start[:, 1])
    ok = np.isfinite(cx) & np.isfinite(cy) & (lin[:, 1] > 0) & (moved < R / 2) & (kept > 0.7)
    centre = np.stack([cx, cy], axis=1)
    return _LensFit(centre, lin[:, 1].copy(), lin[:, 0].copy(), ssr, kept, ok, rms)


# --------------------------------------------------------------------------------------------
# steps 3-5: lattice fits


def _affine_fit(D: np.ndarray, Z: np.ndarray, use: np.ndarray):
    """Robust least squares Z = c0 + D @ A^T over ``use``: (c0 (2,), A (2, 2), kept mask)."""
    use = use.copy()
    for _ in range(10):
        M = np.column_stack([np.ones(use.sum()), D[use]])
        coef, *_ = np.linalg.lstsq(M, Z[use], rcond=None)  # (3, 2)
        res = np.hypot(*(Z - np.column_stack([np.ones(len(D)), D]) @ coef).T)
        thr = max(6 * float(np.median(res[use])), 0.1)
        new = use & (res <= thr)
        if new.sum() == use.sum() or new.sum() < 4:
            break
        use = new
    return coef[0], coef[1:].T, use


def _lattice_design(D, params, basis):
    """Model and Jacobian of centres = c0 + R(th) diag(px, py) D (+ basis @ beta)."""
    cx, cy, th, px, py = params[:5]
    c, s = math.cos(th), math.sin(th)
    dx, dy = D[:, 0], D[:, 1]
    N = len(D)
    T = 0 if basis is None else basis.shape[1]
    mx = cx + c * px * dx - s * py * dy
    my = cy + s * px * dx + c * py * dy
    J = np.zeros((2 * N, 5 + 2 * T))
    J[:N, 0] = 1
    J[N:, 1] = 1
    J[:N, 2] = -s * px * dx - c * py * dy
    J[N:, 2] = c * px * dx - s * py * dy
    J[:N, 3] = c * dx
    J[N:, 3] = s * dx
    J[:N, 4] = -s * dy
    J[N:, 4] = c * dy
    if T:
        beta = params[5:].reshape(T, 2)
        mx = mx + basis @ beta[:, 0]
        my = my + basis @ beta[:, 1]
        J[:N, 5::2] = basis
        J[N:, 6::2] = basis
    return np.concatenate([mx, my]), J


def _lattice_fit(D, Z, params0, basis=None, *, aligned=False):
    """Gauss-Newton of the lattice model (+ field) on centres Z (N, 2): (params, residual (N, 2)).
    ``aligned``: the rotation held at 0."""
    T = 0 if basis is None else basis.shape[1]
    p = np.concatenate([np.asarray(params0[:5], dtype=np.float64), np.zeros(2 * T)])
    if aligned:
        p[2] = 0.0
    z = np.concatenate([Z[:, 0], Z[:, 1]])
    for _ in range(20):
        m, J = _lattice_design(D, p, basis)
        if aligned:
            J[:, 2] = 0.0
        step, *_ = np.linalg.lstsq(J, z - m, rcond=None)
        p = p + step
        if aligned:
            p[2] = 0.0  # exactly (lstsq leaves ~1e-27 in the zeroed column)
        if np.max(np.abs(step[:5])) < 1e-12 * max(1.0, np.max(np.abs(p[:2]))):
            break
    m, _ = _lattice_design(D, p, basis)
    N = len(D)
    return p, np.column_stack([Z[:, 0] - m[:N], Z[:, 1] - m[N:]])


def _params_from_affine(c0, A):
    th = math.atan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1])
    return np.array([c0[0], c0[1], th, math.hypot(A[0, 0], A[1, 0]), math.hypot(A[0, 1], A[1, 1])])


def _golden(cost, a: float, b: float, tol: float) -> float:
    """The minimiser of a unimodal ``cost`` on [a, b], to ``tol``."""
    gr = (math.sqrt(5) - 1) / 2
    c, d = b - gr * (b - a), a + gr * (b - a)
    fc, fd = cost(c), cost(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = cost(c)
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = cost(d)
    return 0.5 * (a + b)


def _fit_radius(image, start, nbrs, R0):
    """Step 2's radius: the R minimising the template fits' summed squared residuals."""

    def cost(R):
        f = _fit_lenses(image, start, nbrs, R, iterations=3)
        return float(np.sum(f.ssr[f.ok])) / max(int(f.ok.sum()), 1) if f.ok.any() else np.inf

    # to 1e-3 px: 0.002 px in the diameter; the centres do not depend on it
    return _golden(cost, 0.9 * R0, 1.1 * R0, 1e-3)


def f_scale(image, start) -> float:
    """The brightness scale of the lenses at ``start``: the median of the image there."""
    ci = np.clip(np.rint(start[:, 0]).astype(int), 0, image.shape[1] - 1)
    ri = np.clip(np.rint(start[:, 1]).astype(int), 0, image.shape[0] - 1)
    return float(np.median(image[ri, ci]))


def _mean_square(image, start, nbrs, R, blur_px, exists=None) -> float:
    """Mean squared residual per pixel of the template fits (comparable across templates)."""
    f = _fit_lenses(image, start, nbrs, R, iterations=3, blur_px=blur_px, exists=exists)
    return float(np.mean(f.rms[f.ok] ** 2)) if f.ok.any() else np.inf


def _fit_blur(image, start, nbrs, R0, exists=None):
    """The blurred template's (R, sigma): coordinate descent from the nominal radius ``R0``
    (a soft rim's half-height stays near it, where the sharp fit shrinks), sigma in [0.2, 4] px,
    R within +-10 % of ``R0``."""
    R, blur = R0, 1.0
    for _ in range(2):
        blur = _golden(
            lambda b, R=R: _mean_square(image, start, nbrs, R, b, exists), 0.2, 4.0, 0.02
        )
        R = _golden(
            lambda r, b=blur: _mean_square(image, start, nbrs, r, b, exists),
            0.9 * R0,
            1.1 * R0,
            5e-3,
        )
    return R, blur


def calibrate_white(
    white: np.ndarray,
    nominal: SubimageGrid,
    *,
    source: str = "",
    residual_field: Literal["auto", "on", "off"] = "auto",
    progress: bool = False,
) -> Calibration:
    """Estimate the sub-image lattice from a white image (module docstring, steps 0-7).

    Args:
        white: (rows, cols) white image, ``white[row, col]``, any positive scale (an integer
            camera image works as it is); the discs bright, the gaps dark.
        nominal: the grid expected from the drawings (lens counts, approximate pitch within
            +-8 %, centre within half a pitch, rotation within +-20 deg, diameter within
            +-10 %): :meth:`SubimageGrid.from_camera` of the config.
        source: recorded in the result (the white image's file) and named in errors.
        residual_field: "auto" keeps a smooth residual field only where step 5's test finds it;
            "on" always keeps it, "off" never.
        progress: show a progress bar (tqdm) over the stages.

    Returns:
        :class:`Calibration`. Raises :class:`CalibrationError` (field ``raw``) when the image does
        not fit the nominal grid, is not a white image, or too few lenses can be measured.
    """
    if residual_field not in ("auto", "on", "off"):
        raise ValueError(f"residual_field must be 'auto', 'on' or 'off' (got {residual_field!r})")
    white = _checked_white(white, nominal, source)
    sweep = _grow_outward(white, nominal, source, progress)
    status = _lens_status(sweep, white.shape, nominal.lenses, source)
    lattice = _fit_lattice(sweep, status, nominal.lenses, residual_field)
    _snap_rotation(lattice, sweep)
    grid = _grid_of(lattice, sweep.R, nominal, source)
    dist = np.hypot(lattice.res[:, 0], lattice.res[:, 1])
    nx, ny = nominal.lenses
    return Calibration(
        grid=grid,
        measured_px=sweep.measured.reshape(ny, nx, 2),
        status=status.reshape(ny, nx),
        residual_rms_px=float(np.sqrt(np.mean(dist**2))),
        residual_max_px=float(dist.max()),
        iterations=lattice.iterations,
        residual_field=lattice.field,
        field_test=lattice.field_test,
        coarse=_coarse_record(sweep),
        source=source,
    )


def _checked_white(white: np.ndarray, nominal: SubimageGrid, source: str) -> np.ndarray:
    """Step 0: the white image as float64, refused unless of the sensor's shape, finite, with
    some light, and white (:func:`check_white`)."""
    rows, cols = sensor_shape(nominal.pixels)
    white = np.asarray(white)
    if white.ndim != 2 or white.shape != (rows, cols):
        shape = " x ".join(str(s) for s in white.shape)
        raise CalibrationError(
            source or None,
            "raw",
            f"white image is {shape} but the config's sensor is {rows} x {cols}",
        )
    white = white.astype(np.float64)
    if not np.all(np.isfinite(white)) or float(white.max()) <= 0:
        raise CalibrationError(source or None, "raw", "white image must be finite with some light")
    check_white(white, nominal, source)
    return white


@dataclass
class _Sweep:
    """Steps 1-4's result (:func:`_grow_outward`). ``D``: (N, 2) lens indices from the array's
    centre, lens (kx, ky) at row ``ky * nx + kx``; ``c0``, ``A``: the last stage's affine lattice;
    ``R``, ``blur_px``: the template's radius and blur (``template``: the blur trial's record);
    ``measured``, ``bright``: (N, 2) centres (NaN where none is measured or the disc is off the
    sensor) and (N,) brightnesses; ``on``: the lenses of the last stage (disc wholly on the
    sensor), ``idx`` their rows and ``ok`` whether their fit converged; ``coarse``: step 1's
    record; ``naming``: step 4's; ``stages``: the stages' radii (lenses)."""

    D: np.ndarray
    c0: np.ndarray
    A: np.ndarray
    R: float
    blur_px: float
    template: dict
    measured: np.ndarray
    bright: np.ndarray
    on: np.ndarray
    idx: np.ndarray
    ok: np.ndarray
    coarse: dict
    naming: dict
    stages: list[float]


def _grow_outward(white: np.ndarray, nominal: SubimageGrid, source: str, progress: bool) -> _Sweep:
    """Steps 1-4: the coarse lattice, then template fits of the lenses within each stage's
    radius and an affine lattice fit of their centres, each stage starting from the previous
    one's lattice; the lenses are named before the last stage."""
    rows, cols = white.shape
    nx, ny = nominal.lenses
    KX, KY = np.meshgrid(np.arange(nx), np.arange(ny))
    D = np.stack([KX - (nx - 1) / 2, KY - (ny - 1) / 2], axis=-1).reshape(-1, 2)  # (N, 2)
    cheb = np.max(np.abs(D), axis=1)
    c0, A, coarse = _coarse_lattice(white, nominal, source)
    R = nominal.radius_px
    stages = [r for r in _STAGES if r < cheb.max()] + [float(cheb.max())]
    measured = np.full((len(D), 2), np.nan)
    bright = np.full(len(D), np.nan)
    bar = tqdm(total=len(stages), desc="calibrate", unit="stage", disable=not progress)
    naming = {"shift_lenses": [0, 0], "decided_by": "nearest node"}
    blur_px, template = 0.0, {}
    for n_stage, radius in enumerate(stages):
        if n_stage == len(stages) - 1 and n_stage > 0:
            # before the last stage: which node is the central lens, where the array's border shows
            shift, naming = _name_lenses(white, c0, A, nominal.lenses, R)
            c0 = c0 + A @ shift
        pred = c0 + D @ A.T
        sel = (cheb <= radius) & _disc_on_sensor(pred, R, cols, rows)
        if sel.sum() < 4:
            raise CalibrationError(
                source or None, "raw", "no sub-image grid found: too few lenses on the sensor"
            )
        idx = np.nonzero(sel)[0]
        nbrs = _neighbours(pred[idx], A)
        kx, ky = KX.ravel()[idx], KY.ravel()[idx]
        exists = np.stack([kx + 1 < nx, kx > 0, ky + 1 < ny, ky > 0], axis=1)
        if n_stage == 0:
            R, blur_px, template = _template_trial(white, pred[idx], nbrs, R, nominal, exists)
        f = _fit_lenses(
            white,
            pred[idx],
            nbrs,
            R,
            margin_px=0.5 if n_stage < 2 else 0.25,
            blur_px=blur_px,
            exists=exists,
        )
        measured[idx], bright[idx] = f.centre, f.brightness
        _check_stage_fit(f, idx, R, source)
        c0, A, _ = _affine_fit(D[idx], measured[idx], f.ok)
        bar.update()
    bar.close()
    # the last stage fitted every lens whose disc the lattice puts wholly on the sensor
    measured[~sel] = np.nan
    return _Sweep(
        D, c0, A, R, blur_px, template, measured, bright, sel, idx, f.ok, coarse, naming, stages
    )


def _template_trial(white, start, nbrs, R, nominal: SubimageGrid, exists):
    """Step 2's template over the central lenses: the best radius of the sharp disc, and the
    blurred disc where the sharp one misses by over :data:`BLUR_TRIAL` and the blurred one fits
    clearly better (:data:`BLUR_GAIN`). Returns (R, blur_px, the trial's record or {})."""
    R = _fit_radius(white, start, nbrs, R)
    blur_px, template = 0.0, {}
    # a soft rim (blur): the blurred template where it fits clearly better (step 2)
    sharp = _mean_square(white, start, nbrs, R, 0.0)
    if sharp > (BLUR_TRIAL * f_scale(white, start)) ** 2:
        Rb, b = _fit_blur(white, start, nbrs, nominal.radius_px, exists)
        soft = _mean_square(white, start, nbrs, Rb, b, exists)
        template = {"sharp_ms": sharp, "blurred_ms": soft, "blur_px": b}
        if soft < BLUR_GAIN * sharp:
            R, blur_px = Rb, b
    return R, blur_px, template


def _check_stage_fit(f: _LensFit, idx: np.ndarray, R: float, source: str) -> None:
    """Refuse a stage whose template misses the sub-images by over :data:`MAX_MISFIT` (rms, of
    their brightness) or that fitted fewer than 4 lenses: not a white image of this camera."""
    misfit = float(np.median(f.rms[f.ok] / f.brightness[f.ok])) if f.ok.any() else np.inf
    if misfit > MAX_MISFIT:
        raise CalibrationError(
            source or None,
            "raw",
            f"no sub-image grid found: the sub-images near the centre are not discs of "
            f"{2 * R:.2f} px on the lattice found (the template misses them by "
            f"{100 * misfit:.0f} % of their brightness, rms; a white image of this camera, "
            f"even noisy, by a few %; over {100 * MAX_MISFIT:g} % is refused): is this a white "
            "image of this camera?",
        )
    if f.ok.sum() < 4:
        raise CalibrationError(
            source or None,
            "raw",
            f"no sub-image grid found: {int(f.ok.sum())} of {idx.size} sub-images near the "
            "centre could be fitted: is this a white image of this camera?",
        )


def _lens_status(
    sweep: _Sweep, shape: tuple[int, int], lenses: tuple[int, int], source: str
) -> np.ndarray:
    """Each lens's :data:`STATUS` before the lattice fit: used, off the sensor (also a measured
    centre whose disc is not wholly on it), failed, or dark (:func:`_dark`); refused when too
    few are usable."""
    rows, cols = shape
    nx, ny = lenses
    status = np.full(len(sweep.D), OFF_SENSOR, dtype=np.int8)
    status[sweep.idx] = USED
    status[sweep.idx[~sweep.ok]] = FAILED
    dark = _dark(sweep.bright.reshape(ny, nx), (status == USED).reshape(ny, nx)).ravel()
    status[(status == USED) & dark] = DARK
    # a measured centre whose disc is not wholly on the sensor is measured, but not used
    partly = (status == USED) & ~_disc_on_sensor(sweep.measured, sweep.R, cols, rows)
    status[partly] = OFF_SENSOR
    use = status == USED
    if use.sum() < max(8, 0.25 * sweep.on.sum()):
        raise CalibrationError(
            source or None,
            "raw",
            f"no sub-image grid found: only {int(use.sum())} of {int(sweep.on.sum())} sub-images on the "
            "sensor could be measured: is this a white image of this camera?",
        )
    return status


@dataclass
class _Lattice:
    """Steps 5-6's result (:func:`_fit_lattice`): the lattice parameters ``p`` (centre x, y,
    rotation, two pitches, then the field's coefficients when it is kept), the used lenses'
    residuals ``res`` (K, 2) and mask ``use`` (N,), the outlier-rejection ``iterations``, the
    kept residual ``field`` (or None) and its test's record; ``terms`` and ``basis`` (N, T): the
    field's Legendre terms and their values at every lens."""

    p: np.ndarray
    res: np.ndarray
    use: np.ndarray
    iterations: int
    field: ResidualField | None
    field_test: dict[str, Any]
    terms: list[tuple[int, int]]
    basis: np.ndarray


def _fit_lattice(
    sweep: _Sweep, status: np.ndarray, lenses: tuple[int, int], residual_field: str
) -> _Lattice:
    """Steps 5-6: robust lattice fits (with the residual field where it is tried and kept:
    :func:`_field_decision`, ``residual_field``) until no lens is rejected as an outlier
    (``status`` marks them)."""
    D, measured = sweep.D, sweep.measured
    use = status == USED
    params0 = _params_from_affine(sweep.c0, sweep.A)
    terms = _field_terms(FIELD_DEGREE)
    basis_all = _field_basis(lenses, terms).reshape(len(D), -1)
    # step 4 (and 5 with the field): robust lattice fits until no lens is rejected
    iterations = 0
    with_field = residual_field != "off" and use.sum() > 4 * (5 + 2 * len(terms))
    for _ in range(20):
        iterations += 1
        p_aff, res_aff = _lattice_fit(D[use], measured[use], params0)
        p_use, res_use = p_aff, res_aff
        if with_field:
            p_fld, res_fld = _lattice_fit(D[use], measured[use], p_aff, basis_all[use])
            keep_field, test = _field_decision(res_aff, res_fld, len(terms), p_fld, basis_all)
            if residual_field == "on" or keep_field:
                p_use, res_use = p_fld, res_fld
        dist = np.hypot(res_use[:, 0], res_use[:, 1])
        thr = max(6 * float(np.median(dist)), OUTLIER_FLOOR_PX)
        bad = dist > thr
        if not bad.any():
            break
        where = np.nonzero(use)[0][bad]
        status[where] = OUTLIER
        use = status == USED
    field_obj = None
    field_test: dict[str, Any] = {"kept": False, "mode": residual_field}
    if with_field:
        field_test.update(test)
        field_test["mode"] = residual_field
        if p_use is p_fld:
            coef = p_fld[5:].reshape(len(terms), 2)
            field_obj = ResidualField(tuple(terms), coef)
            field_test["kept"] = True
    return _Lattice(p_use, res_use, use, iterations, field_obj, field_test, terms, basis_all)


def _snap_rotation(lattice: _Lattice, sweep: _Sweep) -> None:
    """A rotation that moves no lens by :data:`ROTATION_SNAP_PX` is 0: refit ``lattice`` as the
    separable, aligned grid (in place)."""
    D, use, p_use = sweep.D, lattice.use, lattice.p
    reach = float(np.max(np.hypot(D[:, 0] * p_use[3], D[:, 1] * p_use[4])))
    if abs(p_use[2]) * reach < ROTATION_SNAP_PX:
        lattice.p, lattice.res = _lattice_fit(
            D[use],
            sweep.measured[use],
            p_use,
            None if lattice.field is None else lattice.basis[use],
            aligned=True,
        )
        if lattice.field is not None:
            lattice.field = ResidualField(
                tuple(lattice.terms), lattice.p[5:].reshape(len(lattice.terms), 2)
            )


def _grid_of(lattice: _Lattice, R: float, nominal: SubimageGrid, source: str) -> SubimageGrid:
    """Step 7: the :class:`SubimageGrid` of the fitted lattice and diameter 2R, refused when
    its pitch or diameter is not the nominal one's (within the search's tolerances)."""
    cx, cy, th, px, py = (float(v) for v in lattice.p[:5])
    d = 2.0 * R
    for got, want in zip((px, py), nominal.pitch_px, strict=True):
        if abs(got / want - 1) > _PITCH_SEARCH:
            raise CalibrationError(
                source or None,
                "raw",
                f"no sub-image grid found near the nominal pitch: the lattice fitted has a pitch "
                f"of {px:.3f} x {py:.3f} px, the config's is {want:.3f} px (more than "
                f"{100 * _PITCH_SEARCH:g} % apart): is this a white image of this camera?",
            )
    if abs(R / nominal.radius_px - 1) > 0.0999:
        raise CalibrationError(
            source or None,
            "raw",
            f"the sub-images are not {nominal.diameter_px:.2f} px across (the config's) to within "
            "10 %: is this a white image of this camera?",
        )
    try:
        return SubimageGrid(
            pitch_px=(px, py),
            centre_px=(cx, cy),
            lenses=nominal.lenses,
            pixels=nominal.pixels,
            diameter_px=d,
            rotation_deg=math.degrees(th),
            residual_px=None if lattice.field is None else lattice.field.evaluate(nominal.lenses),
        )
    except ValueError as exc:
        raise CalibrationError(
            source or None, "raw", f"no usable sub-image grid found: {exc}"
        ) from None


def _coarse_record(sweep: _Sweep) -> dict[str, Any]:
    """Step 1's record completed with the naming, the template and the stages."""
    coarse = sweep.coarse
    coarse.update(
        {
            "naming": sweep.naming,
            "template": "blurred disc" if sweep.blur_px else "sharp disc",
            "blur_px": sweep.blur_px,
            **({"template_trial": sweep.template} if sweep.template else {}),
            "rotation_deg": math.degrees(_params_from_affine(sweep.c0, sweep.A)[2]),
            "stages_lenses": [int(r) for r in sweep.stages],
        }
    )
    return coarse


def _name_lenses(image, c0, A, lenses, R):
    """Which lattice node is lens ((nx-1)/2, (ny-1)/2): the node nearest the nominal centre
    (``c0``), unless the array's border shows. Nodes whose centre lies on the sensor, measured
    over the pixels of their inner disc (R/2) on it, are lit or dark (mean over / under a third of the lit
    nodes' median); for index shifts
    s in {-1, 0, 1}^2 the lenses 0 ... n-1 must sit on lit nodes and the nodes beyond them on dark
    ones. The shift with the fewest mismatches wins when it beats s = 0 by more than a lens or two
    (dark lenses, vignetting). Returns (shift (2,), record)."""
    rows, cols = image.shape
    nx, ny = lenses
    mx, my = np.meshgrid(np.arange(-2, nx + 2), np.arange(-2, ny + 2))
    m = np.stack([mx - (nx - 1) / 2, my - (ny - 1) / 2], axis=-1).reshape(-1, 2)
    p = c0 + m @ A.T
    r = max(R / 2, 1.0)
    # nodes whose centre is on the sensor, measured over their inner disc's pixels on it
    inner = _disc_on_sensor(p, 0.0, cols, rows)
    if not inner.any():
        return np.zeros(2), {"shift_lenses": [0, 0], "decided_by": "nearest node"}
    yy, xx = np.mgrid[-int(r) : int(r) + 1, -int(r) : int(r) + 1]
    keep = np.hypot(xx, yy) <= r
    xx, yy = xx[keep], yy[keep]
    pi = p[inner]
    ci = np.rint(pi[:, 0, None] + xx[None]).astype(int)
    ri = np.rint(pi[:, 1, None] + yy[None]).astype(int)
    on = (ci >= 0) & (ci < cols) & (ri >= 0) & (ri < rows)
    vals = image[np.clip(ri, 0, rows - 1), np.clip(ci, 0, cols - 1)] * on
    level = vals.sum(axis=1) / np.maximum(on.sum(axis=1), 1)
    lit = level > np.median(level[level >= np.median(level)]) / 3
    kx, ky = mx.ravel()[inner], my.ravel()[inner]
    best, best_bad, bad0 = np.zeros(2), None, None
    for sx in (-1, 0, 1):
        for sy in (-1, 0, 1):
            # with shift s, lens k sits on node k + s: node j holds lens j - s
            inside = (kx - sx >= 0) & (kx - sx < nx) & (ky - sy >= 0) & (ky - sy < ny)
            bad = int(np.sum(inside != lit))
            if (sx, sy) == (0, 0):
                bad0 = bad
            if best_bad is None or bad < best_bad:
                best, best_bad = np.array([sx, sy], dtype=float), bad
    if bad0 - best_bad <= 2 + 0.01 * inner.sum():
        return np.zeros(2), {
            "shift_lenses": [0, 0],
            "decided_by": "nearest node",
            "mismatches": bad0,
        }
    return best, {
        "shift_lenses": [int(best[0]), int(best[1])],
        "decided_by": "the array's border",
        "mismatches": best_bad,
        "mismatches_nearest_node": bad0,
    }


def _disc_on_sensor(c: np.ndarray, R: float, cols: int, rows: int) -> np.ndarray:
    """Whether the disc of radius R about each centre (N, 2) lies wholly on the sensor."""
    with np.errstate(invalid="ignore"):
        return (
            (c[:, 0] - R >= -0.5)
            & (c[:, 0] + R <= cols - 0.5)
            & (c[:, 1] - R >= -0.5)
            & (c[:, 1] + R <= rows - 0.5)
        )


def _neighbours(centres: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(K, 4, 2): each centre +- the two lattice vectors."""
    steps = np.stack([A[:, 0], -A[:, 0], A[:, 1], -A[:, 1]])  # (4, 2)
    return centres[:, None, :] + steps[None]


def _dark(bright: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Lenses darker than :data:`DARK_LEVEL` of the median of their 7 x 7 measured neighbours."""
    from scipy.ndimage import generic_filter  # heavy: scipy

    b = np.where(measured, bright, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows beyond the sensor
        ref = generic_filter(b, np.nanmedian, size=7, mode="constant", cval=np.nan)
        return measured & ~(bright >= DARK_LEVEL * ref)


def _field_decision(res_aff, res_fld, n_terms, p_fld, basis_all):
    """Step 5: keep the field when the F-test (p < FIELD_P_VALUE) finds it and it moves some
    lens by at least FIELD_MIN_PX. Returns (keep, record)."""
    from scipy.stats import f as f_dist  # heavy: scipy

    n = 2 * len(res_aff)
    q = 2 * n_terms
    ss0, ss1 = float(np.sum(res_aff**2)), float(np.sum(res_fld**2))
    dof = n - 5 - q
    F = ((ss0 - ss1) / q) / max(ss1 / dof, 1e-300)
    crit = float(f_dist.isf(FIELD_P_VALUE, q, dof))
    coef = p_fld[5:].reshape(n_terms, 2)
    shift = float(np.max(np.hypot(*(basis_all @ coef).T)))
    keep = F > crit and shift >= FIELD_MIN_PX
    return keep, {
        "f_statistic": F,
        "f_critical": crit,
        "p_value": FIELD_P_VALUE,
        "max_shift_px": shift,
        "min_shift_px": FIELD_MIN_PX,
        "degree": FIELD_DEGREE,
    }
