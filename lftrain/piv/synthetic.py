"""Synthetic volume pairs of known displacement, for testing and validating the correlator
(docs/piv.md, "Validation"; OpenPIV keeps such a generator beside its code).

Particles are Gaussian blobs of standard deviation ``sigma_vox`` integrated over voxels
(:func:`lftrain.data.targets.voxelize`, ``spread="gaussian"``). The displacement is defined at the
particle's **mid-point** ``m``: frame A holds the particle at ``m - d(m)/2``, frame B at
``m + d(m)/2``, so that the true displacement of a window is ``d`` at its centre (the
correlator's symmetric deformation measures exactly that, to the window average). Mid-points
are uniform in a box larger than the volume by the largest displacement and the blobs' reach,
so particles leave and enter through the faces and the density stays uniform.

Positions and displacements are in voxel units here, ``(x, y, z)``, with voxel ``(ix, iy, iz)``
centred at ``(ix, iy, iz)`` (the array index); volumes are ``[iz, iy, ix]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SyntheticPair",
    "synthetic_pair",
    "uniform",
    "solid_body_rotation",
    "lamb_oseen",
    "abc_flow",
]

#: displacement function: (P, 3) positions (x, y, z) in voxels -> (P, 3) displacements (voxels)
Displacement = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class SyntheticPair:
    a: np.ndarray  # (nz, ny, nx) float32, frame A (max 1)
    b: np.ndarray  # (nz, ny, nx) float32, frame B
    particles: int  # particles seeded (mid-points in the padded box)


def _voxelize(pos_xyz: np.ndarray, shape_zyx, sigma_vox: float, pad: int) -> np.ndarray:
    """Blobs at ``pos_xyz`` (voxel units) on the grid ``shape_zyx``, through lftrain.data.targets on
    a grid ``pad`` voxels larger on every side (so blobs near a face are not folded onto the
    face voxel), cropped back; normalised to max 1 (a common scale for A and B is not needed:
    the correlation is normalised)."""
    from lfsim.camera.grids import VoxelGrid
    from lftrain.data.targets import voxelize

    nz, ny, nx = shape_zyx
    size = (nx + 2 * pad, ny + 2 * pad, nz + 2 * pad)
    grid = VoxelGrid(tuple(float(s) for s in size), 1.0)  # 1 "mm" voxels: mm = voxel units
    # voxel index i of the padded grid is centred at -size/2 + i + 1/2 (mm): index i - pad here
    mm = pos_xyz + pad + 0.5 - 0.5 * np.asarray(size, dtype=np.float64)
    table = np.zeros((len(mm), 5))
    table[:, :3] = mm
    table[:, 4] = 1.0
    vol = voxelize(table, grid, spread="gaussian", sigma_vox=sigma_vox).volume
    return np.ascontiguousarray(vol[pad : pad + nz, pad : pad + ny, pad : pad + nx])


def synthetic_pair(
    shape_zyx: tuple[int, int, int],
    displacement: Displacement,
    *,
    sigma_vox: float = 1.0,
    per_window: float = 10.0,
    window_voxels: int = 16**3,
    max_disp_vox: float | None = None,
    seed: int = 0,
) -> SyntheticPair:
    """A volume pair of Gaussian particles moved by ``displacement`` (module docstring).

    Args:
        shape_zyx: (nz, ny, nx) voxels.
        displacement: (P, 3) mid-point positions (x, y, z, voxels) -> (P, 3) displacements.
        sigma_vox: the blobs' standard deviation, voxels.
        per_window: particles per window of ``window_voxels`` voxels (the density).
        max_disp_vox: the largest |displacement| component (sets the seeding margin); None:
            measured on a coarse sample of the box.
        seed: the random seed (numpy default_rng).
    """
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape_zyx
    reach = int(math.ceil(5 * sigma_vox)) + 1
    if max_disp_vox is None:
        probe = np.stack(
            np.meshgrid(
                *(np.linspace(-reach, n - 1 + reach, 9) for n in (nx, ny, nz)), indexing="ij"
            ),
            axis=-1,
        ).reshape(-1, 3)
        max_disp_vox = float(np.max(np.abs(displacement(probe))))
    margin = 0.5 * max_disp_vox + reach
    lo = np.array([-0.5 - margin] * 3)
    hi = np.array([nx - 0.5, ny - 0.5, nz - 0.5]) + margin
    count = int(rng.poisson(per_window / window_voxels * float(np.prod(hi - lo))))
    mid = lo + (hi - lo) * rng.random((count, 3))
    d = np.asarray(displacement(mid), dtype=np.float64)
    pad = reach + 1
    a = _voxelize(mid - 0.5 * d, shape_zyx, sigma_vox, pad)
    b = _voxelize(mid + 0.5 * d, shape_zyx, sigma_vox, pad)
    return SyntheticPair(a, b, count)


# ---- displacement fields (voxel units; x, y, z) ------------------------------------------------


def uniform(shift_xyz) -> Displacement:
    """The same displacement ``shift_xyz`` (voxels) everywhere."""
    s = np.asarray(shift_xyz, dtype=np.float64)

    def d(p: np.ndarray) -> np.ndarray:
        return np.broadcast_to(s, p.shape).copy()

    return d


def solid_body_rotation(centre_xyz, omega_xyz) -> Displacement:
    """``d = omega x (p - centre)``: rotation about ``centre`` with the angular displacement
    vector ``omega`` (radians per frame; a displacement, not a velocity)."""
    c = np.asarray(centre_xyz, dtype=np.float64)
    w = np.asarray(omega_xyz, dtype=np.float64)

    def d(p: np.ndarray) -> np.ndarray:
        return np.cross(w, p - c)

    return d


def lamb_oseen(centre_xyz, axis: int, peak_vox: float, core_vox: float) -> Displacement:
    """A Lamb–Oseen vortex about the line through ``centre`` along ``axis`` (0 = x, 1 = y,
    2 = z): azimuthal displacement ``d_theta(r) = G (1 - exp(-r^2 / rc^2)) / r`` with G set so
    that its maximum (at r = 1.1209 rc) is ``peak_vox``; counter-clockwise about +axis."""
    c = np.asarray(centre_xyz, dtype=np.float64)
    rc = float(core_vox)
    g = peak_vox / ((1 - math.exp(-(1.12091**2))) / (1.12091 * rc))
    i, j = [k for k in range(3) if k != axis]

    def d(p: np.ndarray) -> np.ndarray:
        q = p - c
        r2 = q[:, i] ** 2 + q[:, j] ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(r2 > 0, g * (1 - np.exp(-r2 / rc**2)) / np.where(r2 > 0, r2, 1.0), 0.0)
        out = np.zeros_like(q)
        out[:, i] = -f * q[:, j]
        out[:, j] = f * q[:, i]
        return out

    return d


def abc_flow(wavelength_vox: float, amplitude_vox: float, abc=(1.0, 1.0, 1.0)) -> Displacement:
    """The Arnold–Beltrami–Childress field (divergence-free) of wavelength ``wavelength_vox``:
    ``d = amp (A sin kz + C cos ky, B sin kx + A cos kz, C sin ky + B cos kx)``, k = 2 pi / L.
    Each component varies along the two other axes only."""
    k = 2 * math.pi / float(wavelength_vox)
    A, B, C = (float(v) for v in abc)

    def d(p: np.ndarray) -> np.ndarray:
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        return amplitude_vox * np.stack(
            [
                A * np.sin(k * z) + C * np.cos(k * y),
                B * np.sin(k * x) + A * np.cos(k * z),
                C * np.sin(k * y) + B * np.cos(k * x),
            ],
            axis=1,
        )

    return d
