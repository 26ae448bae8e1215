"""The standard uncertainty of every vector from correlation statistics (Wieneke 2015, "PIV
uncertainty quantification from correlation statistics", Meas. Sci. Technol. 26 074002), in 3-D
(docs/piv.md, "Uncertainty").

After the last pass the deformed windows ``a'``, ``b'`` (zero-mean, masked as the correlation
had them) should match: their correlation peak, at the integer shift ``k``, would be symmetric,
``R(k + e) = R(k - e)`` along each axis ``e``. The correlation is a sum of voxel products, so
its value at each of the peak's two neighbours is a sum of contributions, one per voxel ``x``:

    C+(x) = a'(x) b'(x + k + e),    C-(x) = a'(x + e) b'(x + k)

(``sum_x C-(x) = R(k - e)``, circularly, as the FFT correlates; pairing ``x`` with ``x + e`` in
both keeps every contribution local). Their difference ``dC(x) = C+(x) - C-(x)`` sums to the
peak's asymmetry, and its spread over the window is how far that sum can be trusted: the
variance of the sum is

    s^2 = sum_x sum_{|h| <= H} dC'(x) dC'(x + h),    dC' = dC - mean(dC),

the covariance of neighbouring contributions (a particle image spans several voxels, so they
are not independent) summed over lags ``h`` in a box of half-width ``H`` per axis (``LAGS``;
``H = 0`` is the sum of squares; over all lags the sum would be 0, the mean being removed).
The uncertainty is the displacement that an asymmetry of ``s`` makes in the 3-point Gaussian
fit of the peak, the two neighbours ``c1, c2 = (R- + R+)/2 +- s/2`` about their mean:

    sigma = (ln c1 - ln c2) / (4 ln R0 - 2 ln c1 - 2 ln c2)

(Wieneke's Eq. for the Gaussian fit; where one of them is not positive, the parabola's
``s / (4 (R0 - (R- + R+)/2))``, as the peak fit falls back to it). Everything is normalised by
the window energy ``sqrt(sum a'^2 sum b'^2)`` as R is. For an ensemble correlation (the mean of
P pairs' correlations) the contributions of all pairs add: ``s^2 = sum_p s_p^2 / P^2``.

What it does not see: a bias common to A' and B' (a window's spatial filtering of a curved
field, the deformation's gain below 1, a reconstruction's elongation): the estimate is of the
random error, and ``sigma_vox`` is that alone. :func:`filtering_bias` is the top-hat window's
spatial-filtering bias from the field's curvature, a diagnostic that is not added to it: on the
seeds it was derived on it explained little of the systematic error (docs/piv.md, "Uncertainty").
"""

from __future__ import annotations

from math import comb

import numpy as np

__all__ = [
    "LAGS",
    "FILTER_KAPPA",
    "zero_mean_windows",
    "asymmetry_variance",
    "sigma_from_statistics",
    "repeat_gain",
    "filtering_bias",
]

#: the half-width (voxels, per axis) of the box of lags over which the covariance of the voxel
#: contributions is summed: chosen on a calibration seed set (docs/piv.md, "Uncertainty")
LAGS = 1

#: the share of the one-pass top-hat bias ``sum_a (W_a^2 / 24) d2u/dx_a^2`` that the final
#: multi-pass field shows, as :func:`filtering_bias` estimates it from that field: the least-squares
#: slope of the true error on the estimate over u, w of the Lamb-Oseen pairs and v of the
#: cylinder wake at mu = 0, seeds 1000-1003 (benchmarks.piv, "uncertainty"; docs/piv.md)
FILTER_KAPPA = 0.21


