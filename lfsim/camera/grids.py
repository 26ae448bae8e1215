"""The grids of the camera and the volume, in one place (``docs/conventions.md``, "Grids and
pixel centres", "Volume, voxels"): the sensor's array shape, the lenses the volume images onto,
and the voxel grid.

* **Sensor**: ``sensor.pixels`` is (cols, rows) = (x, y); an image is an array ``[row, col]`` of
  shape :func:`sensor_shape` = (rows, cols).
* **Lens grid** (:func:`lens_grid`): lenses the volume images onto along x and y,
  ``ceil(size |M| / p_m)`` (141 x 141 at paper scale).
* **Voxel grid** (:class:`VoxelGrid`, :func:`voxel_grid`): voxels of ``volume.voxel_um`` tile the
  volume ``x in +-size_x/2, y in +-size_y/2, z in +-size_z/2`` exactly; voxel (ix, iy, iz) spans
  ``[-size/2 + i h, -size/2 + (i + 1) h)`` per axis, its centre at ``-size/2 + (i + 1/2) h``;
  arrays are ``[iz, iy, ix]`` (141 x 141 x 71 at paper scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lfsim.common.units import um_to_mm

if TYPE_CHECKING:  # pragma: no cover
    from lfsim.camera.config import Config

__all__ = ["sensor_shape", "lens_grid", "lens_centres_px", "voxel_grid", "VoxelGrid"]


def sensor_shape(cfg_or_pixels: Config | tuple[int, int]) -> tuple[int, int]:
    """The array shape (rows, cols) of a sensor of ``pixels`` (cols, rows), or of a config's."""
    pixels = cfg_or_pixels if isinstance(cfg_or_pixels, tuple | list) else cfg_or_pixels.sensor.pixels
    cols, rows = (int(v) for v in pixels)
    return (rows, cols)


def lens_grid(cfg: Config) -> tuple[int, int]:
    """Lenses the volume images onto along x and y (141 x 141 at paper scale)."""
    pitch = um_to_mm(cfg.mla.pitch_um)
    m = abs(cfg.main_lens.magnification)
    return tuple(int(math.ceil(cfg.volume.size_mm[i] * m / pitch - 1e-6)) for i in (0, 1))  # type: ignore[return-value]


def lens_centres_px(cfg: Config) -> np.ndarray:
    """The true sub-image centre of every lens, in continuous pixel coordinates: the truth a
    calibration is checked against and a decoder can sample at.

    Returns:
        (ny, nx, 2) float64: ``[ky, kx] = (col, row)`` of lens (kx, ky)'s sub-image centre, i.e.
        ``[..., 0]`` along x (columns) and ``[..., 1]`` along y (rows), in pixels with pixel
        ``i``'s centre at ``i`` (docs/conventions.md, "Grids and pixel centres"). For a
        misaligned MLA (``mla.rotation_deg``, ``mla.offset_um``) the centres are the rotated,
        shifted lattice's, ``(offset + R(rotation) q) (s_i + s_mu) / s_i`` ("Misaligned MLA").
        Centres of lenses whose sub-image falls (partly) off the sensor are included as they are.
    """
    # the Camera's formulas (lfsim.camera.optics imports this module, so not the Camera itself):
    # s_i = F_m (1 - M), s_mu = f_m; a test checks them against Camera.subimage_centre(_xy)
    m = cfg.mla
    s_i = cfg.main_lens.focal_length_mm * (1.0 - cfg.main_lens.magnification)
    g = (s_i + um_to_mm(m.focal_length_um)) / s_i
    pitch = um_to_mm(m.pitch_um)
    nx, ny = m.lenses
    kx, ky = np.meshgrid(np.arange(nx), np.arange(ny))
    qx = (kx - (nx - 1) / 2) * pitch
    qy = (ky - (ny - 1) / 2) * pitch
    th = math.radians(m.rotation_deg)
    c, s = (1.0, 0.0) if th == 0.0 else (math.cos(th), math.sin(th))
    cx = um_to_mm(m.offset_um[0]) + c * qx - s * qy
    cy = um_to_mm(m.offset_um[1]) + s * qx + c * qy
    px = um_to_mm(cfg.sensor.pixel_um)
    cols, rows = cfg.sensor.pixels
    return np.stack([cx * g / px + (cols - 1) / 2, cy * g / px + (rows - 1) / 2], axis=-1)


@dataclass(frozen=True)
class VoxelGrid:
    """The voxel grid: ``shape`` (nz, ny, nx) voxels of side ``voxel`` mm over ``size`` (x, y, z) mm."""

    size: tuple[float, float, float]
    voxel: float

    @classmethod
    def from_config(cls, cfg: Config) -> VoxelGrid:
        return cls(tuple(cfg.volume.size_mm), um_to_mm(cfg.volume.voxel_um))  # type: ignore[arg-type]

    @property
    def counts(self) -> tuple[int, int, int]:
        """Voxels along (x, y, z)."""
        return tuple(int(round(s / self.voxel)) for s in self.size)  # type: ignore[return-value]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape (nz, ny, nx)."""
        nx, ny, nz = self.counts
        return (nz, ny, nx)

    def centres(self, axis: int) -> np.ndarray:
        """Voxel centres along axis 0 = x, 1 = y, 2 = z (mm)."""
        n = self.counts[axis]
        return -0.5 * self.size[axis] + (np.arange(n) + 0.5) * self.voxel

    @property
    def origin(self) -> tuple[float, float, float]:
        """Centre of voxel (0, 0, 0), (x, y, z) mm."""
        return tuple(-0.5 * s + 0.5 * self.voxel for s in self.size)  # type: ignore[return-value]


def voxel_grid(cfg: Config) -> tuple[int, int, int]:
    """Voxels along x, y, z (141 x 141 x 71 at paper scale)."""
    return VoxelGrid.from_config(cfg).counts
