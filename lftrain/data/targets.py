"""Voxel targets: particle table -> particle volume on the config's voxel grid (DESIGN.md §4).

The grid (:class:`lfsim.camera.grids.VoxelGrid`; ``docs/conventions.md``, "Volume, voxels"): voxels of ``volume.voxel_um`` tile the
volume ``x in +-size_x/2, y in +-size_y/2, z in +-size_z/2`` exactly; voxel (ix, iy, iz) spans
``[-size/2 + i h, -size/2 + (i + 1) h)`` per axis, its centre at ``-size/2 + (i + 1/2) h``. The
target is an array ``[iz, iy, ix]`` (depth slices as channels, the LF-DNN's output layout; 71 x
141 x 141 at paper scale), in object space: ix grows with +x, iy with +y, iz with z (away from the
camera). Decoded views in ``orientation="object"`` have the same lateral axes.

**Intensity model.** A particle (10 um) is a tenth of a voxel (100 um) across, so how its light is
given to voxels is a choice:

* ``"trilinear"`` (default, cloud-in-cell): the particle's intensity goes to the 8 voxels whose
  centres surround it, with weights ``prod(1 - |x - x_i| / h)``. Why: (1) the total is the
  particle's intensity, exactly; (2) the intensity-weighted centroid of the 8 voxels is the
  particle's position, exactly, so sub-voxel positions survive into the target (volumetric PIV
  resolves displacements to ~0.1 voxel); (3) the target is continuous in the particle's position,
  so two almost identical images never have very different targets (a particle crossing a voxel
  border moves its light gradually, instead of jumping a whole voxel); (4) the peak is the voxel
  containing the particle (the weight is largest at the nearest centre), so "regional maximum =
  particle" still holds. The price: a particle's peak value varies from 1/8 (at a voxel corner) to
  1 (at a centre) of its intensity.
* ``"box"``: the particle as a cube of its volume (side d (pi/6)^(1/3)) and each voxel receives
  the fraction of the cube inside it: the voxel's integrated emission, i.e. the E_j of paper Eq. 2
  that MART reconstructs. A 10 um particle splits only within 4 um of a border (d = 0: the
  containing voxel).
* ``"gaussian"`` (the tomographic-PIV convention, issue 11): the particle as an
  intensity-weighted 3-D Gaussian of standard deviation ``sigma_vox`` voxels at its exact
  sub-voxel position, integrated over each voxel (per axis, erf differences over the voxel's
  faces, not the value at its centre; the taps cover +-5 sigma and are renormalised, a 6e-7
  change), so the volume sums to the intensity. sigma = 0.75 voxel gives particles about 3
  voxels across, the headline truth of ``lftrain evaluate`` (:data:`TRUTHS`).

**Edges.** A particle on the volume's lateral or depth face belongs to the volume (the faces are
closed); weight that would fall in a voxel outside the grid (a particle within half a voxel of a
face, under ``"trilinear"``) is given to the edge voxel instead, so the total is still the
particle's intensity. Particles more than 1 nm outside the volume (not from :mod:`lfsim.fields.particles`,
whose positions lie inside; float32 tables round by < 1 nm at paper scale) are dropped and
counted (:attr:`Target.outside`).

**Normalisation** to [0, 1]: the volume is divided by its maximum voxel, like the raw images,
which ``lfsim`` divides by their maximum pixel; ``Target.scale`` (intensity per unit of target)
keeps the absolute level: ``sum(volume) * scale = sum(intensity)`` of the particles inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from lfsim.camera.grids import VoxelGrid
from lfsim.common.finite import nonfinite
from lfsim.common.settings import ConfigError
from lftrain.data.chiefray import FRAMES, TargetFrame

__all__ = ["Target", "TargetSettings", "voxelize", "Spread", "DEFAULT_SIGMA_VOX", "TRUTHS"]

Spread = Literal["trilinear", "box", "gaussian"]
_SPREADS = ("trilinear", "box", "gaussian")
#: the Gaussian truth's sigma (voxels) when none is given: particles ~3 voxels across (tomo-PIV)
DEFAULT_SIGMA_VOX = 0.75
#: the fixed set of truths ``lftrain evaluate`` scores every method against; the first is the
#: headline (issue 11: Gaussian sigma = 0.75 voxel)
TRUTHS: tuple[tuple[str, float], ...] = (
    ("gaussian", 0.75),
    ("trilinear", 0.0),
    ("gaussian", 0.5),
    ("gaussian", 1.0),
)
#: a particle this far outside a face (mm) is on it: float32 particle tables round by < 1 nm
_FACE_TOL_MM = 1e-6


@dataclass(frozen=True)
class TargetSettings:
    """The target model of a run (:class:`lftrain.lfdnn.run.RunRecord`, the fit config's [target]
    table): the intensity model, for ``"gaussian"`` its sigma in voxels (0 otherwise), and the
    voxel frame (``"world"``, or ``"chief-ray"``: :mod:`lftrain.data.chiefray`)."""

    spread: Spread = "trilinear"
    sigma_vox: float = 0.0
    #: the grid the target is voxelised in: the world's, or the camera's chief-ray grid
    #: (:mod:`lftrain.data.chiefray`, issue 22), which reconstruction resamples into the world's
    frame: TargetFrame = "world"

    def __post_init__(self) -> None:
        if self.spread not in _SPREADS:
            raise ValueError(f"spread must be one of {', '.join(_SPREADS)} (got {self.spread!r})")
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {', '.join(FRAMES)} (got {self.frame!r})")

    def validate(self, source=None) -> None:
        """``FILE: target.sigma_vox: ...`` for a sigma that does not fit the spread."""
        if self.spread == "gaussian":
            if not (math.isfinite(self.sigma_vox) and self.sigma_vox > 0):
                raise ConfigError(
                    source, "target.sigma_vox", f"must be > 0 and finite (got {self.sigma_vox})"
                )
        elif self.sigma_vox != 0:
            raise ConfigError(
                source,
                "target.sigma_vox",
                f"applies to spread = \"gaussian\" only (spread is {self.spread!r})",
            )

    @property
    def name(self) -> str:
        """``trilinear``, ``box`` or ``gaussian-0.75`` (report and table labels)."""
        return f"gaussian-{self.sigma_vox:g}" if self.spread == "gaussian" else self.spread

    def voxelize(self, particles: np.ndarray, grid: VoxelGrid) -> Target:
        """:func:`voxelize` with these settings."""
        kw = {"sigma_vox": self.sigma_vox} if self.spread == "gaussian" else {}
        return voxelize(particles, grid, spread=self.spread, **kw)


@dataclass(frozen=True)
class Target:
    """A voxel target."""

    volume: np.ndarray  # (nz, ny, nx) float32 in [0, 1]
    scale: float  # intensity per unit of volume (1 for an empty volume)
    outside: int  # particles dropped because they lie outside the volume


def _axis_weights(
    x: np.ndarray, lo: float, n: int, h: float, spread: str, half_side: np.ndarray, sigma: float
):
    """Per particle, the voxels along one axis and their weights: (idx (P, T), w (P, T))."""
    f = (x - lo) / h  # position in voxel units from the face
    if spread == "gaussian":
        from scipy.special import erf  # heavy: scipy

        k = int(math.ceil(5.0 * sigma))  # +-5 sigma: all but 6e-7 of the light
        i0 = np.floor(f)
        idx = (i0[:, None] + np.arange(-k, k + 1)[None, :]).astype(np.int64)
        s2 = sigma * math.sqrt(2.0)
        # voxel i spans [i, i + 1) in these units: the Gaussian integrated over it
        w = 0.5 * (erf((idx + 1 - f[:, None]) / s2) - erf((idx - f[:, None]) / s2))
        w /= w.sum(axis=1, keepdims=True)  # the tails beyond +-5 sigma: the total stays exact
    elif spread == "trilinear":
        g = f - 0.5  # in units of voxel centres
        i0 = np.floor(g)
        w1 = g - i0
        idx = np.stack([i0, i0 + 1], axis=1).astype(np.int64)
        w = np.stack([1.0 - w1, w1], axis=1)
    else:
        s = half_side / h  # half-side in voxel units
        a, b = f - s, f + s
        i0 = np.floor(a)
        # a cube smaller than a voxel touches at most 2 voxels per axis
        idx = np.stack([i0, i0 + 1], axis=1).astype(np.int64)
        left = np.clip(np.minimum(b, i0 + 1) - a, 0.0, None)
        right = np.clip(b - (i0 + 1), 0.0, None)
        width = b - a
        point = width <= 0
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.stack([left, right], axis=1) / np.where(point, 1.0, width)[:, None]
        # an ideal point: the voxel containing it (the far face belongs to the last voxel)
        w[point] = [1.0, 0.0]
    # the faces are closed: weight beyond the grid folds onto the edge voxel
    return np.clip(idx, 0, n - 1), w


def voxelize(
    particles: np.ndarray,
    grid: VoxelGrid,
    *,
    spread: Spread = "trilinear",
    sigma_vox: float = DEFAULT_SIGMA_VOX,
) -> Target:
    """The voxel target of a particle table (module docstring).

    Args:
        particles: (P, 5) table ``x_mm, y_mm, z_mm, diameter_mm, intensity`` (P may be 0).
        grid: the voxel grid (:meth:`VoxelGrid.from_config`).
        spread: ``"trilinear"`` (default), ``"box"`` or ``"gaussian"``.
        sigma_vox: the Gaussian's standard deviation in voxels (``"gaussian"`` only), > 0.

    Returns:
        :class:`Target` with a (nz, ny, nx) float32 volume in [0, 1].
    """
    if spread not in _SPREADS:
        raise ValueError(f"spread must be one of {', '.join(_SPREADS)} (got {spread!r})")
    if spread == "gaussian" and not (math.isfinite(sigma_vox) and sigma_vox > 0):
        raise ValueError(f"sigma_vox must be > 0 and finite (got {sigma_vox})")
    P = (
        np.asarray(particles, dtype=np.float64).reshape(-1, 5)
        if np.size(particles)
        else np.zeros((0, 5))
    )
    why = nonfinite(P)
    if why:
        raise ValueError(f"particle table: {why}")
    nx, ny, nz = grid.counts
    half = 0.5 * np.asarray(grid.size)
    pos = P[:, :3]
    inside = np.all(np.abs(pos) <= half + _FACE_TOL_MM, axis=1)
    outside = int(P.shape[0] - inside.sum())
    P = P[inside]
    volume = np.zeros(nz * ny * nx)
    if P.shape[0]:
        pos = np.clip(P[:, :3], -half, half)
        half_side = 0.5 * P[:, 3] * (math.pi / 6) ** (1 / 3)
        ix, wx = _axis_weights(pos[:, 0], -half[0], nx, grid.voxel, spread, half_side, sigma_vox)
        iy, wy = _axis_weights(pos[:, 1], -half[1], ny, grid.voxel, spread, half_side, sigma_vox)
        iz, wz = _axis_weights(pos[:, 2], -half[2], nz, grid.voxel, spread, half_side, sigma_vox)
        flat = (iz[:, :, None, None] * ny + iy[:, None, :, None]) * nx + ix[:, None, None, :]
        w = (
            wz[:, :, None, None]
            * wy[:, None, :, None]
            * wx[:, None, None, :]
            * P[:, 4, None, None, None]
        )
        volume = np.bincount(flat.ravel(), weights=w.ravel(), minlength=volume.size)
    volume = volume.reshape(nz, ny, nx)
    peak = float(volume.max()) if volume.size else 0.0
    scale = peak if peak > 0 else 1.0
    return Target(volume=(volume / scale).astype(np.float32), scale=scale, outside=outside)