def zero_mean_windows(
    x: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(x', sum x'^2): the windows ``x`` (n, wz, wy, wx) made zero-mean as
    :func:`lftrain.piv.core.correlate_windows` correlates them: over the voxels of ``mask``
    (n, wz, wy, wx) bool and 0 elsewhere, or over the whole window without one. float32 and
    (n,) float64."""
    axes = (1, 2, 3)
    x = np.asarray(x, dtype=np.float32)
    if mask is None:
        xp = x - x.mean(axis=axes, keepdims=True, dtype=np.float64).astype(np.float32)
    else:
        m = np.asarray(mask, dtype=np.float32)
        count = np.maximum(m.sum(axis=axes, keepdims=True), 1.0)
        xp = (x - (x * m).sum(axis=axes, keepdims=True) / count) * m
    return xp, np.einsum("nijk,nijk->n", xp, xp, dtype=np.float64)


def _box(x: np.ndarray, half: int) -> np.ndarray:
    """The circular box sum of half-width ``half`` over the window axes (1, 2, 3)."""
    out = x
    for ax in (1, 2, 3):
        acc = out.copy()
        for h in range(1, half + 1):
            acc += np.roll(out, h, axis=ax)
            acc += np.roll(out, -h, axis=ax)
        out = acc
    return out


def asymmetry_variance(
    ap: np.ndarray, bp: np.ndarray, idx: np.ndarray, lags: int | None = None
) -> np.ndarray:
    """(n, 3) ``s^2`` (module docstring) along array axes (z, y, x), unnormalised: the variance
    of the peak's asymmetry ``R(k + e) - R(k - e)`` from the voxel contributions of the
    zero-mean windows ``ap``, ``bp`` (n, wz, wy, wx) at the integer peaks ``idx`` (n, 3)
    (circular indices in [0, w)); ``lags`` the box's half-width (None: :data:`LAGS`)."""
    lags = LAGS if lags is None else int(lags)
    n = len(ap)
    out = np.zeros((n, 3))
    if n == 0:
        return out
    keys, inverse = np.unique(np.asarray(idx, dtype=np.int64), axis=0, return_inverse=True)
    for u, k in enumerate(keys):
        sel = np.flatnonzero(inverse.ravel() == u)
        a = ap[sel]
        b = bp[sel]
        if k.any():  # b_k(x) = b(x + k), circularly
            b = np.roll(b, tuple(-int(v) for v in k), axis=(1, 2, 3))
        for e in range(3):
            dc = a * np.roll(b, -1, axis=e + 1)
            dc -= np.roll(a, -1, axis=e + 1) * b
            dc -= dc.mean(axis=(1, 2, 3), keepdims=True)
            near = _box(dc, lags) if lags > 0 else dc
            out[sel, e] = np.einsum("nijk,nijk->n", dc, near, dtype=np.float64)
    return np.maximum(out, 0.0)


def sigma_from_statistics(
    r0: np.ndarray, rm: np.ndarray, rp: np.ndarray, s2: np.ndarray
) -> np.ndarray:
    """The 1-sigma uncertainty (voxels) of the 3-point peak fit, elementwise (module docstring):
    ``r0`` the peak, ``rm``/``rp`` its neighbours at -1/+1, ``s2`` the variance of their
    difference, all on R's scale. NaN where the peak is not a peak (R0 not above its
    neighbours' mean)."""
    r0, rm, rp, s2 = (np.asarray(v, dtype=np.float64) for v in (r0, rm, rp, s2))
    s = np.sqrt(np.maximum(s2, 0.0))
    cpm = 0.5 * (rm + rp)
    c1, c2 = cpm + 0.5 * s, cpm - 0.5 * s
    pos = (r0 > 0) & (c2 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        l0, l1, l2 = (np.log(np.where(pos, v, 1.0)) for v in (r0, c1, c2))
        den = 4.0 * l0 - 2.0 * l1 - 2.0 * l2
        gauss = (l1 - l2) / den
        parab = s / (4.0 * (r0 - cpm))
    out = np.where(pos & (den > 0), gauss, np.where(r0 > cpm, parab, np.nan))
    return np.where(np.isfinite(out) & (out >= 0), out, np.nan)


def repeat_gain(
    window_mean: list[np.ndarray], correlation: list[np.ndarray], passes: int,
    predictor_filter: list[np.ndarray] | None = None,
) -> np.ndarray:
    """(gz, gy, gx) the factor ``K`` by which ``passes`` corrector passes with one window
    multiply the variance of a single pass's random error (module docstring, "Through the
    passes"): ``diag(M R M^T)`` with ``M = sum_{k < m} (I - B)^k``.

    A pass measures the window's mean residual over its predictor, so its vector is
    ``u + e_prev(c) - mean_W(e_prev) + eps``: the part of the previous error that varies within
    a window stays, and its own error ``eps`` adds to it. On one grid with one window the passes
    re-measure nearly the same ``eps`` (the same windows of the same volumes), so the errors do
    not average out: ``e_m = (I - B) e_{m-1} + eps = M eps``. ``B`` is the window mean of the
    spline predictor (``B_z x B_y x B_x``, the (g, g) matrices ``window_mean[a]`` per array axis),
    so ``M`` is the polynomial ``sum_i gamma_i B^i``, ``gamma_i = (-1)^i C(m, i + 1)``, and with
    the correlation of neighbouring windows' errors ``R = R_z x R_y x R_x`` (``correlation[a]``:
    the share of voxels two windows have in common) every term of ``diag(M R M^T)`` is a
    product over the axes. A Nyquist pattern of errors (one vector up, the next down) has
    window mean 0: no pass corrects it, and every pass adds its ``eps`` again."""
    m = int(passes)
    if predictor_filter is not None:
        return _filtered_repeat_gain(window_mean, correlation, m, predictor_filter)
    gamma = [(-1) ** i * comb(m, i + 1) for i in range(m)]
    powers = [[np.linalg.matrix_power(b, i) for i in range(m)] for b in window_mean]
    out = 0.0
    for i in range(m):
        for j in range(m):
            term = np.ones(())
            for ax in range(3):
                bi, bj = powers[ax][i], powers[ax][j]
                d = np.einsum("ik,kl,il->i", bi, correlation[ax], bj)
                term = np.multiply.outer(term, d)
            out = out + gamma[i] * gamma[j] * term
    return np.maximum(out, 1.0)


#: the longest product ((I - B) F)^k that :func:`_filtered_repeat_gain` keeps: with a low-pass F
#: the series has converged to 1e-2 by k = 2 (docs/piv.md)
_FILTERED_TERMS = 5


def _filtered_repeat_gain(window_mean, correlation, m: int, filters) -> np.ndarray:
    """:func:`repeat_gain` with the predictor low-passed by ``F = F_z x F_y x F_x`` (the (g, g)
    matrices ``filters[a]``) before each corrector pass: ``e_m = (I - B) F e_{m-1} + eps``, so
    ``M = sum_{k < m} ((I - B) F)^k``. ``(I - B) F = F - B F`` is a difference of two separable
    matrices, so each power is a sum of separable words in ``F`` and ``B F`` (sign ``(-1)`` per
    ``B F``): 2^k terms, the powers beyond :data:`_FILTERED_TERMS` left out."""
    kmax = min(m - 1, _FILTERED_TERMS)
    letters = [[f, b @ f] for b, f in zip(window_mean, filters, strict=True)]
    terms: list[tuple[float, list[np.ndarray]]] = []
    level = [(1.0, [np.eye(len(f)) for f in filters])]
    for k in range(kmax + 1):
        terms.extend(level)
        if k == kmax:
            break
        level = [(sign * (-1.0 if j else 1.0), [letters[ax][j] @ p for ax, p in enumerate(mats)])
                 for sign, mats in level for j in (0, 1)]  # fmt: skip
    out = 0.0
    for si, pi in terms:
        for sj, pj in terms:
            term = np.ones(())
            for ax in range(3):
                d = np.einsum("ik,kl,il->i", pi[ax], correlation[ax], pj[ax])
                term = np.multiply.outer(term, d)
            out = out + si * sj * term
    return np.maximum(out, 1.0)


def filtering_bias(
    disp_zyx: np.ndarray, step_zyx, win_zyx, kappa: float | None = None
) -> np.ndarray:
    """(3, gz, gy, gx) the signed spatial-filtering bias (voxels, array order) of the vectors
    ``disp_zyx`` (3, gz, gy, gx): a W-voxel top-hat window measures ``u + (W^2 / 24) u''``
    along each axis (the second moment of the top-hat, W^2 / 12, over 2), so the bias is
    ``kappa * sum_a (W_a^2 / 24) d2u/dx_a^2`` with ``W_a`` the window ``win_zyx`` and the second
    derivatives central differences of the field itself with the grid step ``step_zyx``
    (voxels). At the first and last vector of an axis the second difference of its neighbour
    (one-sided, first order); 0 along an axis of fewer than 3 vectors, and where a difference
    meets a NaN. ``kappa`` None: :data:`FILTER_KAPPA` (1 is the one-pass top-hat)."""
    kappa = FILTER_KAPPA if kappa is None else float(kappa)
    d = np.asarray(disp_zyx, dtype=np.float64)
    out = np.zeros_like(d)
    for ax in range(3):
        n = d.shape[ax + 1]
        if n < 3:
            continue
        f = np.moveaxis(d, ax + 1, 1)
        dd = np.empty_like(f)
        dd[:, 1:-1] = f[:, 2:] - 2.0 * f[:, 1:-1] + f[:, :-2]
        dd[:, 0], dd[:, -1] = dd[:, 1], dd[:, -2]
        dd = np.nan_to_num(dd, nan=0.0) * (win_zyx[ax] ** 2 / (24.0 * float(step_zyx[ax]) ** 2))
        out += np.moveaxis(dd, 1, ax + 1)
    return kappa * out
