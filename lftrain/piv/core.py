"""The 3-D correlator: multi-pass FFT cross-correlation with symmetric window deformation,
sub-voxel peak fit, universal outlier detection (docs/piv.md; paper §4.1: 16³ windows, 50 %
overlap).

Axes (docs/conventions.md): volumes are arrays ``[iz, iy, ix]``; vector components are
``(u, v, w)`` along ``(x, y, z)``, in voxels per frame (frame A -> frame B). Settings and the
command line give windows as ``(x, y, z)``; inside this module everything is in array order
``(z, y, x)`` and the names say so (``win_zyx``).

One pass, for window ``W`` (per axis) and step ``S = round(W (1 - overlap))``:

1. the predictor ``D`` (the previous pass's validated field, zero in the first pass) is
   interpolated to every voxel (a not-a-knot cubic spline per axis between window centres,
   applied as a tensor product) and the volumes are deformed symmetrically, half-way each:
   ``A'(x) = A(x - D(x)/2)``, ``B'(x) = B(x + D(x)/2)`` (``scipy.ndimage.map_coordinates``),
   so that ``D`` is the displacement of the particles whose mid-point is ``x``;
2. every window of ``A'`` and ``B'`` is made zero-mean and correlated by FFT (circular, batched):
   ``R(s) = sum_x a(x) b(x + s) / sqrt(sum a^2 sum b^2)``, so ``R`` <= 1 and a window pair of one
   pattern shifted by ``s0`` peaks at ``s0``;
3. the highest value's integer position is refined per axis by a 3-point Gaussian fit,
   ``delta = (ln R- - ln R+) / (2 (ln R- - 2 ln R0 + ln R+))``, or a parabola where one of the
   three is not positive; the total is ``D(centre) + s``;
4. the normalised median test (Westerweel & Scarano 2005) flags outliers among the 26
   neighbours and replaces them by the median of their valid neighbours.

After the last pass every vector gets its standard uncertainty from the correlation statistics
of its deformed windows (Wieneke 2015; :mod:`lftrain.piv.uncertainty`). :func:`correlate_ensemble`
runs the same passes on many pairs of one steady flow and averages their correlation planes
before the peak search.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from lfsim.common.finite import nonfinite
from lfsim.common.settings import ConfigError
from lftrain.piv.uncertainty import (
    asymmetry_variance,
    repeat_gain,
    sigma_from_statistics,
    zero_mean_windows,
)

__all__ = [
    "Interpolation",
    "PIVSettings",
    "WindowGrid",
    "PassResult",
    "window_grid",
    "extract_windows",
    "correlate_windows",
    "subvoxel_offset",
    "find_peaks",
    "normalised_median_test",
    "replace_outliers",
    "interpolation_matrix",
    "dense_field",
    "spline_coefficients",
    "deform",
    "correlate_volumes",
    "correlate_ensemble",
    "FLAG_OUTLIER",
    "FLAG_NO_PEAK",
    "FLAG_UNREPLACED",
]

Interpolation = Literal["linear", "quadratic", "cubic"]
#: the B-spline order of each interpolation
_ORDERS = {"linear": 1, "quadratic": 2, "cubic": 3}
_INTERPOLATIONS = tuple(_ORDERS)
#: the predictor filters (PIVSettings.predictor_filter; Schrijer & Scarano 2008): the binomial
#: [1, 2, 1] / 4 and a Gaussian of sigma 1 vector spacing truncated at 2, along each grid axis
_KERNELS = {
    "121": np.array([1.0, 2.0, 1.0]) / 4.0,
    "gauss": np.exp(-0.5 * np.arange(-2, 3) ** 2) / np.exp(-0.5 * np.arange(-2, 3) ** 2).sum(),
}

#: flag bits of a vector (``flags`` in FIELD.h5)
FLAG_OUTLIER = 1  # failed the normalised median test; replaced
FLAG_NO_PEAK = 2  # no correlation: a window without signal in A or B (flat); replaced
FLAG_UNREPLACED = 4  # flagged and no valid vector anywhere near: left NaN

#: a window pair whose energy sqrt(sum a^2 sum b^2) is below this has no correlation (flat)
_TINY = 1e-12
#: a window whose standard deviation is below this share of its volume's has no signal
_FLAT = 1e-2
#: windows per FFT batch: 2048 windows of 16^3 in complex64 are ~40 MB per transform
_BATCH_VOXELS = 2048 * 16**3
#: zeros padded around a volume before its spline filter, so that the filter's mirror boundary
#: lies in empty space: the cubic filter's response decays as 0.268^n, 4e-4 after 6 voxels of
#: zeros (scipy pads 12; 6 makes the filter of a 141 x 141 x 71 volume 25 % cheaper)
_SPLINE_PAD = 6
#: smallest window per axis: a 3-point peak fit needs the peak's two neighbours and room around
_MIN_WINDOW = 4


def _xyz(value, name: str) -> tuple[int, int, int]:
    """A window (x, y, z) of whole voxels, each >= _MIN_WINDOW, else ConfigError naming ``name``."""
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ConfigError(None, name, f"must be 3 integers (x, y, z), got {value!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) and v == int(v) for v in vals):
        raise ConfigError(None, name, f"must be 3 integers (x, y, z), got {value!r}")
    t = tuple(int(v) for v in vals)
    if any(v < _MIN_WINDOW for v in t):
        raise ConfigError(None, name, f"must be >= {_MIN_WINDOW} voxels per axis, got {t}")
    return t  # type: ignore[return-value]


@dataclass(frozen=True)
class PIVSettings:
    """How a volume pair is correlated. Windows are (x, y, z) in voxels.

    Defaults are the paper's (§4.1): 16³ windows, 50 % overlap; 3 passes, the first with
    windows twice as large (32³, where that fits the volume) to catch displacements up to a
    quarter of it (8 voxels), then two at 16³ with the window deformation."""

    window: tuple[int, int, int] = (16, 16, 16)  # final window (x, y, z), voxels
    overlap: float = 0.5  # fraction of a window shared with the next, in [0, 1)
    passes: int = 3
    #: the first pass's window (x, y, z); None: twice ``window`` along each axis where that fits
    #: the volume (else ``window``), when passes > 1
    first_window: tuple[int, int, int] | None = None
    #: the B-spline of the volumes in the deformation: "cubic"; "quadratic" and "linear" are
    #: faster and biased (a low-order interpolator shifts fine structure by less than asked, so
    #: the passes overshoot: docs/piv.md)
    interpolation: Interpolation = "cubic"
    median_threshold: float = 2.0  # normalised median test (Westerweel & Scarano 2005)
    median_eps_vox: float = 0.1  # the test's noise level, voxels (their eps = 0.1 px)
    outlier_detection: bool = True  # the median test and replacement after every pass
    #: the standard uncertainty of every vector from correlation statistics, in the last pass
    #: (lftrain.piv.uncertainty; 6-24 % more CPU in a paper-scale 3-pass call, measured loaded)
    uncertainty: bool = True
    #: the low-pass filter of the predictor (Schrijer & Scarano 2008): the previous pass's
    #: validated field is smoothed along each axis of its grid before it is interpolated to the
    #: voxels: None (off), "121" (the binomial [1, 2, 1] / 4) or "gauss" (sigma 1 vector
    #: spacing, truncated at 2); an axis of fewer than 3 vectors is left as it is
    predictor_filter: str | None = None
    #: the filter's edge: "nearest" (the end vector repeated), "linear" (extrapolated: a linear
    #: field passes unchanged, and the end vectors are left as they are for "121")
    predictor_filter_edge: str = "nearest"

    def __post_init__(self) -> None:
        object.__setattr__(self, "window", _xyz(self.window, "window"))
        if self.first_window is not None:
            object.__setattr__(self, "first_window", _xyz(self.first_window, "first_window"))
        ov = self.overlap
        if not (isinstance(ov, int | float) and math.isfinite(ov) and 0.0 <= ov < 1.0):
            raise ConfigError(None, "overlap", f"must be in [0, 1), got {ov!r}")
        if not (isinstance(self.passes, int) and 1 <= self.passes <= 20):
            raise ConfigError(None, "passes", f"must be an integer in [1, 20], got {self.passes!r}")
        if self.interpolation not in _INTERPOLATIONS:
            raise ConfigError(
                None,
                "interpolation",
                f"must be one of {', '.join(_INTERPOLATIONS)}, got {self.interpolation!r}",
            )
        for name in ("median_threshold", "median_eps_vox"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(None, name, f"must be > 0 and finite, got {v!r}")
        if self.predictor_filter is not None and self.predictor_filter not in _KERNELS:
            raise ConfigError(
                None, "predictor_filter",
                f"must be none, {' or '.join(_KERNELS)}, got {self.predictor_filter!r}",
            )  # fmt: skip
        if self.predictor_filter_edge not in ("nearest", "linear"):
            raise ConfigError(
                None, "predictor_filter_edge",
                f"must be nearest or linear, got {self.predictor_filter_edge!r}",
            )  # fmt: skip

    def schedule(self, shape_zyx: tuple[int, int, int]) -> list[tuple[int, int, int]]:
        """The window of every pass, (x, y, z), for a volume of ``shape_zyx`` = (nz, ny, nx)
        voxels; ConfigError (field ``window`` or ``first_window``) when one is larger than the
        volume."""
        n_xyz = tuple(int(v) for v in shape_zyx[::-1])
        for name, win in (("window", self.window), ("first_window", self.first_window)):
            if win is None:
                continue
            over = [
                f"{'xyz'[i]}: {w} > {n}"
                for i, (w, n) in enumerate(zip(win, n_xyz, strict=True))
                if w > n
            ]
            if over:
                raise ConfigError(
                    None,
                    name,
                    f"{','.join(map(str, win))} is larger than the volume "
                    f"({n_xyz[0]} x {n_xyz[1]} x {n_xyz[2]} voxels, x y z) along {', '.join(over)}",
                )
        if self.passes == 1:
            return [self.window]
        first = self.first_window
        if first is None:
            first = tuple(
                2 * w if 2 * w <= n else w for w, n in zip(self.window, n_xyz, strict=True)
            )
        return [first] + [self.window] * (self.passes - 1)  # type: ignore[list-item]


@dataclass(frozen=True)
class WindowGrid:
    """The windows of one pass, in array order: ``starts[a]`` the first voxel index of every
    window along array axis ``a`` (0 = z, 1 = y, 2 = x), ``win_zyx`` its size. Window centres
    are at ``starts + (win - 1) / 2`` in voxel indices (voxel centres are integers)."""

    win_zyx: tuple[int, int, int]
    step_zyx: tuple[int, int, int]
    starts: tuple[np.ndarray, np.ndarray, np.ndarray]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Windows along (z, y, x)."""
        return tuple(len(s) for s in self.starts)  # type: ignore[return-value]

    def centres(self, axis: int) -> np.ndarray:
        """Window centres along array axis ``axis`` (0 = z), in voxel indices (float)."""
        return self.starts[axis] + 0.5 * (self.win_zyx[axis] - 1)


