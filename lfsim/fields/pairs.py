"""The particles of an image pair: frame A a random field, frame B the same fluid dt later.

:func:`pair_particles` makes both tables of one pair (docs/flows.md, "Image pairs"):

1. Frame A is :func:`lfsim.fields.particles.generate_particles` (uniform in the volume V, the usual
   count for C), less the particles inside a solid body of the flow (the cylinder).
2. The seeding region E is V enlarged on every side by g = 1.25 · U · dt + 2 voxels, U the
   largest speed on a 33³ grid over E (found by iterating until E holds its own U: no fluid
   from outside E can reach V within dt). E \\ V is seeded with the same density as A: as many
   uniform points in E as the density of A gives for E's volume, those inside V dropped (A
   fills V), so the shell's count is binomial about its expectation.
3. All of A and the shell are advected over dt (:func:`lfsim.fields.flows.advect`, position error
   ≤ :data:`TOL_VOXEL` voxel); frame B keeps those inside V and outside solids. Particles that
   leave are gone, new ones come in; in a divergence-free flow the density of B is that of A.

B's rows: A's survivors in A's order, then the particles that came in. Diameters travel with the
particles; the intensity is recomputed for the new depth (illumination, solid angle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lfsim.camera.config import Config
from lfsim.fields.flows import Flow, advect, max_speed
from lfsim.fields.particles import (
    DIAMETER,
    X,
    Z,
    diameters,
    generate_particles,
    intensity,
    particle_count,
)

__all__ = [
    "TOL_VOXEL",
    "MARGIN_VOXELS",
    "MAX_SEEDING_RATIO",
    "PairInfo",
    "pair_particles",
    "seeding_growth",
    "check_pair_settings",
    "PairSettingsError",
]

#: the position error the advection allows, in voxels (1e-4 voxel = 10 nm at 0.1 mm voxels:
#: far below the particle table's float32 rounding at paper scale and any PIV resolution)
TOL_VOXEL = 1e-4
#: the seeding region's margin beyond 1.25 U dt, in voxels
MARGIN_VOXELS = 2.0
#: the safety factor on the largest speed found on the grid (its spacing can miss a peak)
SPEED_FACTOR = 1.25
#: the largest seeding region, in volumes (27: grown by a whole volume size on every side of a
#: cube); beyond it dt is far too long for PIV, and the shell's particles would fill the memory
MAX_SEEDING_RATIO = 27.0


@dataclass(frozen=True)
class PairInfo:
    """What :func:`pair_particles` did: the seeding region's growth g (mm) and the largest
    speed U (mm/s) it was sized for, how many particles left the volume and came in, the
    advection's most steps of one particle."""

    growth_mm: float
    max_speed_mm_s: float
    left: int
    entered: int
    steps: int


