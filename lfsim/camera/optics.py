"""The paraxial camera model: thin main lens, square MLA, sensor (plenoptic 1.0).

One camera model and one set of conventions (``docs/conventions.md``):

* lengths in mm (names say otherwise: ``pitch_um``); object point (x, y, z), z = depth offset
  from the focal plane, positive away from the camera; the optical axis passes through the centre
  of the central lens and the centre of the sensor;
* a ray is (x, theta) per axis, theta = dx/d(distance travelled towards the sensor); x and y are
  independent (square lenses on a square grid, thin lenses), so every map here is per axis;
* pixel (row, col): col grows with +x, row with +y on the sensor; pixel ``i`` of ``n`` spans
  ``[(i - n/2) p, (i + 1 - n/2) p)``, its centre at ``(i - (n - 1)/2) p``; lens ``k`` likewise;
* the image is inverted (M < 0): an object at +x lands at -x.

Ray transfer (paper Eq. 1, written with the propagation main lens -> MLA the paper omits and the
microlens decentring as an affine term): object --(s_o + z)--> main lens (theta -= x / F_m)
--(s_i)--> MLA, lens k picked by position, (theta -= (x - c_k) / f_m) --(s_mu)--> sensor.
For a fixed lens k the MLA and sensor positions are affine in the aperture point a:

    x_mla(a)    = A a + m0                      A  = 1 + s_i / L - s_i / F_m,  L = s_o + z
    x_sensor(a) = beta a + sigma0 + kappa c_k   beta = A (1 - s_mu / f_m) + s_mu (1/L - 1/F_m)

with m0 = -u0 s_i / L, sigma0 = m0 (1 - s_mu / f_m) - s_mu u0 / L and kappa = s_mu / f_m, for an
object point at lateral position u0.  At focus (z = 0) A = 0: the MLA position no longer depends
on the aperture point.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lfsim.camera.geometry import disc_square_fraction
from lfsim.camera.grids import lens_grid, voxel_grid  # their home; re-exported for the callers here
from lfsim.common.units import mm_to_um, um_to_mm

if TYPE_CHECKING:  # Config for annotations; the config module imports nothing of the optics
    from lfsim.camera.config import Config

__all__ = [
    "Camera",
    "AxisMap",
    "propagation",
    "thin_lens",
    "trace_rays",
    "derived_quantities",
    "lens_grid",
    "voxel_grid",
    "particles_per_ppm",
]



@dataclass(frozen=True)
class Camera:
    """The camera, every length in mm. Build it with :meth:`from_config`."""

    focal_length: float  # F_m
    f_number: float  # F/#
    magnification: float  # M (< 0)
    mla_pitch: float  # p_m
    mla_focal_length: float  # f_m
    mla_distance: float  # s_mu, MLA -> sensor (= f_m: unfocused plenoptic 1.0)
    lenses: tuple[int, int]  # (along x, along y)
    pixel: float  # p_x
    pixels: tuple[int, int]  # (cols, rows)
    # misaligned MLA (docs/conventions.md, "Misaligned MLA"): lens centres rotated about the
    # optical axis by mla_rotation (radians, +x towards +y), then shifted by mla_offset (x, y)
    mla_rotation: float = 0.0
    mla_offset: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_config(cls, cfg: Config) -> Camera:
        """The camera of ``cfg`` (lengths converted to mm once, here). Built once per config and
        process: a camera is a frozen value, so every stage of a command that asks for the
        camera of the same config shares one object (issue 23)."""
        return _camera_of(cls, cfg)

    @property
    def mla_aligned(self) -> bool:
        """No rotation and no offset: the lens grid is the axis-aligned grid of the conventions."""
        return self.mla_rotation == 0.0 and tuple(self.mla_offset) == (0.0, 0.0)

    # ---- first-order optics -----------------------------------------------------------------
    @property
    def object_distance(self) -> float:
        """s_o = F_m (1 - 1/M): focal plane -> main lens (1/s_o + 1/s_i = 1/F_m)."""
        return self.focal_length * (1.0 - 1.0 / self.magnification)

    @property
    def image_distance(self) -> float:
        """s_i = F_m (1 - M): main lens -> MLA."""
        return self.focal_length * (1.0 - self.magnification)

    @property
    def aperture_diameter(self) -> float:
        """D = F_m / (F/#)."""
        return self.focal_length / self.f_number

    @property
    def aperture_radius(self) -> float:
        return 0.5 * self.aperture_diameter

    @property
    def image_f_number(self) -> float:
        """Image-side working f-number s_i / D; matches the microlens f/# when sub-images just fill."""
        return self.image_distance / self.aperture_diameter

    @property
    def mla_f_number(self) -> float:
        """Microlens f-number f_m / p_m."""
        return self.mla_focal_length / self.mla_pitch

    @property
    def subimage_pitch(self) -> float:
        """Pitch of sub-image centres on the sensor, p_m (s_i + s_mu) / s_i (mm)."""
        return self.mla_pitch * (self.image_distance + self.mla_distance) / self.image_distance

    @property
    def subimage_diameter(self) -> float:
        """Diameter of a lens's image of the main aperture on the sensor, D s_mu / s_i (mm)."""
        return self.aperture_diameter * self.mla_distance / self.image_distance

    @property
    def views_per_axis(self) -> int:
        """n_p: whole pixels across a sub-image (18 for 18.18 px), the number of views per axis."""
        return int(math.floor(self.subimage_diameter / self.pixel + 1e-9))

    @property
    def sensor_size(self) -> tuple[float, float]:
        return (self.pixels[0] * self.pixel, self.pixels[1] * self.pixel)

    @property
    def mla_size(self) -> tuple[float, float]:
        return (self.lenses[0] * self.mla_pitch, self.lenses[1] * self.mla_pitch)

    def defocus_image_distance(self, z: Any) -> Any:
        """s_i'(z): where a point at depth z focuses behind the main lens (mm)."""
        return 1.0 / (1.0 / self.focal_length - 1.0 / (self.object_distance + np.asarray(z)))

    def blur_diameter(self, z: Any) -> Any:
        """Diameter of the defocus blur disc on the MLA of a point at depth z (mm)."""
        si2 = self.defocus_image_distance(z)
        return self.aperture_diameter * np.abs(self.image_distance - si2) / si2

    # ---- grids ------------------------------------------------------------------------------
    def _per_axis(self, what: str) -> None:
        if self.mla_rotation != 0.0:
            raise ValueError(
                f"Camera.{what}: a rotated MLA has no per-axis lens grid; use "
                "Camera.lens_centre_xy / lens_of / subimage_centre_xy (or "
                "lfsim.camera.grids.lens_centres_px)"
            )

    def lens_centres(self, axis: int) -> np.ndarray:
        """Centres c_k of the lenses along ``axis`` (0 = x, 1 = y), shape (lenses[axis],), mm.

        Per-axis: only for an unrotated MLA (ValueError otherwise); the offset is included."""
        self._per_axis("lens_centres")
        n = self.lenses[axis]
        return (np.arange(n) - (n - 1) / 2) * self.mla_pitch + self.mla_offset[axis]

    def lens_index(self, pos: Any, axis: int) -> np.ndarray:
        """Index of the lens whose cell contains MLA position ``pos`` (may be out of range).

        Per-axis: only for an unrotated MLA (ValueError otherwise); the offset is included."""
        self._per_axis("lens_index")
        pos = np.asarray(pos)
        if self.mla_offset[axis] != 0.0:
            pos = pos - self.mla_offset[axis]
        return np.floor(pos / self.mla_pitch + self.lenses[axis] / 2).astype(np.int64)

    def mla_frame(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """MLA-plane positions (mm) in the array's own frame: ``R(-rotation) (p - offset)``, so
        that lens (kx, ky) has its cell at ``[(k - n/2) p_m, (k + 1 - n/2) p_m)`` per axis."""
        x = np.asarray(x, dtype=np.float64) - self.mla_offset[0]
        y = np.asarray(y, dtype=np.float64) - self.mla_offset[1]
        if self.mla_rotation == 0.0:
            return x, y
        c, s = math.cos(self.mla_rotation), math.sin(self.mla_rotation)
        return c * x + s * y, -s * x + c * y

    def lens_of(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Lens (kx, ky) whose (rotated, shifted) cell holds MLA position (x, y) mm; may be out
        of range (the ray misses the array)."""
        u, v = self.mla_frame(x, y)
        kx = np.floor(u / self.mla_pitch + self.lenses[0] / 2).astype(np.int64)
        ky = np.floor(v / self.mla_pitch + self.lenses[1] / 2).astype(np.int64)
        return kx, ky

    def lens_centre_xy(self, kx: Any, ky: Any) -> tuple[np.ndarray, np.ndarray]:
        """Centre (x, y) mm of lens (kx, ky): ``offset + R(rotation) q``, q the aligned centre."""
        qx = (np.asarray(kx, dtype=np.float64) - (self.lenses[0] - 1) / 2) * self.mla_pitch
        qy = (np.asarray(ky, dtype=np.float64) - (self.lenses[1] - 1) / 2) * self.mla_pitch
        c, s = math.cos(self.mla_rotation), math.sin(self.mla_rotation)
        if self.mla_rotation == 0.0:
            c, s = 1.0, 0.0
        return self.mla_offset[0] + c * qx - s * qy, self.mla_offset[1] + s * qx + c * qy

    def subimage_centre_xy(self, kx: Any, ky: Any) -> tuple[np.ndarray, np.ndarray]:
        """Sensor position (x, y) mm of lens (kx, ky)'s sub-image centre: the chief ray through
        the main-lens centre and the lens centre lands at ``c (s_i + s_mu) / s_i``."""
        g = (self.image_distance + self.mla_distance) / self.image_distance
        cx, cy = self.lens_centre_xy(kx, ky)
        return cx * g, cy * g

    def pixel_index(self, pos: Any, axis: int) -> np.ndarray:
        """Column (axis 0) or row (axis 1) of sensor position ``pos`` (may be out of range)."""
        return np.floor(np.asarray(pos) / self.pixel + self.pixels[axis] / 2).astype(np.int64)

    def pixel_centre(self, index: Any, axis: int) -> np.ndarray:
        """Sensor position (mm) of the centre of column/row ``index``."""
        return (np.asarray(index) - (self.pixels[axis] - 1) / 2) * self.pixel

    def subimage_centre(self, lens_index: Any, axis: int) -> np.ndarray:
        """Sensor position of lens k's sub-image centre, c_k (s_i + s_mu) / s_i (mm).

        Per-axis: only for an unrotated MLA (ValueError otherwise; use
        :meth:`subimage_centre_xy`); the offset is included."""
        self._per_axis("subimage_centre")
        c = (np.asarray(lens_index) - (self.lenses[axis] - 1) / 2) * self.mla_pitch
        c = c + self.mla_offset[axis]
        return c * (self.image_distance + self.mla_distance) / self.image_distance

    # ---- affine per-axis maps ---------------------------------------------------------------
    def axis_map(self, u0: Any, z: Any) -> AxisMap:
        """Per-axis affine maps for object points at lateral ``u0`` and depth ``z`` (arrays, mm)."""
        u0 = np.asarray(u0, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        si, smu, fm = self.image_distance, self.mla_distance, self.mla_focal_length
        so = self.object_distance
        L = so + z
        # A = 1 + s_i/L - s_i/F_m, rewritten with 1/s_i = 1/F_m - 1/s_o so that it carries no
        # cancellation near focus: A -> 0 linearly in z, exactly 0 at z = 0.
        A = -si * z / (L * so)
        m0 = -u0 * si / L
        # 1/L - 1/F_m = (1/L - 1/s_o) - 1/s_i, both terms negative: no cancellation either
        beta = A * (1.0 - smu / fm) + smu * (-z / (L * so) - 1.0 / si)
        sigma0 = m0 * (1.0 - smu / fm) - smu * u0 / L
        return AxisMap(
            mla_slope=A,
            mla_offset=m0,
            mla_per_object=-si / L,
            sensor_slope=beta,
            sensor_offset=sigma0,
            sensor_per_lens=smu / fm,
        )


@dataclass(frozen=True)
class AxisMap:
    """x_mla = mla_slope a + mla_offset;  x_sensor = sensor_slope a + sensor_offset + sensor_per_lens c_k.

    ``mla_per_object`` is d x_mla / d u0: how far a point of the particle's disc moves on the MLA
    per mm it lies off the particle's centre.
    """

    mla_slope: np.ndarray
    mla_offset: np.ndarray
    mla_per_object: np.ndarray
    sensor_slope: np.ndarray
    sensor_offset: np.ndarray
    sensor_per_lens: float


# --------------------------------------------------------------------------------------------
# ray transfer matrices (paper Eq. 1): homogeneous 3x3 per axis acting on (x, theta, 1)


def propagation(d: float) -> np.ndarray:
    """Free propagation over distance ``d`` (mm)."""
    return np.array([[1.0, d, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def thin_lens(f: float, centre: float = 0.0) -> np.ndarray:
    """Thin lens of focal length ``f`` centred at ``centre``: theta -= (x - centre) / f."""
    return np.array([[1.0, 0.0, 0.0], [-1.0 / f, 1.0, centre / f], [0.0, 0.0, 1.0]])


def trace_rays(cam: Camera, x0: Any, y0: Any, z: Any, a: Any, b: Any) -> dict[str, np.ndarray]:
    """Trace rays from object points through aperture points with the matrices of Eq. 1.

    A slow, readable reference beside the analytic tracer's closed forms (not its hot path).

    Args:
        x0, y0, z: object points (mm), broadcastable arrays.
        a, b: where each ray crosses the main-lens plane (mm); rays with a^2 + b^2 > R^2 are
            still traced (the caller decides what the aperture stops).

    Returns:
        dict with ``mla`` (..., 2) MLA positions, ``lens`` (..., 2) lens indices (x, y),
        ``on_mla`` (...) bool, ``sensor`` (..., 2) sensor positions, ``pixel`` (..., 2) (col, row).
    """
    x0, y0, z, a, b = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x0, y0, z, a, b))
    )
    L = cam.object_distance + z
    to_mla = propagation(cam.image_distance) @ thin_lens(cam.focal_length)
    out_mla, out_sensor, out_pixel = [], [], []
    rays = []
    for u0, ap in ((x0, a), (y0, b)):
        theta0 = (ap - u0) / L  # aims the ray from the object point at the aperture point
        # object -> main lens is propagation over L, which lands exactly on ``ap``
        ray = np.stack([u0 + L * theta0, theta0, np.ones_like(u0)])
        rays.append(np.einsum("ij,j...->i...", to_mla, ray))
    # the lens is picked in 2-D: the cells of a rotated, shifted array (docs/conventions.md)
    kx, ky = cam.lens_of(rays[0][0], rays[1][0])
    centre = cam.lens_centre_xy(kx, ky)
    for axis, ray in enumerate(rays):
        # thin microlens centred at c_k, then propagate s_mu (matrix entries depend on c_k)
        c = centre[axis]
        x_s = ray[0] + cam.mla_distance * (ray[1] - (ray[0] - c) / cam.mla_focal_length)
        out_mla.append(ray[0])
        out_sensor.append(x_s)
        out_pixel.append(cam.pixel_index(x_s, axis))
    lens = np.stack([kx, ky], axis=-1)
    on_mla = np.all((lens >= 0) & (lens < np.array(cam.lenses)), axis=-1)
    return {
        "mla": np.stack(out_mla, axis=-1),
        "lens": lens,
        "on_mla": on_mla,
        "sensor": np.stack(out_sensor, axis=-1),
        "pixel": np.stack(out_pixel, axis=-1),
    }


def f_number_mismatch(cam: Camera) -> str:
    """Describe how a mismatch of image-side and microlens f-numbers costs; '' when matched (1 %)."""
    n_img, n_mla = cam.image_f_number, cam.mla_f_number
    if abs(n_img - n_mla) <= 0.01 * n_mla:
        return ""
    d, pitch = cam.subimage_diameter, cam.subimage_pitch
    head = (
        f"image-side f/{n_img:.2f} (s_i/D) does not match the microlens f/{n_mla:.2f}: "
        f"sub-images are {d / cam.pixel:.2f} px across on a {pitch / cam.pixel:.2f} px pitch"
    )
    if d > pitch:
        spill = 1.0 - disc_square_fraction(d, pitch)
        return f"{head}; {100 * spill:.1f} % of each sub-image's light falls under its neighbours (crosstalk)"
    lit = math.pi * d * d / 4 / (pitch * pitch)
    matched = math.pi / 4
    dark_px = (matched - lit) * (pitch / cam.pixel) ** 2
    return (
        f"{head}; {100 * (1 - lit):.1f} % of the pixels under each lens stay dark, "
        f"{dark_px:.0f} px per lens more than with matched f-numbers (wasted pixels)"
    )


def particles_per_ppm(cfg: Config) -> float:
    """Particles at C = 1 ppm: the lens area the volume images onto, (s_x |M| / p)(s_y |M| / p)."""
    pitch = um_to_mm(cfg.mla.pitch_um)
    sx, sy, _ = cfg.volume.size_mm
    return sx * sy * cfg.main_lens.magnification**2 / pitch**2


def derived_quantities(cfg: Config) -> dict[str, Any]:
    """Every derived quantity ``lfsim config`` prints, in named units."""
    cam = Camera.from_config(cfg)
    zmax = 0.5 * cfg.volume.size_mm[2]
    return {
        "object_distance_mm (s_o)": cam.object_distance,
        "image_distance_mm (s_i)": cam.image_distance,
        "mla_to_sensor_mm (s_mu)": cam.mla_distance,
        "aperture_diameter_mm (D)": cam.aperture_diameter,
        "image_side_f_number (s_i/D)": cam.image_f_number,
        "microlens_f_number (f_m/p_m)": cam.mla_f_number,
        "subimage_pitch_um": mm_to_um(cam.subimage_pitch),
        "subimage_pitch_px": cam.subimage_pitch / cam.pixel,
        "subimage_diameter_um": mm_to_um(cam.subimage_diameter),
        "subimage_diameter_px": cam.subimage_diameter / cam.pixel,
        "views_per_axis (n_p)": cam.views_per_axis,
        "views (n_p^2)": cam.views_per_axis**2,
        "sensor_mm": list(cam.sensor_size),
        "mla_mm": list(cam.mla_size),
        "lens_grid (volume, x y)": list(lens_grid(cfg)),
        "voxel_grid (x y z)": list(voxel_grid(cfg)),
        **_misalignment(cam),
        "particles_per_ppm": particles_per_ppm(cfg),
        "depth_range_mm": [-zmax, zmax],
        "defocus_blur_lenses (near, far)": [
            float(cam.blur_diameter(-zmax)) / cam.mla_pitch,
            float(cam.blur_diameter(zmax)) / cam.mla_pitch,
        ],
    }


def _misalignment(cam: Camera) -> dict[str, Any]:
    """What a misaligned MLA does on the sensor, in pixels (``lfsim config``); nothing when
    the MLA is aligned (so an aligned config prints as before)."""
    if cam.mla_aligned:
        return {}
    g = (cam.image_distance + cam.mla_distance) / cam.image_distance
    nx, ny = cam.lenses
    cx, cy = cam.subimage_centre_xy((nx - 1) / 2, (ny - 1) / 2)
    # the corner lens (+x, +y): how far rotation and offset move its sub-image centre
    ax = (nx - 1) / 2 * cam.mla_pitch * g
    ay = (ny - 1) / 2 * cam.mla_pitch * g
    kx, ky = cam.subimage_centre_xy(nx - 1, ny - 1)
    return {
        "mla_rotation_deg": math.degrees(cam.mla_rotation),
        "mla_offset_px (sub-image shift of the centre lens, x y)": [
            float(cx) / cam.pixel,
            float(cy) / cam.pixel,
        ],
        "mla_corner_shift_px (lens +x +y corner, x y)": [
            float(kx - ax) / cam.pixel,
            float(ky - ay) / cam.pixel,
        ],
        "mla_rotation_shift_px_per_lens": cam.subimage_pitch
        * math.sin(cam.mla_rotation)
        / cam.pixel,
    }


@functools.lru_cache(maxsize=64)
def _camera_of(cls: type[Camera], cfg: Config) -> Camera:
    """:meth:`Camera.from_config`, memoised (configs are frozen and hashable)."""
    return cls(
        focal_length=cfg.main_lens.focal_length_mm,
        f_number=cfg.main_lens.f_number,
        magnification=cfg.main_lens.magnification,
        mla_pitch=um_to_mm(cfg.mla.pitch_um),
        mla_focal_length=um_to_mm(cfg.mla.focal_length_um),
        mla_distance=um_to_mm(cfg.mla.focal_length_um),
        lenses=cfg.mla.lenses,
        pixel=um_to_mm(cfg.sensor.pixel_um),
        pixels=cfg.sensor.pixels,
        mla_rotation=math.radians(cfg.mla.rotation_deg),
        mla_offset=(um_to_mm(cfg.mla.offset_um[0]), um_to_mm(cfg.mla.offset_um[1])),
    )
