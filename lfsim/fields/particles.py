"""Seeded random tracer-particle fields in the measurement volume.

The particle table is a float64 array of shape (P, 5), one row per particle:

=====  ===============  =====================================================================
col    name             meaning
=====  ===============  =====================================================================
0      ``x_mm``         lateral position, object space (docs/conventions.md)
1      ``y_mm``         lateral position, object space
2      ``z_mm``         depth from the focal plane, positive away from the camera
3      ``diameter_mm``  particle diameter (0: an ideal point)
4      ``intensity``    flux the particle sends into the aperture, relative to a particle of
                        the configured diameter on the focal plane at peak illumination
=====  ===============  =====================================================================

Radiometry (DESIGN.md §2): a particle scatters roughly isotropically over the small aperture
half-angle, so its flux into the aperture is proportional to d_p^2 (scattering cross-section)
times the illumination profile I(z) times the solid angle of the aperture, ∝ 1 / (s_o + z)^2:

    intensity = (d_p / d_ref)^2 * I(z) * (s_o / (s_o + z))^2

Positions are uniform in the volume (paper ref. [42]); the count is C times the number of lenses
the volume images onto (``particles_per_ppm``), rounded to the nearest integer.
"""

from __future__ import annotations

import numpy as np

from lfsim.camera.config import Config
from lfsim.camera.optics import Camera, particles_per_ppm
from lfsim.common.units import um_to_mm

__all__ = [
    "COLUMNS",
    "X",
    "Y",
    "Z",
    "DIAMETER",
    "INTENSITY",
    "particle_count",
    "illumination",
    "generate_particles",
    "diameters",
    "intensity",
]

#: the columns of the particle table (the one definition: shards and the tracers import it)
COLUMNS = ("x_mm", "y_mm", "z_mm", "diameter_mm", "intensity")
#: their indices
X, Y, Z, DIAMETER, INTENSITY = range(len(COLUMNS))


def particle_count(cfg: Config, concentration_ppm: float) -> int:
    """Number of particles for a seeding concentration C (ppm): C = 1 -> 19,881 at paper scale."""
    if not concentration_ppm > 0:
        raise ValueError(f"concentration_ppm must be > 0 (got {concentration_ppm})")
    return int(round(concentration_ppm * particles_per_ppm(cfg)))


def illumination(cfg: Config, z_mm: np.ndarray) -> np.ndarray:
    """Relative illumination at depth z: 1 inside a top-hat sheet, or exp(-z^2 / (2 sigma^2))."""
    z_mm = np.asarray(z_mm, dtype=np.float64)
    if cfg.particles.illumination == "tophat":
        return np.ones_like(z_mm)
    sigma = cfg.particles.illumination_sigma_mm
    return np.exp(-0.5 * (z_mm / sigma) ** 2)


def diameters(cfg: Config, n: int, rng: np.random.Generator) -> np.ndarray:
    """n particle diameters (mm) of the config's distribution (fixed, or log-normal capped so a
    particle's image stays smaller than a lens); draws n normals from ``rng`` when log-normal."""
    pc = cfg.particles
    d_ref = um_to_mm(pc.diameter_um)
    if pc.diameter_distribution == "lognormal" and pc.diameter_sigma > 0:
        d = d_ref * np.exp(pc.diameter_sigma * rng.standard_normal(n))
        # a particle's image must stay smaller than a lens (the tracer's particle model)
        cam = Camera.from_config(cfg)
        return np.minimum(d, cam.mla_pitch / abs(cam.magnification))
    return np.full(n, d_ref)


def intensity(cfg: Config, diameter_mm: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
    """The ``intensity`` column (module docstring): (d_p / d_ref)^2 I(z) (s_o / (s_o + z))^2."""
    d = np.asarray(diameter_mm, dtype=np.float64)
    d_ref = um_to_mm(cfg.particles.diameter_um)
    so = Camera.from_config(cfg).object_distance
    size_term = (d / d_ref) ** 2 if d_ref > 0 else np.ones(len(d))
    z_mm = np.asarray(z_mm, dtype=np.float64)
    return size_term * illumination(cfg, z_mm) * (so / (so + z_mm)) ** 2


def generate_particles(
    cfg: Config, concentration_ppm: float, seed: int | np.random.SeedSequence
) -> np.ndarray:
    """A random particle field; the same (config, C, seed) always gives the same table.

    Args:
        cfg: the config (volume, particle diameter model, illumination).
        concentration_ppm: seeding concentration C in particles per microlens.
        seed: an integer or a :class:`numpy.random.SeedSequence`.

    Returns:
        (P, 5) float64 particle table (see the module docstring).
    """
    n = particle_count(cfg, concentration_ppm)
    rng = np.random.default_rng(seed)
    sx, sy, sz = cfg.volume.size_mm
    pos = (rng.random((n, 3)) - 0.5) * np.array([sx, sy, sz])
    d = diameters(cfg, n, rng)
    return np.column_stack([pos, d, intensity(cfg, d, pos[:, 2])])