def _inside(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    return np.all(np.abs(points) <= half, axis=1)


def seeding_growth(
    flow: Flow, half_mm: np.ndarray, dt_s: float, voxel_mm: float
) -> tuple[float, float]:
    """(g, U): the growth of the seeding region on every side (mm) and the largest speed on a
    33³ grid over the grown region (mm/s), with g = 1.25 U dt + 2 voxels, iterated until the
    region holds its own U (at most 8 rounds)."""
    margin = MARGIN_VOXELS * voxel_mm
    u = max_speed(flow, -half_mm, half_mm)
    g = SPEED_FACTOR * u * dt_s + margin
    for _ in range(8):
        u_e = max_speed(flow, -half_mm - g, half_mm + g)
        if u_e * dt_s <= g - margin:
            return g, max(u, u_e)
        u = max(u, u_e)
        g = SPEED_FACTOR * u * dt_s + margin
    return g, u


class PairSettingsError(ValueError):
    """A flow and dt that cannot make pairs on this camera; ``what`` is "flow" or "dt"."""

    def __init__(self, what: str, message: str):
        self.what = what
        super().__init__(message)


def _check(cfg: Config, flow: Flow, dt_s: float) -> tuple[float, float]:
    """(g, U) of :func:`seeding_growth`; :class:`PairSettingsError` when the pair cannot be
    made."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise PairSettingsError("dt", f"must be finite and > 0 s (got {dt_s})")
    voxel = cfg.volume.voxel_um * 1e-3
    size = np.array(cfg.volume.size_mm, dtype=np.float64)
    half = 0.5 * size
    axes = [np.linspace(-h, h, 17) for h in half]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if flow.solid(grid).all():
        raise PairSettingsError(
            "flow",
            f"the flow's solid body fills the whole {size[0]:g} x {size[1]:g} x {size[2]:g} mm "
            "volume: no particle could be seeded (a smaller body, or move it)",
        )
    g, u = seeding_growth(flow, half, dt_s, voxel)
    ratio = float(np.prod(size + 2 * g) / np.prod(size))
    if not ratio <= MAX_SEEDING_RATIO:
        raise PairSettingsError(
            "dt",
            f"the flow moves particles up to {u * dt_s:.4g} mm "
            f"({u * dt_s / voxel:.4g} voxels) in dt, so the seeding region would be "
            f"{ratio:.3g} times the volume (at most {MAX_SEEDING_RATIO:g}); PIV wants a few "
            "voxels per frame: lower dt",
        )
    return g, u


def check_pair_settings(cfg: Config, flow: Flow, dt_s: float) -> None:
    """Raise :class:`PairSettingsError` (a ValueError naming dt or the flow) when pairs of this
    flow and dt cannot be made on this camera: a solid body that fills the volume, or a dt so long that the
    seeding region would exceed :data:`MAX_SEEDING_RATIO` volumes. ``lfsim render`` calls it
    before writing anything."""
    _check(cfg, flow, dt_s)


def pair_particles(
    cfg: Config,
    flow: Flow,
    dt_s: float,
    concentration_ppm: float,
    seed_a: int | np.random.SeedSequence,
    seed_in: int | np.random.SeedSequence,
) -> tuple[np.ndarray, np.ndarray, PairInfo]:
    """The particle tables (P, 5) float64 of frames A and B of one pair (module docstring).

    Args:
        cfg: the config (volume, voxel, particle model).
        flow: a :class:`lfsim.fields.flows.Flow`.
        dt_s: time between the frames (s, > 0).
        concentration_ppm: seeding concentration C of frame A.
        seed_a: seeds frame A's field (as :func:`generate_particles`).
        seed_in: seeds the particles of the shell around the volume.

    Raises :class:`PairSettingsError` as :func:`check_pair_settings`.
    """
    g, u = _check(cfg, flow, dt_s)
    voxel = cfg.volume.voxel_um * 1e-3
    size = np.array(cfg.volume.size_mm, dtype=np.float64)
    half = 0.5 * size
    a = generate_particles(cfg, concentration_ppm, seed_a)
    a = a[~flow.solid(a[:, :3])] if len(a) else a
    lo, hi = -half - g, half + g
    density = particle_count(cfg, concentration_ppm) / float(np.prod(size))
    rng = np.random.default_rng(seed_in)
    m = int(round(density * float(np.prod(hi - lo))))
    pos = lo + rng.random((m, 3)) * (hi - lo)
    d = diameters(cfg, m, rng)
    keep = ~_inside(pos, half)
    pos, d = pos[keep], d[keep]
    keep = ~flow.solid(pos) if len(pos) else np.zeros(0, bool)
    pos, d = pos[keep], d[keep]
    start = np.concatenate([a[:, X : Z + 1], pos])
    diam = np.concatenate([a[:, DIAMETER], d])
    tol = TOL_VOXEL * voxel
    moved, stats = advect(flow.velocity, start, dt_s, tol, stop=flow.solid)
    reach = float(np.max(np.linalg.norm(moved - start, axis=1))) if len(start) else 0.0
    if reach > g:
        raise RuntimeError(
            f"a particle moved {reach:.4g} mm in dt, more than the seeding region's growth "
            f"{g:.4g} mm (the grid missed a speed peak): lower dt"
        )
    ok = _inside(moved, half)
    if len(moved):
        ok &= ~flow.solid(moved)
    b_pos = moved[ok]
    b = np.column_stack([b_pos, diam[ok], intensity(cfg, diam[ok], b_pos[:, 2])])
    n_a = len(a)
    info = PairInfo(
        growth_mm=g,
        max_speed_mm_s=u,
        left=int(n_a - np.count_nonzero(ok[:n_a])),
        entered=int(np.count_nonzero(ok[n_a:])),
        steps=int(stats["steps"]),
    )
    return a, b.reshape(-1, 5), info
