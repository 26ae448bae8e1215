"""Particle positions from a reconstructed volume, matched to the true particles (issue 11;
velocimetry needs where the particles are, not only how many were found).

Coordinates are **continuous voxel indices** ``(iz, iy, ix)``: the centre of voxel i is at i,
its faces at i -/+ 1/2 (the voxel grid of :mod:`lftrain.data.targets`, docs/conventions.md). A true
particle at (x, y, z) mm sits at ``i = (x + size_x / 2) / h - 1/2`` per axis.

* **Detection**: the regional maxima of :func:`lftrain.evaluate.metrics.detect` (Otsu threshold,
  26-connected components, plateaus counted once).
* **Sub-voxel localisation** (:func:`localize`), two methods:

  - ``"gauss3"``: per axis, the 3-point Gaussian fit through the peak voxel and its two
    neighbours, ``d = (ln a - ln c) / (2 (ln a - 2 ln b + ln c))`` (a, b, c the values at i - 1,
    i, i + 1). Guarded: when a neighbour is not positive, or the logarithms give no maximum, the
    parabolic fit ``d = (a - c) / (2 (a - 2 b + c))`` is used; at a face of the grid, or when that
    too fails, no shift. ``|d|`` is clipped to 1/2 (the peak voxel holds the maximum).
  - ``"centroid"``: the intensity-weighted centroid of the peak's 3 x 3 x 3 neighbourhood,
    restricted to the peak's connected component (so a neighbouring particle's component does
    not pull it).

* **Matching** (:func:`match`): detections and true particles are paired one to one by optimal
  assignment (``scipy.optimize.linear_sum_assignment``) within a radius in voxels (Euclidean):
  the number of pairs is maximal and, among maximal pairings, the summed distance is minimal.
  Pairs can only join points closer than the radius, so the problem splits into the connected
  components of that neighbour graph, each solved alone (a field of 20,000 particles never needs
  a 20,000^2 matrix).
* **Errors** (:func:`position_errors`): bias (mean signed error) and RMS of the matched pairs,
  lateral (x and y pooled) and axial (z), in voxels and um; recall and precision at each radius;
  and the same against depth z in bins.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

__all__ = [
    "Method",
    "METHODS",
    "true_positions",
    "localize",
    "match",
    "SampleMatch",
    "match_sample",
    "PositionErrors",
    "position_errors",
]

Method = Literal["gauss3", "centroid"]
METHODS: tuple[str, ...] = ("gauss3", "centroid")


def true_positions(particles: np.ndarray, size_mm, voxel_mm: float) -> np.ndarray:
    """(P, 3) continuous voxel coordinates (iz, iy, ix) of particle-table rows (x, y, z mm, ...)."""
    p = np.asarray(particles, dtype=np.float64).reshape(-1, 5)
    sx, sy, sz = (float(s) for s in size_mm)
    half = np.array([sz, sy, sx]) / 2.0
    return (p[:, [2, 1, 0]] + half) / float(voxel_mm) - 0.5


def _axis_offset(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Sub-voxel offsets of peaks with values a, b, c at i - 1, i, i + 1 (module docstring)."""
    d = np.zeros_like(b)
    pos = (a > 0) & (b > 0) & (c > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        la, lb, lc = (np.log(np.where(pos, v, 1.0)) for v in (a, b, c))
        den_g = la - 2.0 * lb + lc
        ok_g = pos & (den_g < 0)
        d = np.where(ok_g, (la - lc) / (2.0 * np.where(ok_g, den_g, -1.0)), d)
        den_p = a - 2.0 * b + c
        ok_p = ~ok_g & (den_p < 0)
        d = np.where(ok_p, (a - c) / (2.0 * np.where(ok_p, den_p, -1.0)), d)
    d = np.where(np.isfinite(d), d, 0.0)
    return np.clip(d, -0.5, 0.5)


def localize(
    volume: np.ndarray,
    peaks: np.ndarray,
    method: Method = "gauss3",
    labels: np.ndarray | None = None,
) -> np.ndarray:
    """Sub-voxel positions of detected peaks.

    Args:
        volume: (nz, ny, nx) reconstruction.
        peaks: (N, 3) peak voxel coordinates (iz, iy, ix), as :func:`lftrain.evaluate.metrics.detect`
            gives them (a plateau's centroid may be fractional: it is rounded first).
        method: ``"gauss3"`` or ``"centroid"`` (module docstring).
        labels: the connected components of :func:`lftrain.evaluate.metrics.detect` (``"centroid"``
            only; without them the whole 3 x 3 x 3 neighbourhood is used).

    Returns:
        (N, 3) float64 continuous voxel coordinates (iz, iy, ix).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)} (got {method!r})")
    vol = np.asarray(volume, dtype=np.float64)
    pk = np.asarray(peaks, dtype=np.float64).reshape(-1, 3)
    if pk.shape[0] == 0:
        return np.zeros((0, 3))
    shape = np.array(vol.shape)
    idx = np.clip(np.rint(pk).astype(np.int64), 0, shape - 1)
    out = idx.astype(np.float64)
    if method == "gauss3":
        for ax in range(3):
            inner = (idx[:, ax] > 0) & (idx[:, ax] < shape[ax] - 1)
            lo, hi = idx.copy(), idx.copy()
            lo[:, ax] = np.maximum(idx[:, ax] - 1, 0)
            hi[:, ax] = np.minimum(idx[:, ax] + 1, shape[ax] - 1)
            a, b, c = vol[tuple(lo.T)], vol[tuple(idx.T)], vol[tuple(hi.T)]
            out[:, ax] += np.where(inner, _axis_offset(a, b, c), 0.0)
        return out
    offsets = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(-1, 3)
    nb = idx[:, None, :] + offsets[None, :, :]  # (N, 27, 3)
    inside = np.all((nb >= 0) & (nb < shape), axis=2)
    nbc = np.clip(nb, 0, shape - 1)
    w = np.where(inside, vol[tuple(np.moveaxis(nbc, 2, 0))], 0.0)
    if labels is not None:
        own = labels[tuple(idx.T)]
        w = np.where(labels[tuple(np.moveaxis(nbc, 2, 0))] == own[:, None], w, 0.0)
    w = np.clip(w, 0.0, None)
    tot = w.sum(1)
    cen = (w[:, :, None] * nb).sum(1) / np.where(tot > 0, tot, 1.0)[:, None]
    return np.where(tot[:, None] > 0, cen, out)


def match(detected: np.ndarray, true: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one optimal assignment of detections to true particles within ``radius`` voxels.

    Args:
        detected: (N, 3) positions (voxels). true: (P, 3) positions (voxels).
        radius: the largest Euclidean distance of a pair (voxels), > 0.

    Returns:
        (pairs, distances): (K, 2) int64 indices (detection, true particle), sorted by the true
        particle's index, and their (K,) distances. K is the largest number of disjoint pairs
        within the radius; among such pairings the summed distance is the smallest.
    """
    # heavy: scipy
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if not radius > 0 or not np.isfinite(radius):
        raise ValueError(f"radius must be > 0 voxels (got {radius})")
    d = np.asarray(detected, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(true, dtype=np.float64).reshape(-1, 3)
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    if len(d) == 0 or len(t) == 0:
        return empty
    near = cKDTree(d).sparse_distance_matrix(cKDTree(t), radius, output_type="coo_matrix")
    if near.nnz == 0:
        return empty
    n_d = len(d)
    # the bipartite neighbour graph: detections 0..N-1, true particles N..N+P-1
    rows = np.concatenate([near.row, near.col + n_d])
    cols = np.concatenate([near.col + n_d, near.row])
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n_d + len(t),) * 2)
    _, comp = connected_components(graph, directed=False)
    pair_comp = comp[near.row]
    order = np.argsort(pair_comp, kind="stable")
    bounds = np.flatnonzero(np.diff(pair_comp[order])) + 1
    out_d, out_t = [], []
    for sel in np.split(order, bounds):
        di, dj = np.unique(near.row[sel]), np.unique(near.col[sel])
        if len(di) == 1 or len(dj) == 1:  # a star: the nearest one is optimal
            k = sel[np.argmin(near.data[sel])]
            out_d.append(near.row[k])
            out_t.append(near.col[k])
            continue
        # cost: the distance for a pair within the radius; infeasible pairs cost more than any
        # pairing of feasible ones, so the number of pairs is maximised first
        big = 1.0 + radius * (len(di) + len(dj))
        cost = np.full((len(di), len(dj)), big)
        cost[np.searchsorted(di, near.row[sel]), np.searchsorted(dj, near.col[sel])] = near.data[sel]
        r, c = linear_sum_assignment(cost)
        keep = cost[r, c] < big
        out_d.extend(di[r[keep]])
        out_t.extend(dj[c[keep]])
    pairs = np.stack([np.asarray(out_d, dtype=np.int64), np.asarray(out_t, dtype=np.int64)], 1)
    pairs = pairs[np.argsort(pairs[:, 1], kind="stable")]
    dist = np.linalg.norm(d[pairs[:, 0]] - t[pairs[:, 1]], axis=1)
    return pairs, dist


