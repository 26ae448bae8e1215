"""Reconstruction metrics exactly as the paper defines them (§3.5), plus the readings that keep its
Ghost rate from being misread.

* Q (Eq. 5): sum t r / sqrt(sum t^2 sum r^2) over all voxels.
* Detection (paper: "an adaptive intensity threshold ... connected-component labeling ...
  regional maxima"): the volume is binarised at Otsu's threshold of its non-zero voxels (adaptive:
  it separates particle voxels from the background a reconstruction leaves; the paper does not
  say which rule it used), 26-connected components are labelled, and every regional maximum
  inside a component (a voxel >= its 26 neighbours; a plateau of equal maxima counts once, at its
  centroid) is a detected particle.
* A valid detection (VD) lies within one voxel of chessboard distance of a true particle's voxel;
  true particles and detections are matched one to one, nearest first.
* Recall (Eq. 10) = #VD / T_p.  Ghost rate (Eq. 11) = T_d / T_p, T_d = all detected particles
  (so 1.0 is ideal, not 0).  Also precision = #VD / T_d and ghosts per true particle
  = (T_d - #VD) / T_p.
* Elongation: for every connected component that holds a detected particle, its extent along z
  (voxels spanned x voxel size, mm) and that extent over its lateral extent (the larger of x, y).

Volumes are arrays [iz, iy, ix] on the voxel grid of :mod:`lftrain.data.targets`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

_STRUCT = np.ones((3, 3, 3), dtype=bool)  # 26-connectivity


def quality(rec: np.ndarray, true: np.ndarray) -> float:
    """Q of paper Eq. 5 (1 for two empty volumes, 0 when exactly one is empty)."""
    r = np.asarray(rec, dtype=np.float64).ravel()
    t = np.asarray(true, dtype=np.float64).ravel()
    den = np.sqrt((r * r).sum() * (t * t).sum())
    if den == 0:
        return 1.0 if not r.any() and not t.any() else 0.0
    return float((r * t).sum() / den)


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of ``values`` (maximises the between-class variance)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0 or v.min() == v.max():
        return float(v.min()) if v.size else 0.0
    hist, edges = np.histogram(v, bins=bins)
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(edges[1:][int(np.argmax(between[:-1]))])


def detect(
    volume: np.ndarray, threshold: float | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Detected particles of a volume: ((N, 3) voxel coordinates iz, iy, ix (float: plateau
    centroids), labels of the connected components, number of components)."""
    from scipy import ndimage  # heavy: scipy

    vol = np.asarray(volume, dtype=np.float64)
    nonzero = vol[vol > 0]
    if nonzero.size == 0:
        return np.zeros((0, 3)), np.zeros(vol.shape, dtype=np.int32), 0
    thr = otsu_threshold(nonzero) if threshold is None else float(threshold)
    binary = vol > thr
    if not binary.any():  # a single intensity level: everything non-zero is foreground
        binary = vol > 0
    labels, n = ndimage.label(binary, structure=_STRUCT)
    peak = binary & (
        vol >= ndimage.maximum_filter(vol, footprint=_STRUCT, mode="constant", cval=-np.inf)
    )
    plabels, npk = ndimage.label(peak, structure=_STRUCT)
    if npk == 0:
        return np.zeros((0, 3)), labels, n
    cents = np.array(ndimage.center_of_mass(peak, plabels, range(1, npk + 1)), dtype=np.float64)
    return cents.reshape(-1, 3), labels, n


def true_voxels(particles: np.ndarray, size_mm, voxel_mm: float) -> np.ndarray:
    """Voxel coordinates (iz, iy, ix) of particle table rows (x_mm, y_mm, z_mm, ...)."""
    p = np.asarray(particles, dtype=np.float64).reshape(-1, 5)
    sx, sy, sz = size_mm
    n = np.rint(np.array([sz, sy, sx]) / voxel_mm).astype(int)
    idx = np.floor((p[:, [2, 1, 0]] + np.array([sz, sy, sx]) / 2) / voxel_mm).astype(int)
    return np.clip(idx, 0, n - 1)


def match(detected: np.ndarray, true: np.ndarray, radius: float = 1.0) -> int:
    """Number of valid detections: one-to-one pairs within ``radius`` voxels of chessboard
    distance (rounded detection position), nearest pairs first."""
    if len(detected) == 0 or len(true) == 0:
        return 0
    d = np.rint(np.asarray(detected, dtype=np.float64))
    t = np.asarray(true, dtype=np.float64)
    dist = np.abs(d[:, None, :] - t[None, :, :]).max(axis=2)  # chessboard (L-infinity)
    i, j = np.nonzero(dist <= radius)
    order = np.argsort(dist[i, j], kind="stable")
    used_d, used_t = set(), set()
    for k in order:
        a, b = int(i[k]), int(j[k])
        if a not in used_d and b not in used_t:
            used_d.add(a)
            used_t.add(b)
    return len(used_d)


@dataclass
class Scores:
    q: float
    recall: float  # Eq. 10
    ghost_rate: float  # Eq. 11: T_d / T_p (1.0 is ideal)
    precision: float  # #VD / T_d
    ghosts_per_true: float  # (T_d - #VD) / T_p
    detected: int  # T_d
    true: int  # T_p
    valid: int  # #VD
    elongation_z_mm: float  # mean z extent of the components holding a detection
    elongation_ratio: float  # mean z extent / lateral extent

    def to_dict(self) -> dict:
        return asdict(self)


def score(
    rec: np.ndarray,
    true_volume: np.ndarray,
    particles: np.ndarray,
    size_mm,
    voxel_mm: float,
    threshold: float | None = None,
    detection: tuple[np.ndarray, np.ndarray, int] | None = None,
) -> Scores:
    """All metrics of a reconstruction against its ground truth (volume and particle table).
    ``detection``: :func:`detect`'s result for ``rec`` when the caller has it already."""
    from scipy import ndimage  # heavy: scipy

    det, labels, n = detection if detection is not None else detect(rec, threshold)
    tv = true_voxels(particles, size_mm, voxel_mm)
    vd = match(det, tv)
    tp, td = len(tv), len(det)
    ez, er = [], []
    if n and td:
        slices = ndimage.find_objects(labels)
        held = {int(labels[tuple(np.rint(p).astype(int))]) for p in det}
        for lab in held:
            if lab <= 0 or slices[lab - 1] is None:
                continue
            sz, sy, sx = (s.stop - s.start for s in slices[lab - 1])
            ez.append(sz * voxel_mm)
            er.append(sz / max(sy, sx))
    return Scores(
        q=quality(rec, true_volume),
        recall=vd / tp if tp else float("nan"),
        ghost_rate=td / tp if tp else float("nan"),
        precision=vd / td if td else float("nan"),
        ghosts_per_true=(td - vd) / tp if tp else float("nan"),
        detected=td,
        true=tp,
        valid=vd,
        elongation_z_mm=float(np.mean(ez)) if ez else float("nan"),
        elongation_ratio=float(np.mean(er)) if er else float("nan"),
    )