def window_grid(shape_zyx, win_xyz, overlap: float) -> WindowGrid:
    """The windows of size ``win_xyz`` (x, y, z) with ``overlap`` on a volume of ``shape_zyx``:
    step ``max(1, round(W (1 - overlap)))``, as many windows as fit, the set centred in the
    volume (the voxels left over split between both ends)."""
    win = tuple(int(w) for w in win_xyz[::-1])
    steps, starts = [], []
    for n, w in zip(shape_zyx, win, strict=True):
        if w > n:
            raise ValueError(f"a window of {w} voxels does not fit an axis of {n}")
        s = max(1, int(round(w * (1.0 - overlap))))
        count = (n - w) // s + 1
        first = (n - ((count - 1) * s + w)) // 2
        steps.append(s)
        starts.append(first + s * np.arange(count))
    return WindowGrid(win, tuple(steps), tuple(starts))  # type: ignore[arg-type]


def extract_windows(volume: np.ndarray, grid: WindowGrid) -> np.ndarray:
    """All windows of ``volume`` [iz, iy, ix]: (gz, gy, gx, wz, wy, wx), a copy."""
    view = np.lib.stride_tricks.sliding_window_view(volume, grid.win_zyx)
    return view[np.ix_(*grid.starts)]


def correlate_windows(
    a: np.ndarray,
    b: np.ndarray,
    mask: np.ndarray | None = None,
    workers: int = -1,
    floor: tuple[float, float] = (0.0, 0.0),
    *,
    overwrite: bool = False,
    pool: ThreadPoolExecutor | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The normalised circular cross-correlation of window pairs.

    Args:
        a, b: (n, wz, wy, wx) float windows of frames A and B.
        mask: None, or (n, wz, wy, wx) bool: the voxels both deformed frames have (a frame
            deformed near a face samples outside the volume); the means are taken over these
            and the other voxels set to 0 in both, so that particles only one frame can see
            and the empty slab do not enter the correlation.
        workers: threads for scipy.fft (-1: all cores).
        floor: (A, B): a window whose standard deviation is not above this is flat (no
            signal), for frame A and B.
        overwrite: ``a`` and ``b`` may be changed in place (float32 windows the caller made for
            this call: no copy of them is taken where the mask cuts windows).
        pool: a thread pool: frame A's windows are prepared and transformed in it while frame
            B's are in this thread (numpy and scipy.fft release the GIL).

    Returns:
        ``(R, ok)``: R (n, wz, wy, wx) float32 with ``R[k, s]`` = sum_x a'(x) b'(x + s) /
        sqrt(sum a'^2 sum b'^2) over the window (a', b' zero-mean, s taken modulo the window:
        index ``s`` stands for the shift ``s`` or ``s - w``); ``ok`` (n,) bool, False where a
        window is flat (no correlation).
    """
    import scipy.fft as sfft  # heavy: scipy

    axes = (1, 2, 3)
    shape = a.shape[1:]
    size = float(np.prod(shape))
    part = np.empty(0, dtype=np.intp)
    m = count = None
    if mask is not None:
        part = np.flatnonzero(~mask.reshape(len(mask), -1).all(axis=1))  # the windows it cuts
        if part.size:
            m = np.asarray(mask[part], dtype=np.float32)
            count = np.maximum(m.sum(axis=axes, keepdims=True), 1.0)

    def spectrum(x: np.ndarray, fft_workers: int) -> tuple[np.ndarray, np.ndarray]:
        """(the transform with its DC term 0, the energy sum x'^2) of one frame's windows."""
        x = np.asarray(x, dtype=np.float32)
        if part.size:
            # the windows the mask cuts: zero-mean over the voxels both frames have, the
            # others 0
            if not overwrite:
                x = x.copy()
            xp = x[part]
            xp -= (xp * m).sum(axis=axes, keepdims=True) / count
            xp *= m
            x[part] = xp
        # sum x'^2 = sum x^2 - (sum x)^2 / N for x' = x - mean(x): no zero-mean copy
        sx = x.sum(axis=axes, dtype=np.float64)
        e = np.maximum(np.einsum("nijk,nijk->n", x, x, dtype=np.float64) - sx * sx / size, 0.0)
        f = sfft.rfftn(x, axes=axes, workers=fft_workers)
        # the zero-mean windows' transform is this with the DC term 0: the circular
        # correlation of a' and b' is sum a b(x + s) - N mean(a) mean(b) at every s, exactly
        f[:, 0, 0, 0] = 0.0
        return f, e

    if pool is not None:
        job = pool.submit(spectrum, a, 1)
        fb, eb = spectrum(b, 1)
        fa, ea = job.result()
    else:
        fa, ea = spectrum(a, workers)
        fb, eb = spectrum(b, workers)
    energy = np.sqrt(ea * eb)
    ok = (energy > _TINY) & (ea > size * floor[0] ** 2) & (eb > size * floor[1] ** 2)
    fb *= np.conj(fa)
    del fa
    r = sfft.irfftn(fb, s=shape, axes=axes, workers=workers)
    r /= np.where(ok, energy, 1.0).astype(np.float32)[:, None, None, None]
    r[~ok] = 0.0
    return r, ok


def subvoxel_offset(cm: np.ndarray, c0: np.ndarray, cp: np.ndarray) -> np.ndarray:
    """The 3-point sub-voxel offset of a peak from its value ``c0`` and its neighbours ``cm``
    (at -1) and ``cp`` (at +1), elementwise: the Gaussian fit
    ``(ln cm - ln cp) / (2 (ln cm - 2 ln c0 + ln cp))`` (exact for a sampled Gaussian) where all
    three are > 0 and the curvature is negative, else the parabolic fit
    ``(cm - cp) / (2 (cm - 2 c0 + cp))``, else 0; clipped to [-0.5, 0.5]."""
    cm, c0, cp = (np.asarray(v, dtype=np.float64) for v in (cm, c0, cp))
    pos = (cm > 0) & (c0 > 0) & (cp > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lm, l0, lp = (np.log(np.where(pos, v, 1.0)) for v in (cm, c0, cp))
        den_g = lm - 2.0 * l0 + lp
        gauss = (lm - lp) / (2.0 * den_g)
        den_p = cm - 2.0 * c0 + cp
        parab = (cm - cp) / (2.0 * den_p)
    out = np.where(pos & (den_g < 0), gauss, np.where(den_p < 0, parab, 0.0))
    out = np.where(np.isfinite(out), out, 0.0)
    return np.clip(out, -0.5, 0.5)


def find_peaks(
    r: np.ndarray, ok: np.ndarray, with_ratio: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The displacement, peak height and peak ratio of every correlation.

    Args:
        r: (n, wz, wy, wx) circular correlations (:func:`correlate_windows`).
        ok: (n,) which of them exist.

    Returns:
        ``(disp_zyx (n, 3) float64 voxels, peak (n,) float32, ratio (n,) float32)``: the
        displacement in array order (dz, dy, dx), integer position of the highest value in
        [-w/2, w/2) plus the sub-voxel fit; the peak ratio is the highest value over the second
        highest local maximum (26-neighbour maxima, circular), inf when that is <= 0; NaN
        where ``ok`` is False. ``with_ratio`` False: the ratio is NaN (not computed: the passes
        before the last do not need it).
    """
    disp, peak, ratio, _ = _find_peaks(r, ok, with_ratio)
    return disp, peak, ratio


def _peak_values(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(flat index, idx (n, 3), peak (n,), cm (n, 3), cp (n, 3)): the highest value of every
    correlation, its circular integer position and its neighbours at -1 and +1 along each
    array axis."""
    n = r.shape[0]
    win = np.array(r.shape[1:])
    flat = r.reshape(n, -1)
    k = np.argmax(flat, axis=1)
    idx = np.stack(np.unravel_index(k, r.shape[1:]), axis=1)  # (n, 3)
    rows = np.arange(n)
    peak = flat[rows, k]
    cm = np.empty((n, 3), dtype=r.dtype)
    cp = np.empty((n, 3), dtype=r.dtype)
    for ax in range(3):
        lo, hi = idx.copy(), idx.copy()
        lo[:, ax] = (lo[:, ax] - 1) % win[ax]
        hi[:, ax] = (hi[:, ax] + 1) % win[ax]
        cm[:, ax] = r[rows, lo[:, 0], lo[:, 1], lo[:, 2]]
        cp[:, ax] = r[rows, hi[:, 0], hi[:, 1], hi[:, 2]]
    return k, idx, peak, cm, cp


def _find_peaks(r: np.ndarray, ok: np.ndarray, with_ratio: bool = True):
    """:func:`find_peaks` and the peaks' ``(idx, peak, cm, cp)`` of :func:`_peak_values` (the
    uncertainty's inputs)."""
    n = r.shape[0]
    win = np.array(r.shape[1:])
    k, idx, peak, cm, cp = _peak_values(r)
    rows = np.arange(n)
    disp = np.empty((n, 3))
    for ax in range(3):
        whole = (idx[:, ax] + win[ax] // 2) % win[ax] - win[ax] // 2
        disp[:, ax] = whole + subvoxel_offset(cm[:, ax], peak, cp[:, ax])
    values = (idx, peak.copy(), cm, cp)
    if with_ratio:
        # the second peak: the highest local maximum other than the first (the 3 x 3 x 3 maximum
        # is separable: a 3-maximum along each axis in turn, circular)
        mx = r
        for ax in (1, 2, 3):
            mx = np.maximum(mx, np.maximum(np.roll(mx, 1, axis=ax), np.roll(mx, -1, axis=ax)))
        is_max = r >= mx
        is_max.reshape(n, -1)[rows, k] = False
        second = np.where(is_max, r, -np.inf).reshape(n, -1).max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(second > 0, peak / np.where(second > 0, second, 1.0), np.inf)
    else:
        ratio = np.full(n, np.nan)
    disp[~ok] = np.nan
    peak = np.where(ok, peak, np.nan)
    ratio = np.where(ok, ratio, np.nan)
    return disp, peak.astype(np.float32), ratio.astype(np.float32), values


def _neighbours(values: np.ndarray, extrapolate: bool = False) -> np.ndarray:
    """(26, ...) the 3 x 3 x 3 neighbours (the centre left out) of every point of the last three
    axes of ``values`` (..., gz, gy, gx). Beyond the edges NaN, or with ``extrapolate`` the
    linear extrapolation ``2 u_edge - u_inner`` (an odd reflection), so that a face vector of a
    smooth field has neighbours on both sides as an interior one has."""
    lead = values.ndim - 3
    width = [(0, 0)] * lead + [(1, 1)] * 3
    if extrapolate:
        pad = np.pad(values, width, mode="reflect", reflect_type="odd")
    else:
        pad = np.pad(values, width, constant_values=np.nan)
    gz, gy, gx = values.shape[-3:]
    out = []
    for dz in (0, 1, 2):
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if (dz, dy, dx) != (1, 1, 1):
                    out.append(pad[..., dz : dz + gz, dy : dy + gy, dx : dx + gx])
    return np.stack(out)


def _nanmedian(x: np.ndarray, axis: int = 0) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: no neighbours
        return np.nanmedian(x, axis=axis)


def normalised_median_test(
    disp: np.ndarray, threshold: float = 2.0, eps: float = 0.1
) -> np.ndarray:
    """The universal outlier detection of Westerweel & Scarano (2005) in 3-D.

    For every vector and every component, with ``um`` the median of its (up to) 26 neighbours
    and ``rm`` the median of the neighbours' residuals ``|u_i - um|``, the normalised residual is
    ``r = |u0 - um| / (rm + eps)``; the three components are combined by the L2 norm
    (DESIGN.md §8, as PIVlab does in 2-D) and a vector is an outlier when that exceeds
    ``threshold``. NaN vectors (no correlation) are no neighbours and are not flagged here.
    Beyond the faces the field is extrapolated linearly (an odd reflection): with one-sided
    neighbours the exact field of an ABC flow had 19 of its 218 face vectors flagged, with the
    extrapolation none (docs/piv.md).

    Args:
        disp: (3, gz, gy, gx) displacement in voxels (NaN: missing).
        threshold: 2 in the paper's test.
        eps: the noise level in voxels (0.1).

    Returns:
        (gz, gy, gx) bool: the outliers.
    """
    nb = _neighbours(disp, extrapolate=True)  # (26, 3, gz, gy, gx)
    um = _nanmedian(nb)
    rm = _nanmedian(np.abs(nb - um[None]))
    with np.errstate(invalid="ignore"):
        r = np.abs(disp - um) / (rm + eps)
        norm = np.sqrt(np.sum(r**2, axis=0))
    return np.nan_to_num(norm, nan=0.0) > threshold


def replace_outliers(disp: np.ndarray, bad: np.ndarray, max_rounds: int = 10) -> np.ndarray:
    """``disp`` (3, gz, gy, gx) with every ``bad`` vector replaced by the median (per component)
    of its valid 26 neighbours; vectors whose neighbours are all bad are filled in later rounds
    from the ones filled before (up to ``max_rounds``); what is left stays NaN."""
    out = np.array(disp, dtype=np.float64, copy=True)
    todo = np.asarray(bad, dtype=bool).copy()
    out[:, todo] = np.nan
    for _ in range(max_rounds):
        if not todo.any():
            break
        med = _nanmedian(_neighbours(out))  # (3, gz, gy, gx)
        fill = todo & np.all(np.isfinite(med), axis=0)
        if not fill.any():
            break
        out[:, fill] = med[:, fill]
        todo &= ~fill
    return out


def interpolation_matrix(centres: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(len(points), len(centres)): the weights of a not-a-knot cubic spline through values at
    ``centres`` (increasing) evaluated at ``points`` (one axis; extrapolated beyond the end
    centres by the end pieces). Two centres give the straight line, three the parabola, one a
    constant. The spline of ``scipy.interpolate.CubicSpline(bc_type="not-a-knot")`` (tested
    against it), built here from its slopes: importing scipy.interpolate cost 0.3 s of every
    ``lftrain piv`` command."""
    x = np.asarray(centres, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    n = len(x)
    if n == 1:
        return np.ones((len(points), 1))
    dx = np.diff(x)
    eye = np.eye(n)
    slope = (eye[1:] - eye[:-1]) / dx[:, None]  # (n - 1, n): the chords' slopes of each unit
    if n == 2:
        s = np.vstack([slope, slope])
    else:
        # the slopes s_i at the centres: continuity of the second derivative inside, and the
        # not-a-knot conditions at the ends (for three centres: the parabola)
        a = np.zeros((n, n))
        b = np.zeros((n, n))
        i = np.arange(1, n - 1)
        a[i, i - 1] = dx[i]
        a[i, i] = 2 * (dx[i - 1] + dx[i])
        a[i, i + 1] = dx[i - 1]
        b[i] = 3 * (dx[i, None] * slope[i - 1] + dx[i - 1, None] * slope[i])
        if n == 3:
            a[0, :2] = 1.0
            b[0] = 2 * slope[0]
            a[-1, -2:] = 1.0
            b[-1] = 2 * slope[1]
        else:
            d = x[2] - x[0]
            a[0, 0], a[0, 1] = dx[1], d
            b[0] = ((dx[0] + 2 * d) * dx[1] * slope[0] + dx[0] ** 2 * slope[1]) / d
            d = x[-1] - x[-3]
            a[-1, -1], a[-1, -2] = dx[-2], d
            b[-1] = (dx[-1] ** 2 * slope[-2] + (2 * d + dx[-1]) * dx[-2] * slope[-1]) / d
        s = np.linalg.solve(a, b)
    # the cubic Hermite piece of each point's interval (the end pieces beyond the ends)
    k = np.clip(np.searchsorted(x, points, side="right") - 1, 0, n - 2)
    t = (points - x[k])[:, None]
    h = dx[k][:, None]
    c2 = (3 * slope[k] - 2 * s[k] - s[k + 1]) / h
    c3 = (s[k] + s[k + 1] - 2 * slope[k]) / h**2
    return eye[k] + t * (s[k] + t * (c2 + t * c3))


def dense_field(values: np.ndarray, grid: WindowGrid, points: tuple[np.ndarray, ...]) -> np.ndarray:
    """A field on the window centres of ``grid`` (..., gz, gy, gx) evaluated on the tensor grid
    ``points`` = (z indices, y indices, x indices) (voxel indices, float): (..., pz, py, px),
    the spline of :func:`interpolation_matrix` along each axis in turn."""
    out = np.asarray(values, dtype=np.float64)
    lead = out.ndim - 3
    for ax in range(3):
        m = interpolation_matrix(grid.centres(ax), points[ax])
        out = np.moveaxis(np.tensordot(m, out, axes=(1, lead + ax)), 0, lead + ax)
    return out


def spline_coefficients(volume: np.ndarray, order: int) -> np.ndarray:
    """The B-spline coefficients :func:`deform` interpolates, computed once per volume and
    reused by every pass: the volume padded with ``_SPLINE_PAD`` zeros on every side (no
    particles outside), then, for orders above 1, prefiltered (``scipy.ndimage.spline_filter``)
    with the mirror boundary far enough out in the zeros not to reach the volume. This is what
    ``map_coordinates(prefilter=True, mode="grid-constant")`` does inside the volume, done once."""
    from scipy import ndimage  # heavy: scipy

    padded = np.pad(np.asarray(volume, dtype=np.float32), _SPLINE_PAD)
    if order == 1:
        return padded
    return ndimage.spline_filter(padded, order=order, mode="mirror", output=np.float32)


def deform(
    coefficients: np.ndarray,
    disp_zyx: np.ndarray,
    sign: float,
    order: int,
    lo_zyx: tuple[int, int, int] = (0, 0, 0),
) -> tuple[np.ndarray, np.ndarray]:
    """The volume sampled at ``x + sign * disp(x)`` over a box of voxels: ((rz, ry, rx) float32,
    (rz, ry, rx) bool where the sample point lies inside the volume, within half a voxel of the
    outer voxel centres).

    ``coefficients`` from :func:`spline_coefficients` (the volume (nz, ny, nx) padded);
    ``disp_zyx`` (3, rz, ry, rx) in array order and voxels, on the box of voxels that starts at
    voxel ``lo_zyx`` (the whole volume by default: a pass deforms only the voxels its windows
    cover). Outside the volume is 0 (no particles). ``order`` 1 (trilinear), 2 or 3 (cubic
    B-spline). scipy.ndimage releases the GIL: the two frames deform in parallel threads.

    The sampling uses ``mode="nearest"``: every spline tap of a point inside the volume lies in
    the padded coefficients, where all modes agree, and ``"nearest"`` skips the per-tap bounds
    test of ``"grid-constant"`` (40 % of the cubic call's time on a 141 x 141 x 71 volume).
    Points outside get some value there, which does not matter: they are masked (``inside``)."""
    from scipy import ndimage  # heavy: scipy

    pad = _SPLINE_PAD
    full = tuple(n - 2 * pad for n in coefficients.shape)
    region = disp_zyx.shape[1:]
    coords = np.multiply(disp_zyx, sign, dtype=np.float64)
    for ax in range(3):
        shape = [1, 1, 1]
        shape[ax] = region[ax]
        coords[ax] += (lo_zyx[ax] + np.arange(region[ax])).reshape(shape)
    inside = np.ones(region, dtype=bool)
    for ax, n in enumerate(full):
        # only voxels within the largest displacement of a face can sample outside
        reach = int(math.ceil(float(np.max(np.abs(disp_zyx[ax]))))) + 1
        first = max(0, reach - lo_zyx[ax])  # box voxels [0, first) lie within reach of face 0
        last = min(region[ax], max(0, n - reach - lo_zyx[ax]))  # [last, r) within reach of n
        for part in (slice(0, min(first, region[ax])), slice(last, region[ax])):
            if part.stop <= part.start:
                continue
            sl = [slice(None)] * 3
            sl[ax] = part
            c = coords[ax][tuple(sl)]
            inside[tuple(sl)] &= (c >= -0.5) & (c <= n - 0.5)
    coords += pad
    out = ndimage.map_coordinates(
        coefficients, coords, order=order, mode="nearest", output=np.float32, prefilter=False
    )
    return out, inside


@dataclass
class PassResult:
    """The field after one pass, in array order: ``disp_zyx`` (3, gz, gy, gx) voxels (validated
    and replaced), ``flags`` (gz, gy, gx) uint8 (FLAG_*), ``peak`` and ``ratio`` (gz, gy, gx)."""

    grid: WindowGrid
    window_xyz: tuple[int, int, int]
    disp_zyx: np.ndarray
    flags: np.ndarray
    peak: np.ndarray
    ratio: np.ndarray
    seconds: float = 0.0
    stats: dict = field(default_factory=dict)
    #: (3, gz, gy, gx) the pass's vectors before the outlier replacement (NaN: no correlation)
    raw_disp_zyx: np.ndarray | None = None
    #: (3, gz, gy, gx) the standard uncertainty (1 sigma, voxels) of every component, in array
    #: order (:mod:`lftrain.piv.uncertainty`): the last pass only (None before it, or with
    #: ``settings.uncertainty`` off); NaN where the vector was replaced or has no correlation
    sigma_zyx: np.ndarray | None = None
    #: pairs whose correlation planes were averaged (:func:`correlate_ensemble`; 1 for a pair)
    pairs: int = 1


def _shifted(grid: WindowGrid, lo_zyx) -> WindowGrid:
    """``grid`` with its window starts counted from voxel ``lo_zyx`` (a box of the volume)."""
    starts = tuple(st - int(o) for st, o in zip(grid.starts, lo_zyx, strict=True))
    return WindowGrid(grid.win_zyx, grid.step_zyx, starts)  # type: ignore[arg-type]


def _windows(a, b, valid, grid: WindowGrid, pool):
    """(wa, wb, wm): every window of ``a`` and ``b`` as float32 (n, wz, wy, wx) copies, and of
    the mask ``valid`` (None where there is none or it covers everything)."""
    n = int(np.prod(grid.shape))
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if pool is not None:
        job = pool.submit(extract_windows, a, grid)
        wb = extract_windows(b, grid).reshape(n, *grid.win_zyx)
        wa = job.result().reshape(n, *grid.win_zyx)
    else:
        wa = extract_windows(a, grid).reshape(n, *grid.win_zyx)
        wb = extract_windows(b, grid).reshape(n, *grid.win_zyx)
    wm = None
    if valid is not None and not valid.all():
        wm = extract_windows(valid, grid).reshape(n, *grid.win_zyx)
    return wa, wb, wm


def _batches(grid: WindowGrid):
    """Slices of the windows of ``grid`` in FFT batches of about ``_BATCH_VOXELS`` voxels."""
    n = int(np.prod(grid.shape))
    per = max(1, _BATCH_VOXELS // int(np.prod(grid.win_zyx)))
    return [slice(i, i + per) for i in range(0, n, per)]


def _statistics(wa, wb, m, idx) -> np.ndarray:
    """(n, 3) the asymmetry variance ``s^2`` of the peaks at ``idx`` (array order) on R's scale:
    :func:`lftrain.piv.uncertainty.asymmetry_variance` of the zero-mean windows over the energy
    ``sum a'^2 sum b'^2``; 0 for a flat window."""
    ap, ea = zero_mean_windows(wa, m)
    bp, eb = zero_mean_windows(wb, m)
    energy = ea * eb
    s2 = asymmetry_variance(ap, bp, idx)
    return s2 / np.where(energy > _TINY**2, energy, np.inf)[:, None]


def _correlate_pass(
    a, b, valid, grid: WindowGrid, workers: int, floor, with_ratio: bool, pool=None,
    with_sigma: bool = False,
):  # fmt: skip
    """Correlate every window of ``grid``; ``valid`` None or the (nz, ny, nx) bool voxels both
    frames have (the mask of :func:`correlate_windows`, applied to the batches that need it);
    ``pool`` a thread pool for frame A's share (:func:`correlate_windows`). Returns (disp,
    peak, ratio, sigma) on the grid, array order; sigma (3, gz, gy, gx) or None."""
    gshape = grid.shape
    n = int(np.prod(gshape))
    wa, wb, wm = _windows(a, b, valid, grid, pool)
    disp = np.empty((n, 3))
    peak = np.empty(n, dtype=np.float32)
    ratio = np.empty(n, dtype=np.float32)
    sigma = np.full((n, 3), np.nan) if with_sigma else None
    for j in _batches(grid):
        m = wm[j] if wm is not None and not wm[j].all() else None
        # wa, wb are this call's own copies: the mask may change them in place
        r, ok = correlate_windows(wa[j], wb[j], m, workers, floor, overwrite=True, pool=pool)
        disp[j], peak[j], ratio[j], (idx, r0, cm, cp) = _find_peaks(r, ok, with_ratio)
        if sigma is not None:
            sg = sigma_from_statistics(r0[:, None], cm, cp, _statistics(wa[j], wb[j], m, idx))
            sigma[j] = np.where(ok[:, None], sg, np.nan)
    return (
        _on_grid(disp, grid),
        peak.reshape(gshape),
        ratio.reshape(gshape),
        None if sigma is None else _on_grid(sigma, grid),
    )


def _on_grid(x: np.ndarray, grid: WindowGrid) -> np.ndarray:
    """(n, 3) per window -> (3, gz, gy, gx)."""
    return np.moveaxis(x.reshape(*grid.shape, -1), -1, 0)


def _check_pair(a, b, what: str = "") -> tuple[np.ndarray, np.ndarray]:
    """``a``, ``b`` as float32 volumes, or ValueError (shapes, dimensions, non-finite values)."""
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if a.ndim != 3 or b.ndim != 3:
        raise ValueError(f"{what}volumes must be 3-D [z, y, x], got {a.shape} and {b.shape}")
    if a.shape != b.shape:
        raise ValueError(f"{what}the volumes differ in shape: {a.shape} and {b.shape} (z, y, x)")
    for name, v in (("A", a), ("B", b)):
        why = nonfinite(v, "voxels")
        if why:
            raise ValueError(f"{what}volume {name}: {why}")
    return a, b


def _floor(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """A window is flat (no correlation) when its standard deviation is below this share of
    its volume's: the spline's ringing leaves ~1e-4 of a particle's peak a few voxels away."""
    return (_FLAT * float(a.std()), _FLAT * float(b.std()))


def _smooth(values: np.ndarray, kind: str | None, edge: str = "nearest") -> np.ndarray:
    """(3, gz, gy, gx) ``values`` low-passed along each grid axis of >= 3 vectors by the
    kernel ``kind`` (:data:`_KERNELS`; None: unchanged)."""
    if kind is None:
        return values
    k = _KERNELS[kind]
    h = len(k) // 2
    out = values
    for ax in (1, 2, 3):
        n = out.shape[ax]
        if n < 3:
            continue
        f = np.moveaxis(out, ax, -1)
        if edge == "linear":
            d0 = f[..., 1:2] - f[..., :1]
            d1 = f[..., -1:] - f[..., -2:-1]
            lo = f[..., :1] - d0 * np.arange(h, 0, -1)
            hi = f[..., -1:] + d1 * np.arange(1, h + 1)
        else:
            lo = np.repeat(f[..., :1], h, axis=-1)
            hi = np.repeat(f[..., -1:], h, axis=-1)
        g = np.concatenate([lo, f, hi], axis=-1)
        r = sum(k[i] * g[..., i : i + n] for i in range(len(k)))
        out = np.moveaxis(r, -1, ax)
    return out


def _predictor(prev: PassResult, grid: WindowGrid, settings: PIVSettings | None = None):
    """(known, lo, dense, pred): the previous pass's field with NaN as 0, the first voxel of the
    box the windows of ``grid`` cover (the set is centred: up to a window's step of voxels at
    the faces belongs to no window), the field interpolated to every voxel of that box, and at
    the new window centres."""
    known = np.where(np.isfinite(prev.disp_zyx), prev.disp_zyx, 0.0)
    if settings is not None:
        known = _smooth(known, settings.predictor_filter, settings.predictor_filter_edge)
    lo = tuple(int(st[0]) for st in grid.starts)
    hi = tuple(int(st[-1]) + w for st, w in zip(grid.starts, grid.win_zyx, strict=True))
    voxels = tuple(np.arange(i, j, dtype=np.float64) for i, j in zip(lo, hi, strict=True))
    dense = dense_field(known, prev.grid, voxels)
    pred = dense_field(known, prev.grid, tuple(grid.centres(ax) for ax in range(3)))
    return lo, dense, pred


def _coefficients(a, b, order: int, pool):
    """Both volumes' spline coefficients at once (scipy.ndimage releases the GIL)."""
    if pool is not None:
        fc = pool.submit(spline_coefficients, a, order)
        cb = spline_coefficients(b, order)
        return fc.result(), cb
    return spline_coefficients(a, order), spline_coefficients(b, order)


def _deform_pair(coef, dense, order: int, lo, pool):
    """(A', B', valid): both frames deformed half-way by ``dense`` over the box from ``lo``."""
    if pool is not None:
        fa = pool.submit(deform, coef[0], dense, -0.5, order, lo)
        bd, inb = deform(coef[1], dense, +0.5, order, lo)
        ad, ina = fa.result()
    else:
        ad, ina = deform(coef[0], dense, -0.5, order, lo)
        bd, inb = deform(coef[1], dense, +0.5, order, lo)
    return ad, bd, ina & inb


def _filter_matrix(n: int, kind: str, edge: str) -> np.ndarray:
    """(n, n) the matrix of :func:`_smooth` along one axis of ``n`` vectors."""
    eye = np.broadcast_to(np.eye(n)[:, None, None, :], (n, 1, 1, n))
    return _smooth(np.ascontiguousarray(eye), kind, edge)[:, 0, 0, :].T


def _repeat_gain(grid: WindowGrid, passes: int, settings: PIVSettings | None = None) -> np.ndarray:
    """(gz, gy, gx) :func:`lftrain.piv.uncertainty.repeat_gain` of ``passes`` corrector passes
    on ``grid``: per array axis the mean of the spline predictor over each window's voxels
    and the windows' overlap (the share of voxels two windows have in common)."""
    mean, corr = [], []
    for ax in range(3):
        w = grid.win_zyx[ax]
        starts = grid.starts[ax]
        lo = int(starts[0])
        vox = interpolation_matrix(grid.centres(ax), np.arange(lo, int(starts[-1]) + w))
        mean.append(np.stack([vox[s - lo : s - lo + w].mean(axis=0) for s in starts]))
        lag = np.abs(np.subtract.outer(starts, starts))
        corr.append(np.maximum(0.0, 1.0 - lag / w))
    filters = None
    if settings is not None and settings.predictor_filter is not None:
        filters = [_filter_matrix(g, settings.predictor_filter, settings.predictor_filter_edge)
                   for g in grid.shape]  # fmt: skip
    return repeat_gain(mean, corr, passes, filters)


def _through_passes(sigma, schedule, grid: WindowGrid, settings: PIVSettings | None = None):
    """The last pass's measured sigma (3, gz, gy, gx) times the square root of
    :func:`_repeat_gain` of the passes on ``grid`` (the trailing passes of ``schedule`` with the
    last window); None stays None."""
    if sigma is None:
        return None
    m = 0
    while m < len(schedule) and schedule[-1 - m] == schedule[-1]:
        m += 1
    return sigma * np.sqrt(_repeat_gain(grid, m, settings))


def _finish_pass(
    grid, win_xyz, pred, resid, peak, ratio, sigma, settings: PIVSettings, t0: float,
    pairs: int = 1,
) -> PassResult:  # fmt: skip
    """The pass's field: predictor + residual, flagged, validated and replaced; sigma NaN where
    the vector was replaced or has no correlation."""
    disp = pred + resid
    flags = np.zeros(grid.shape, dtype=np.uint8)
    no_peak = ~np.all(np.isfinite(disp), axis=0)
    flags[no_peak] |= FLAG_NO_PEAK
    raw = disp.copy()
    if settings.outlier_detection:
        out = normalised_median_test(disp, settings.median_threshold, settings.median_eps_vox)
        flags[out] |= FLAG_OUTLIER
        disp = replace_outliers(disp, out | no_peak)
    left = ~np.all(np.isfinite(disp), axis=0)
    flags[left] |= FLAG_UNREPLACED
    if sigma is not None:
        sigma = np.where((flags == 0)[None], sigma, np.nan).astype(np.float32)
    return PassResult(
        grid, tuple(win_xyz), disp, flags, peak, ratio, time.perf_counter() - t0,
        raw_disp_zyx=raw, sigma_zyx=sigma, pairs=pairs,
    )  # fmt: skip


def correlate_volumes(
    a: np.ndarray,
    b: np.ndarray,
    settings: PIVSettings | None = None,
    *,
    workers: int = -1,
) -> list[PassResult]:
    """Correlate the volume pair ``a`` -> ``b`` (both (nz, ny, nx), finite, the same shape).

    Returns every pass's :class:`PassResult`; the last is the result, with the uncertainty
    ``sigma_zyx`` (:mod:`lftrain.piv.uncertainty`) unless ``settings.uncertainty`` is off.
    Raises ConfigError (field ``window``/``first_window``) for a window larger than the volume
    and ValueError for volumes that cannot be correlated (shapes, dimensions, non-finite
    values)."""
    settings = settings or PIVSettings()
    a, b = _check_pair(a, b)
    order = _ORDERS[settings.interpolation]
    floor = _floor(a, b)
    coef = None  # the spline coefficients of (a, b), computed when the first deformation needs them
    pool = ThreadPoolExecutor(2) if workers != 1 else None
    results: list[PassResult] = []
    prev: PassResult | None = None
    schedule = settings.schedule(a.shape)
    try:
        for p, win_xyz in enumerate(schedule):
            t0 = time.perf_counter()
            grid = window_grid(a.shape, win_xyz, settings.overlap)
            if prev is None:
                pred = np.zeros((3, *grid.shape))
                ad, bd, valid, box = a, b, None, grid
            else:
                lo, dense, pred = _predictor(prev, grid, settings)
                if coef is None:
                    coef = _coefficients(a, b, order, pool)
                ad, bd, valid = _deform_pair(coef, dense, order, lo, pool)
                del dense
                box = _shifted(grid, lo)
            last = p == len(schedule) - 1
            resid, peak, ratio, sigma = _correlate_pass(
                ad, bd, valid, box, workers, floor, last, pool, last and settings.uncertainty
            )
            sigma = _through_passes(sigma, schedule, grid, settings)
            prev = _finish_pass(grid, win_xyz, pred, resid, peak, ratio, sigma, settings, t0)
            results.append(prev)
    finally:
        if pool is not None:
            pool.shutdown()
    return results


def correlate_ensemble(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    settings: PIVSettings | None = None,
    *,
    workers: int = -1,
) -> list[PassResult]:
    """The ensemble correlation of many pairs of one steady flow: in every pass each pair is
    deformed by the same predictor (the previous pass's ensemble field) and correlated, and the
    correlation planes of all pairs are averaged, window by window, before the peak search
    (each pair's plane normalised as :func:`correlate_windows` makes it; a window flat in one
    pair is left out of that pair's share). The validation, replacement and schedule are
    :func:`correlate_volumes`'s; with one pair the result is the same.

    Args:
        pairs: a sequence of ``(a, b)`` volume pairs (nz, ny, nx), all of one shape and
            finite; it is read once per pass (``len`` and indexing), so a sequence that loads
            its volumes from disk on ``__getitem__`` keeps only one pair in memory.
        settings: the correlator's (None: the defaults).

    Returns:
        every pass's :class:`PassResult` (``pairs`` = the number of pairs); the last has the
        uncertainty of the ensemble field (:mod:`lftrain.piv.uncertainty`: the voxel
        contributions of all pairs summed, at the integer peak 0 that the deformation aims for;
        NaN where the ensemble peak lies elsewhere).

    Raises ValueError for no pairs or pairs that cannot be correlated (naming the pair) and
    ConfigError for a window larger than the volume."""
    settings = settings or PIVSettings()
    count = len(pairs)
    if count == 0:
        raise ValueError("no pairs to correlate")
    a0, _ = _check_pair(*pairs[0], what="pair 0: ")
    shape = a0.shape
    del a0
    order = _ORDERS[settings.interpolation]
    schedule = settings.schedule(shape)
    pool = ThreadPoolExecutor(2) if workers != 1 else None
    results: list[PassResult] = []
    prev: PassResult | None = None
    try:
        for p, win_xyz in enumerate(schedule):
            t0 = time.perf_counter()
            grid = window_grid(shape, win_xyz, settings.overlap)
            last = p == len(schedule) - 1
            with_sigma = last and settings.uncertainty
            n = int(np.prod(grid.shape))
            acc = np.zeros((n, *grid.win_zyx), dtype=np.float32)
            used = np.zeros(n, dtype=np.int64)
            s2 = np.zeros((n, 3)) if with_sigma else None
            if prev is None:
                pred = np.zeros((3, *grid.shape))
            else:
                lo, dense, pred = _predictor(prev, grid, settings)
            for i in range(count):
                a, b = _check_pair(*pairs[i], what=f"pair {i}: ")
                if a.shape != shape:
                    raise ValueError(
                        f"pair {i}: volumes of {a.shape}, pair 0 {shape} (z, y, x): one grid"
                    )
                floor = _floor(a, b)
                if prev is None:
                    ad, bd, valid, box = a, b, None, grid
                else:
                    coef = _coefficients(a, b, order, pool)
                    ad, bd, valid = _deform_pair(coef, dense, order, lo, pool)
                    del coef
                    box = _shifted(grid, lo)
                wa, wb, wm = _windows(ad, bd, valid, box, pool)
                del ad, bd, valid
                for j in _batches(grid):
                    m = wm[j] if wm is not None and not wm[j].all() else None
                    r, ok = correlate_windows(
                        wa[j], wb[j], m, workers, floor, overwrite=True, pool=pool
                    )
                    acc[j] += r  # 0 where not ok
                    used[j] += ok
                    if s2 is not None:
                        zero = np.zeros((len(r), 3), dtype=np.int64)
                        s2[j] += np.where(ok[:, None], _statistics(wa[j], wb[j], m, zero), 0.0)
                del wa, wb, wm
            ok = used > 0
            acc /= np.maximum(used, 1).astype(np.float32)[:, None, None, None]
            disp = np.empty((n, 3))
            peak = np.empty(n, dtype=np.float32)
            ratio = np.empty(n, dtype=np.float32)
            sigma = np.full((n, 3), np.nan) if with_sigma else None
            for j in _batches(grid):
                disp[j], peak[j], ratio[j], (idx, r0, cm, cp) = _find_peaks(acc[j], ok[j], last)
                if sigma is not None:
                    sg = sigma_from_statistics(
                        r0[:, None], cm, cp, s2[j] / np.maximum(used[j], 1)[:, None] ** 2
                    )
                    at0 = ok[j] & ~idx.any(axis=1)
                    sigma[j] = np.where(at0[:, None], sg, np.nan)
            del acc
            sigma = _through_passes(
                None if sigma is None else _on_grid(sigma, grid), schedule, grid, settings
            )
            prev = _finish_pass(
                grid, win_xyz, pred, _on_grid(disp, grid), peak.reshape(grid.shape),
                ratio.reshape(grid.shape), sigma, settings, t0, pairs=count,
            )  # fmt: skip
            results.append(prev)
    finally:
        if pool is not None:
            pool.shutdown()
    return results