@dataclass
class SampleMatch:
    """One image's detections matched to its particles at each radius (for pooling).

    ``true_iz`` (P,) and ``detected_iz`` (N,) depth coordinates (voxels); ``true_hit[r]`` (P,)
    and ``detected_hit[r]`` (N,) whether each took part in a pair at radius r; ``errors`` (P, 3)
    detection - truth (iz, iy, ix) of the pairs at the primary (first) radius, NaN elsewhere.
    """

    radii: tuple[float, ...]
    true_iz: np.ndarray
    detected_iz: np.ndarray
    true_hit: dict[float, np.ndarray]
    detected_hit: dict[float, np.ndarray]
    errors: np.ndarray
    #: (P, 2) and (N, 2) lateral coordinates (iy, ix) of the truths and of the detections
    true_yx: np.ndarray | None = None
    detected_yx: np.ndarray | None = None


def match_sample(
    detected: np.ndarray, true: np.ndarray, radii: tuple[float, ...] = (1.0, 2.0)
) -> SampleMatch:
    """Match one image's detections (N, 3) to its true particles (P, 3) at every radius."""
    if not radii:
        raise ValueError("radii must not be empty")
    d = np.asarray(detected, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(true, dtype=np.float64).reshape(-1, 3)
    true_hit, det_hit = {}, {}
    errors = np.full(t.shape, np.nan)
    for k, r in enumerate(radii):
        pairs, _ = match(d, t, r)
        th = np.zeros(len(t), dtype=bool)
        dh = np.zeros(len(d), dtype=bool)
        th[pairs[:, 1]] = True
        dh[pairs[:, 0]] = True
        true_hit[float(r)], det_hit[float(r)] = th, dh
        if k == 0:
            errors[pairs[:, 1]] = d[pairs[:, 0]] - t[pairs[:, 1]]
    return SampleMatch(
        tuple(float(r) for r in radii), t[:, 0], d[:, 0], true_hit, det_hit, errors, t[:, 1:], d[:, 1:]
    )


@dataclass
class PositionErrors:
    """Position errors of matched particles and detection rates, pooled over particles of all
    images (module docstring). Errors are detection - truth; lateral pools x and y; ``*_vox``
    in voxels, ``*_um`` in um. ``by_depth``: per z bin of the grid (``z_mm`` its centre;
    recall by the true particles' depth, precision by the detections'), the same quantities.
    """

    radius_vox: float  # the primary matching radius (the errors' pairs)
    true: int
    detected: int
    matched: int
    recall: dict[str, float]  # radius in voxels (as text) -> recall
    precision: dict[str, float]
    lateral_bias_vox: float
    lateral_rms_vox: float
    axial_bias_vox: float
    axial_rms_vox: float
    lateral_bias_um: float
    lateral_rms_um: float
    axial_bias_um: float
    axial_rms_um: float
    by_depth: list[dict] = field(default_factory=list)
    #: per ring of field radius (``r_lo_mm``, ``r_hi_mm``: the truths' distance from the optical
    #: axis; detections by their own), the same quantities plus ``radial_bias_vox``: the mean of
    #: the lateral error along the outward radius times the sign of the true z, the signature of
    #: perspective (a particle placed under its chief ray is off by -r z / (s_o + z): negative)
    by_radius: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _stats(err: np.ndarray) -> tuple[float, float, float, float]:
    """(lateral bias, lateral rms, axial bias, axial rms) of (K, 3) errors (iz, iy, ix)."""
    err = err[np.all(np.isfinite(err), axis=1)]
    if err.shape[0] == 0:
        return (float("nan"),) * 4
    lat = err[:, 1:].ravel()
    ax = err[:, 0]
    return (
        float(lat.mean()),
        float(np.sqrt((lat**2).mean())),
        float(ax.mean()),
        float(np.sqrt((ax**2).mean())),
    )


def _rates(matches, radii, t_sel, d_sel):
    recall, precision = {}, {}
    for r in radii:
        nt = sum(int(s.sum()) for s in t_sel)
        nd = sum(int(s.sum()) for s in d_sel)
        ht = sum(int(m.true_hit[r][s].sum()) for m, s in zip(matches, t_sel, strict=True))
        hd = sum(int(m.detected_hit[r][s].sum()) for m, s in zip(matches, d_sel, strict=True))
        recall[f"{r:g}"] = ht / nt if nt else float("nan")
        precision[f"{r:g}"] = hd / nd if nd else float("nan")
    return recall, precision


def _errors(matches, radii, t_sel, d_sel, voxel_mm: float) -> dict:
    recall, precision = _rates(matches, radii, t_sel, d_sel)
    err = np.concatenate([m.errors[s] for m, s in zip(matches, t_sel, strict=True)] or [np.zeros((0, 3))])
    lb, lr, ab, ar = _stats(err)
    um = float(voxel_mm) * 1e3
    return {
        "radius_vox": radii[0],
        "true": sum(int(s.sum()) for s in t_sel),
        "detected": sum(int(s.sum()) for s in d_sel),
        "matched": int(np.all(np.isfinite(err), axis=1).sum()),
        "recall": recall,
        "precision": precision,
        "lateral_bias_vox": lb,
        "lateral_rms_vox": lr,
        "axial_bias_vox": ab,
        "axial_rms_vox": ar,
        "lateral_bias_um": lb * um,
        "lateral_rms_um": lr * um,
        "axial_bias_um": ab * um,
        "axial_rms_um": ar * um,
    }


def position_errors(
    matches: list[SampleMatch],
    voxel_mm: float,
    depth_voxels: int,
    depth_bins: int = 0,
    rings_mm: tuple[float, ...] = (),
    lateral_voxels: tuple[int, int] = (0, 0),
) -> PositionErrors:
    """Pool :func:`match_sample` results of many images.

    Args:
        matches: one :class:`SampleMatch` per image (the same radii in all).
        voxel_mm: the voxel size (mm), for the errors in um.
        depth_voxels: voxels along z (the grid's nz), for the depth bins and their centres.
        depth_bins: > 0 adds :attr:`PositionErrors.by_depth` with that many equal bins over the
            grid's depth (0 .. nz voxels; ``z_mm`` = bin centre, z = 0 the focal plane).
        rings_mm: ring edges of field radius (mm from the optical axis, e.g. 0, 2, 4, 6, inf):
            adds :attr:`PositionErrors.by_radius`; ``lateral_voxels`` (ny, nx) then places the
            axis at the grid's centre.
    """
    if not matches:
        raise ValueError("no images to pool")
    radii = matches[0].radii
    if any(m.radii != radii for m in matches):
        raise ValueError("every image must be matched at the same radii")
    every_t = [np.ones(m.true_iz.shape, dtype=bool) for m in matches]
    every_d = [np.ones(m.detected_iz.shape, dtype=bool) for m in matches]
    res = PositionErrors(**_errors(matches, radii, every_t, every_d, voxel_mm))
    if depth_bins > 0:
        edges = np.linspace(-0.5, depth_voxels - 0.5, depth_bins + 1)
        for k in range(depth_bins):
            lo, hi = edges[k], edges[k + 1]
            last = k == depth_bins - 1

            def inbin(z, lo=lo, hi=hi, last=last):
                return (z >= lo) & ((z <= hi) if last else (z < hi))

            t_sel = [inbin(m.true_iz) for m in matches]
            d_sel = [inbin(m.detected_iz) for m in matches]
            row = _errors(matches, radii, t_sel, d_sel, voxel_mm)
            centre_vox = 0.5 * (lo + hi)
            row["z_mm"] = (centre_vox + 0.5 - 0.5 * depth_voxels) * float(voxel_mm)
            res.by_depth.append(row)
    if rings_mm:
        res.by_radius = _by_radius(matches, radii, voxel_mm, depth_voxels, lateral_voxels, rings_mm)
    return res


def _by_radius(matches, radii, voxel_mm, depth_voxels, lateral_voxels, rings_mm) -> list[dict]:
    """The rows of :attr:`PositionErrors.by_radius` (rings between consecutive ``rings_mm``)."""
    ny, nx = lateral_voxels
    centre = np.array([(ny - 1) / 2, (nx - 1) / 2])
    h = float(voxel_mm)

    def radius(yx):
        return np.hypot(*((yx - centre) * h).T) if len(yx) else np.zeros(0)

    rows = []
    for lo, hi in zip(rings_mm[:-1], rings_mm[1:], strict=True):
        t_sel = [(radius(m.true_yx) >= lo) & (radius(m.true_yx) < hi) for m in matches]
        d_sel = [(radius(m.detected_yx) >= lo) & (radius(m.detected_yx) < hi) for m in matches]
        row = _errors(matches, radii, t_sel, d_sel, voxel_mm)
        outward = []
        for m, s in zip(matches, t_sel, strict=True):
            e, yx, iz = m.errors[s], m.true_yx[s], m.true_iz[s]
            ok = np.all(np.isfinite(e), axis=1)
            v = yx[ok] - centre
            unit = v / np.maximum(np.hypot(*v.T), 1e-9)[:, None]
            sign = np.sign(iz[ok] - (depth_voxels - 1) / 2)
            outward.append((e[ok, 1:] * unit).sum(1) * sign)
        o = np.concatenate(outward) if outward else np.zeros(0)
        row.update(r_lo_mm=float(lo), r_hi_mm=float(hi),
                   radial_bias_vox=float(o.mean()) if o.size else float("nan"))  # fmt: skip
        rows.append(row)
    return rows
