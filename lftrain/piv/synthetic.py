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

The displacement fields are the flows of :mod:`lfsim.fields.flows` (:func:`flow_displacement`:
1 mm = 1 voxel, 1 mm/s = 1 voxel per frame); :func:`uniform`, :func:`solid_body_rotation`,
:func:`lamb_oseen` and :func:`abc_flow` give their parameters in voxels.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lfsim.camera.grids import VoxelGrid
from lfsim.data.noise import gaussian_noise
from lfsim.fields.flows import ABC, CylinderWake, Flow, LambOseen, SolidBodyRotation, Uniform
from lftrain.data.targets import voxelize

__all__ = [
    "SyntheticPair",
    "synthetic_pair",
    "flow_displacement",
    "uniform",
    "solid_body_rotation",
    "lamb_oseen",
    "abc_flow",
    "cylinder_wake",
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
    noise_mu: float = 0.0,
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
        noise_mu: Gaussian noise N(mu, mu^2) added to every voxel of both frames (each
            normalised to max 1) and clipped to [0, 1], as the paper's image noise
            (:func:`lfsim.data.noise.gaussian_noise`; the streams seeded by ``seed``, one per
            frame); 0: none.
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
    if noise_mu > 0:
        streams = np.random.SeedSequence([int(seed), 0x6E6F697365]).spawn(2)  # "noise"
        a, b = (gaussian_noise(v, noise_mu, np.random.default_rng(st))
                for v, st in zip((a, b), streams, strict=True))  # fmt: skip
    return SyntheticPair(a, b, count)


# ---- displacement fields: the flows of lfsim.fields.flows in voxel units ---------------------


def flow_displacement(flow: Flow, dt_s: float = 1.0, voxel_mm: float = 1.0) -> Displacement:
    """The displacement of a frame in the steady ``flow`` (:mod:`lfsim.fields.flows`), in voxels:
    ``d(p) = u(p voxel_mm) dt_s / voxel_mm`` at the mid-points ``p`` (voxels, the flow's origin
    at voxel (0, 0, 0)). With the defaults 1 mm is 1 voxel and 1 mm/s is 1 voxel per frame: the
    flow's parameters are then in voxels and voxels per frame."""
    scale = float(dt_s) / float(voxel_mm)

    def d(p: np.ndarray) -> np.ndarray:
        return flow.velocity(np.asarray(p, dtype=np.float64) * voxel_mm) * scale

    return d


def _centre(centre_xyz) -> dict[str, float]:
    return dict(zip(("x0_mm", "y0_mm", "z0_mm"), (float(v) for v in centre_xyz), strict=True))


def uniform(shift_xyz) -> Displacement:
    """The same displacement ``shift_xyz`` (voxels) everywhere (:class:`Uniform`)."""
    u, v, w = (float(s) for s in shift_xyz)
    return flow_displacement(Uniform(u_mm_s=u, v_mm_s=v, w_mm_s=w))


def solid_body_rotation(centre_xyz, omega_xyz) -> Displacement:
    """``d = omega x (p - centre)``: rotation about ``centre`` with the angular displacement
    vector ``omega`` (radians per frame; a displacement, not a velocity): the sum of the
    :class:`SolidBodyRotation` about x, y and z by its three components."""
    parts = [
        flow_displacement(SolidBodyRotation(omega_rad_s=float(w), axis=axis, **_centre(centre_xyz)))
        for axis, w in zip("xyz", omega_xyz, strict=True)
    ]

    def d(p: np.ndarray) -> np.ndarray:
        return parts[0](p) + parts[1](p) + parts[2](p)

    return d


#: the Lamb–Oseen profile (1 - exp(-x^2)) / x is largest at x = r / r_c = 1.12091
_LAMB_OSEEN_PEAK = 1.12091


def lamb_oseen(centre_xyz, axis: int, peak_vox: float, core_vox: float) -> Displacement:
    """A Lamb–Oseen vortex (:class:`LambOseen`, r_c = ``core_vox``) about the line through
    ``centre`` along ``axis`` (0 = x, 1 = y, 2 = z): azimuthal displacement
    ``d_theta(r) = G (1 - exp(-r^2 / rc^2)) / r``, G = Γ / 2π set so that its maximum (at
    r = 1.1209 rc) is ``peak_vox``; counter-clockwise about +x and +z, clockwise about +y (the
    sense about the other two axes taken in ascending order, (x, z) for y)."""
    rc = float(core_vox)
    x = _LAMB_OSEEN_PEAK
    gamma = 2 * math.pi * peak_vox * x * rc / (1 - math.exp(-(x**2)))
    sense = -1.0 if axis == 1 else 1.0  # LambOseen turns counter-clockwise about every axis
    flow = LambOseen(gamma_mm2_s=sense * gamma, rc_mm=rc, axis="xyz"[axis], **_centre(centre_xyz))
    return flow_displacement(flow)


def abc_flow(wavelength_vox: float, amplitude_vox: float, abc=(1.0, 1.0, 1.0)) -> Displacement:
    """The Arnold–Beltrami–Childress field (:class:`ABC`, divergence-free) of wavelength
    ``wavelength_vox``: ``d = amp (A sin kz + C cos ky, B sin kx + A cos kz, C sin ky + B cos kx)``,
    k = 2 pi / L. Each component varies along the two other axes only."""
    a, b, c = (amplitude_vox * float(v) for v in abc)
    return flow_displacement(ABC(a_mm_s=a, b_mm_s=b, c_mm_s=c, wavelength_mm=float(wavelength_vox)))


def cylinder_wake(
    centre_xyz, diameter_vox: float, stream_vox: float, axis: str = "z", stream: str = "y"
) -> Displacement:
    """The wake of a cylinder (:class:`CylinderWake`: potential flow plus Oseen's wake, the
    default drag and wake Reynolds number) of ``diameter_vox`` about the line through
    ``centre`` along ``axis``, free stream ``stream_vox`` voxels per frame along ``stream``;
    0 inside the cylinder."""
    flow = CylinderWake(d_mm=float(diameter_vox), u_mm_s=float(stream_vox), axis=axis,
                        stream=stream, **_centre(centre_xyz))  # fmt: skip
    return flow_displacement(flow)
