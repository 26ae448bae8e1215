"""The camera's chief-ray grid: where a translation-invariant network sees a particle (issue 22).

A particle at object-space (x, y, z) (docs/conventions.md: z from the focal plane, positive
away from the camera) sends its chief ray through the main lens's centre; on the MLA that ray
lands at lateral position -(x, y) s_i / (s_o + z), which in object-space units at the focal
plane (|M| = s_i / s_o) is

    (x_c, y_c) = (x, y) * s_o / (s_o + z)                                             (1)

Its defocus blur disc on the MLA is centred on that point (the cone from the main lens's
aperture to the particle's image has the chief ray as its axis), and the sub-images under
every lens record the aperture position. So the light field of a particle is the same pattern,
shifted by (x_c, y_c), wherever it is on the sensor: the camera is translation-invariant in
(x_c, y_c, z), not in (x, y, z). A fully convolutional network that sees only the views
therefore places a particle over (x_c, y_c): off by (x, y) z / (s_o + z) from the world
position, 1.2 voxels at the paper camera's edge (x = 7 mm) and z = +-3.5 mm (DESIGN §7).

The fix used here (the issue's second alternative) keeps the network translation-invariant:
its target is voxelised in the chief-ray grid (the particle table mapped by Eq. (1),
:func:`to_chief_ray`), and its volume is resampled exactly into the world's grid afterwards
(:func:`chief_ray_to_world`): world voxel (x, y, z) reads the chief-ray volume at Eq. (1) of
its centre, per depth slice, a lateral scaling about the optical axis by s_o / (s_o + z)
(0.982 ... 1.018 on the paper camera). Because the network never needs to know where it looks,
it can be trained on windows of the sensor drawn anywhere and applied to the whole sensor.

Functions take ``object_distance_mm`` s_o (:attr:`lfsim.camera.optics.Camera.object_distance`).
"""

from __future__ import annotations

import functools
from typing import Literal

import numpy as np

from lfsim.camera.grids import VoxelGrid

__all__ = ["FRAMES", "TargetFrame", "chief_ray_scale", "to_chief_ray", "chief_ray_to_world"]

TargetFrame = Literal["world", "chief-ray"]
#: the voxel frames a network's target can be in
FRAMES = ("world", "chief-ray")


def chief_ray_scale(z_mm, object_distance_mm: float):
    """s_o / (s_o + z): Eq. (1)'s lateral factor at depth z (mm); array in, array out."""
    return object_distance_mm / (object_distance_mm + np.asarray(z_mm, dtype=np.float64))


def to_chief_ray(particles: np.ndarray, object_distance_mm: float) -> np.ndarray:
    """A particle table (P, >= 3: x, y, z mm first) with x and y mapped by Eq. (1) (a copy)."""
    p = np.array(particles, dtype=np.float64, copy=True).reshape(len(particles), -1)
    s = chief_ray_scale(p[:, 2], object_distance_mm)
    p[:, 0] *= s
    p[:, 1] *= s
    return p


def _keys_cubic(t: np.ndarray) -> np.ndarray:
    """The Keys cubic convolution kernel (a = -0.5): interpolates, reproduces quadratics."""
    t = np.abs(t)
    a = -0.5
    return np.where(
        t <= 1,
        (a + 2) * t**3 - (a + 3) * t**2 + 1,
        np.where(t < 2, a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a, 0.0),
    )


@functools.lru_cache(maxsize=8)
def _axis_taps(
    n: int, first: float, h: float, scales: tuple[float, ...], order: int
) -> tuple[np.ndarray, np.ndarray]:
    """The interpolation taps of an axis of ``n`` voxel centres ``first + i h`` sampled at
    ``centre_i * scale_k``: (index (nz, n, T), weight (nz, n, T) float32), T = 2 (linear) or 4
    (cubic); a tap beyond the grid has weight 0 (reads 0)."""
    centres = first + h * np.arange(n)
    f = (centres[None, :] * np.asarray(scales)[:, None] - first) / h  # fractional sample index
    base = np.floor(f).astype(np.int64)
    offsets = np.arange(0, 2) if order == 1 else np.arange(-1, 3)
    idx = base[:, :, None] + offsets[None, None, :]
    d = f[:, :, None] - idx
    w = np.clip(1.0 - np.abs(d), 0.0, None) if order == 1 else _keys_cubic(d)
    inside = (idx >= 0) & (idx < n)
    return np.clip(idx, 0, n - 1), np.where(inside, w, 0.0).astype(np.float32)


def _resample_axis(v: np.ndarray, taps: tuple[np.ndarray, np.ndarray], axis: int) -> np.ndarray:
    """Apply per-slice taps along ``axis`` (1 = y, 2 = x) of a (nz, ny, nx) volume."""
    idx, w = taps
    nz = v.shape[0]
    k = np.arange(nz)[:, None]
    out = np.zeros_like(v)
    for t in range(idx.shape[2]):
        if axis == 1:
            out += w[:, :, t, None] * v[k, idx[:, :, t], :]
        else:
            out += w[:, None, :, t] * v[k[:, :, None], np.arange(v.shape[1])[None, :, None], idx[:, None, :, t]]
    return out


def chief_ray_to_world(
    volume: np.ndarray,
    grid: VoxelGrid,
    object_distance_mm: float,
    order: Literal[1, 3] = 3,
) -> np.ndarray:
    """A volume in the chief-ray grid resampled into the world's grid (module docstring).

    World voxel centre (x, y, z) takes the chief-ray volume's value at (x s, y s, z), s =
    s_o / (s_o + z), separably per depth slice (along y, then x; the taps of every slice are
    computed once per grid and kept) (``order`` 3: Keys cubic, which keeps a sigma-0.75 voxel blob's
    width; 1: linear, which widens it by up to 0.5 voxel^2 in variance). Negative lobes of the
    cubic kernel are clipped to 0. Costs 4 gathers per axis: 0.09 s at 141^2 x 71 on this 2-core CPU (shared with a training run).

    Args:
        volume: (nz, ny, nx) on ``grid``, the network's output in the chief-ray grid.
        grid: the voxel grid (:class:`lfsim.camera.grids.VoxelGrid`, centred on the axis).
        object_distance_mm: s_o.
    Returns:
        (nz, ny, nx) float32 in the world's grid.
    """
    v = np.asarray(volume, dtype=np.float32)
    if v.shape != grid.shape:
        raise ValueError(f"the volume is {v.shape}, the voxel grid {grid.shape}")
    if order not in (1, 3):
        raise ValueError(f"order must be 1 or 3 (got {order!r})")
    xc, yc, zc = (grid.centres(a) for a in (0, 1, 2))
    scales = tuple(float(x) for x in chief_ray_scale(zc, object_distance_mm))
    tx = _axis_taps(len(xc), float(xc[0]), grid.voxel, scales, order)
    ty = _axis_taps(len(yc), float(yc[0]), grid.voxel, scales, order)
    out = _resample_axis(_resample_axis(v, ty, 1), tx, 2)
    return np.clip(out, 0.0, None, out=out)
