"""Raw light-field image -> sub-aperture (perspective) images: paper section 3.3, Eq. 7-8.

A sub-aperture image fixes the angular coordinates (u, v) and varies the spatial ones (s, t):
``I_{u,v}(s, t) = L(s, t, u, v)`` (paper Eq. 7). In a plenoptic 1.0 camera the spatial coordinate
is the lens (s, t) = (kx, ky) and the angular one is the position inside the lens's sub-image, so
view (u, v) of lens k is the raw image at ``sub-image centre of k + (u, v)`` (paper Eq. 8: n_p x n_p
views). Conventions (``docs/conventions.md``; the decoder's own in ``docs/decode.md``):

* **Pixel-index coordinates** (px): pixel (row, col) has its centre at (x, y) = (col, row); a
  sensor position s (mm) along an axis of N pixels is at ``s / p_x + (N - 1) / 2`` px.
* **Sub-image centres** (:class:`SubimageGrid`): lens (kx, ky) (0-based, (n - 1)/2 on the
  axis) has its sub-image centre at ``centre_px + R(rotation_deg) @ (pitch_px * (k - (n - 1) /
  2)) + residual_px[ky, kx]``; for an aligned MLA (no rotation, no residual) that is
  ``centre_px + pitch_px * (k - (n - 1) / 2)`` per axis. From the geometry (:meth:`SubimageGrid.
  from_camera`): ``c_k (s_i + s_mu) / s_i`` mm, pitch 18.2545 px and centre 1500 px on the paper
  camera; from a white image: :mod:`lftrain.data.calibrate`.
* **Views**: ``n_p`` per axis (``floor(sub-image diameter / pixel)``, 18 on the paper camera).
  View ``v = jy * n_p + jx`` has the offset ``uv[v] = (jx - (n_p - 1) / 2, jy - (n_p - 1) / 2)`` px
  (x then y) from the sub-image centre: -8.5 ... 8.5 px in steps of one pixel, along the lattice's
  axes: the sample point of view v in lens k is ``c(k) + R(rotation_deg) uv[v]``. ``views =
  "aperture"`` keeps the views whose sample point lies inside the sub-image disc (``|uv| <=
  diameter / 2``). With the views taken along the rotated axes, the decoded light field of a
  rotated, shifted MLA is the aligned camera's light field of the world turned by -rotation
  about the optical axis and shifted (the aperture is a disc): a model trained on the aligned
  camera applies, and its volume is in the MLA's frame (``docs/conventions.md``, "Misaligned
  MLA"; :func:`lftrain.lfdnn.reconstruct.volume_to_world`).
* **Sign**: view offset (u, v) px sees the main-lens aperture point
  ``(a, b) = -(u, v) p_x s_i / s_mu`` mm (:func:`view_aperture_points`): the image is inverted
  twice, so a view at +x on the sensor looks through the -x side of the main lens. A point at
  depth z moves across views by :func:`disparity_slope` lenses per pixel of view offset.
* **Output**: ``views[v, row, col]``, float32, (V, lens rows, lens cols), cropped to the lenses the
  volume images onto (:func:`volume_crop`). ``orientation = "sensor"`` keeps the raw image's axes
  (col grows with +x on the MLA, i.e. -x in object space, M < 0); ``"object"`` flips both lens
  axes so that col grows with object +x and row with object +y, like the voxel targets
  (:mod:`lftrain.data.targets`).

**Interpolation** is bilinear (``interpolation = "nearest"`` for comparison): the sub-image pitch
is 18.25 px, not a whole number, so the sample points drift through every sub-pixel phase; a
bilinear sample is exact for light fields linear in (u, v) between pixel centres, continuous in the
centre positions (a calibration error of 0.01 px moves a value by at most 1 % of a pixel-to-pixel
step) and costs two taps per axis. Its error on exact particle images is measured in
``docs/decode.md``. The taps and weights are computed once per (grid, crop, views, orientation,
interpolation) and cached (:func:`decoder_for`). On an axis-aligned grid the gather is separable
(columns, then rows), so a 3001^2 image decodes in ~30 ms on 2 CPU cores (numpy); a rotated grid
(or one with a per-lens residual) takes a 2-D gather of 4 taps per sample (1 for nearest) with the
same per-axis weights, ~3x slower (``python -m benchmarks.decode``). A batch decodes on any torch
device (:meth:`Decoder.torch`).
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from lfsim.camera.grids import sensor_shape
from lfsim.common.finite import nonfinite
from lfsim.common.io import hdf5_bytes, write_bytes
from lfsim.common.units import um_to_mm

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from lfsim.camera.config import Config
    from lfsim.camera.optics import Camera

__all__ = [
    "DecoderSettings",
    "SubimageGrid",
    "MlaFrame",
    "Decoder",
    "decoder_for",
    "volume_crop",
    "view_offsets",
    "view_aperture_points",
    "disparity_slope",
    "refocus",
    "encode_views",
    "save_views",
    "VIEWS_LAYOUT",
    "Views",
    "Orientation",
    "Interpolation",
]

Views = Literal["all", "aperture"]
Orientation = Literal["sensor", "object"]
Interpolation = Literal["bilinear", "nearest"]
_VIEWS = ("all", "aperture")
_ORIENTATIONS = ("sensor", "object")
_INTERPOLATIONS = ("bilinear", "nearest")

#: a crop of the lens grid: ((first lens along x, count), (first lens along y, count))
Crop = tuple[tuple[int, int], tuple[int, int]]

#: rows per block of the column pass (32 rows x 2538 samples = 325 kB: stays in L2; 2.6x faster
#: than one pass over the whole 26 MB block on the 2-core development machine)
_ROW_BLOCK = 32


@dataclass(frozen=True)
class DecoderSettings:
    """How a raw image is decoded (:func:`decoder_for`): part of a run's record
    (:class:`lftrain.lfdnn.run.RunRecord`), so that a run is decoded the way it was trained."""

    views: Views
    orientation: Orientation
    interpolation: Interpolation

    def __post_init__(self) -> None:
        _choice(self.views, _VIEWS, "views")
        _choice(self.orientation, _ORIENTATIONS, "orientation")
        _choice(self.interpolation, _INTERPOLATIONS, "interpolation")


def _choice(value: str, allowed: tuple[str, ...], name: str) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)} (got {value!r})")
    return value


@dataclass(frozen=True, eq=False)
class SubimageGrid:
    """Where the sub-images lie on the sensor: a rotated lattice plus an optional per-lens
    residual (the shared centre model of the decoder and :mod:`lftrain.data.calibrate`).

    Lens (kx, ky) (0-based, kx along x; n = ``lenses``) has its sub-image centre at

        c(kx, ky) = centre_px + R(rotation_deg) @ (pitch_px[0] (kx - (nx - 1)/2),
                                                   pitch_px[1] (ky - (ny - 1)/2))
                    + residual_px[ky, kx]

    in pixel-index coordinates (x, y) = (col, row) px, pixel (row, col) centred at (col, row);
    ``R(t) = [[cos t, -sin t], [sin t, cos t]]`` acts on (x, y), turning +x towards +y: the
    convention of ``[mla] rotation_deg`` and :func:`lfsim.camera.grids.lens_centres_px`
    (``docs/conventions.md``, "Misaligned MLA"). :meth:`lens_centres_px` evaluates it.

    Attributes:
        pitch_px: sub-image pitch along the lattice's two axes (px); p_m (s_i + s_mu) / s_i / p_x
            from the optics.
        centre_px: (x, y) position of the sub-image centre of the central lens
            ((nx - 1)/2, (ny - 1)/2) of the lattice (px). An MLA offset is included: the offset
            (mm) times (s_i + s_mu) / s_i / p_x.
        lenses: lenses along x and y (nx, ny).
        pixels: sensor pixels (cols, rows).
        diameter_px: sub-image diameter (px); D s_mu / s_i / p_x from the optics.
        views_per_axis: n_p, views per axis (paper Eq. 8); ``floor(diameter_px)`` by default.
        rotation_deg: the lattice's rotation against the sensor (degrees, +x towards +y).
        residual_px: None, or (ny, nx, 2) float64 per-lens corrections (col, row) px, e.g. a
            calibration's lens-distortion field; stored as a read-only copy.

    The grid is frozen, compared by value and hashable (:func:`decoder_for` caches on it; the
    residual enters by its bytes). :attr:`is_axis_aligned` grids (no rotation, no residual) are
    separable per axis (:meth:`centres_px`) and decode on the separable fast path.
    """

    pitch_px: tuple[float, float]
    centre_px: tuple[float, float]
    lenses: tuple[int, int]
    pixels: tuple[int, int]
    diameter_px: float
    views_per_axis: int = 0
    rotation_deg: float = 0.0
    residual_px: np.ndarray | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("pitch_px", "centre_px", "lenses", "pixels"):
            try:
                if len(getattr(self, name)) != 2:
                    raise TypeError
            except TypeError:
                raise ValueError(f"{name} must have two values (x, y)") from None
        set_(self, "pitch_px", tuple(float(v) for v in self.pitch_px))
        set_(self, "centre_px", tuple(float(v) for v in self.centre_px))
        set_(self, "lenses", tuple(int(v) for v in self.lenses))
        set_(self, "pixels", tuple(int(v) for v in self.pixels))
        set_(self, "diameter_px", float(self.diameter_px))
        set_(self, "rotation_deg", float(self.rotation_deg) + 0.0)  # -0.0 -> 0.0
        if not all(math.isfinite(v) and v > 0 for v in self.pitch_px):
            raise ValueError(f"pitch_px must be finite and > 0 (got {self.pitch_px})")
        if not all(math.isfinite(v) for v in self.centre_px):
            raise ValueError(f"centre_px must be finite (got {self.centre_px})")
        if min(self.lenses) < 1 or min(self.pixels) < 1:
            raise ValueError(f"lenses and pixels must be >= 1 (got {self.lenses}, {self.pixels})")
        if not (math.isfinite(self.diameter_px) and self.diameter_px >= 1):
            raise ValueError(f"diameter_px must be finite and >= 1 (got {self.diameter_px})")
        if not (math.isfinite(self.rotation_deg) and abs(self.rotation_deg) <= 45.0):
            raise ValueError(
                f"rotation_deg must be finite and within +-45 degrees (got {self.rotation_deg})"
            )
        if self.residual_px is not None:
            nx, ny = self.lenses
            try:
                res = np.array(self.residual_px, dtype=np.float64)  # a copy, never a view
            except (TypeError, ValueError) as e:
                raise ValueError(
                    f"residual_px must be an (ny, nx, 2) array of numbers: {e}"
                ) from None
            if res.shape != (ny, nx, 2):
                raise ValueError(
                    f"residual_px must have shape (ny, nx, 2) = ({ny}, {nx}, 2) for "
                    f"{nx} x {ny} lenses (got {res.shape})"
                )
            why = nonfinite(res)
            if why:  # the index is (ky, kx, axis)
                raise ValueError(f"residual_px must be finite: {why}, index (ky, kx, axis)")
            res.setflags(write=False)
            set_(self, "residual_px", res)
        n_p = self.views_per_axis or int(math.floor(self.diameter_px + 1e-9))
        if not 1 <= n_p <= math.ceil(max(self.pitch_px)):
            raise ValueError(
                f"views_per_axis must lie in [1, {math.ceil(max(self.pitch_px))}] (got {n_p})"
            )
        set_(self, "views_per_axis", int(n_p))

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling (e.g. in a DataLoader worker) keeps the residual read-only."""
        self.__dict__.update(state)
        if self.residual_px is not None:
            self.residual_px.setflags(write=False)

    # value semantics (the residual is an array): compared and hashed by value
    def _key(self) -> tuple[Any, ...]:
        res = None if self.residual_px is None else self.residual_px.tobytes()
        return (
            self.pitch_px,
            self.centre_px,
            self.lenses,
            self.pixels,
            self.diameter_px,
            self.views_per_axis,
            self.rotation_deg,
            res,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SubimageGrid):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def is_axis_aligned(self) -> bool:
        """True when the grid is separable per axis: ``rotation_deg == 0`` and no residual."""
        return self.rotation_deg == 0.0 and self.residual_px is None

    def lens_centres_px(self) -> np.ndarray:
        """Sub-image centre of every lens, (ny, nx, 2) float64, ``[ky, kx] = (col, row)`` px
        (the class docstring's model; the layout of :func:`lfsim.camera.grids.lens_centres_px`)."""
        nx, ny = self.lenses
        if self.is_axis_aligned:  # the per-axis formula, bit for bit
            cx, cy = self.centres_px(0), self.centres_px(1)
            out = np.empty((ny, nx, 2))
            out[..., 0] = cx[None, :]
            out[..., 1] = cy[:, None]
            return out
        qx = self.pitch_px[0] * (np.arange(nx) - (nx - 1) / 2)
        qy = self.pitch_px[1] * (np.arange(ny) - (ny - 1) / 2)
        t = math.radians(self.rotation_deg)
        c, s = (1.0, 0.0) if t == 0.0 else (math.cos(t), math.sin(t))
        out = np.empty((ny, nx, 2))
        out[..., 0] = self.centre_px[0] + (c * qx[None, :] - s * qy[:, None])
        out[..., 1] = self.centre_px[1] + (s * qx[None, :] + c * qy[:, None])
        if self.residual_px is not None:
            out += self.residual_px
        return out

    def rotation_matrix(self) -> np.ndarray:
        """R(rotation_deg), (2, 2) float64, acting on (x, y) column vectors."""
        t = math.radians(self.rotation_deg)
        c, s = (1.0, 0.0) if t == 0.0 else (math.cos(t), math.sin(t))
        return np.array([[c, -s], [s, c]])

    def off_sensor(self, crop: Crop | None = None) -> str | None:
        """Why the sub-image centres of the lenses of ``crop`` (default: every lens) are not
        all on the sensor (-0.5 ... pixels - 0.5 px per axis), or None when they are. A grid
        used to decode must pass (its views would read zeros); a nominal grid that only starts
        a calibration need not."""
        c = self.lens_centres_px()  # an aligned grid's: the per-axis centres, bit for bit
        if crop is not None:
            (x0, nx), (y0, ny) = crop
            c = c[y0 : y0 + ny, x0 : x0 + nx]
        rotation = "" if self.is_axis_aligned else f", rotation_deg {self.rotation_deg:g}"
        for axis in (0, 1):
            lo, hi = float(c[..., axis].min()), float(c[..., axis].max())
            n = self.pixels[axis]
            if lo < -0.5 or hi > n - 0.5:
                return (
                    f"the sub-image centres along {'xy'[axis]} run from {lo:.2f} to {hi:.2f} px, "
                    f"off the sensor's {n} pixels (-0.5 ... {n - 0.5}): centre_px "
                    f"{self.centre_px[axis]:g}, pitch_px {self.pitch_px[axis]:g}{rotation} and "
                    f"{self.lenses[axis]} lenses do not describe this sensor"
                )
        return None

    @classmethod
    def from_camera(cls, cam: Camera) -> SubimageGrid:
        """The grid the optics predict (``docs/conventions.md``, "Grids and pixel centres",
        "Misaligned MLA"): pitch p_m (s_i + s_mu) / s_i / p_x, ``rotation_deg`` the MLA's,
        ``centre_px`` the central lens's sub-image centre (the MLA offset included), no
        residual. ``lens_centres_px()`` equals :func:`lfsim.camera.grids.lens_centres_px` of the
        camera's config (to 1e-9 px, tested)."""
        if cam.mla_rotation == 0.0:  # per axis, as before (aligned grids stay bit-identical)
            centre = [float(cam.subimage_centre((n - 1) / 2, a)) for a, n in enumerate(cam.lenses)]
            rotation_deg = 0.0
        else:
            nx, ny = cam.lenses
            centre = [float(v) for v in cam.subimage_centre_xy((nx - 1) / 2, (ny - 1) / 2)]
            rotation_deg = math.degrees(cam.mla_rotation)
        return cls(
            pitch_px=(cam.subimage_pitch / cam.pixel,) * 2,
            centre_px=tuple(
                c / cam.pixel + (n - 1) / 2 for c, n in zip(centre, cam.pixels, strict=True)
            ),
            lenses=cam.lenses,
            pixels=cam.pixels,
            diameter_px=cam.subimage_diameter / cam.pixel,
            views_per_axis=cam.views_per_axis,
            rotation_deg=rotation_deg,
        )

    def centres_px(self, axis: int) -> np.ndarray:
        """Sub-image centres of every lens along ``axis`` (0 = x, 1 = y), (lenses[axis],) px.

        Per axis: only for an :attr:`is_axis_aligned` grid (ValueError otherwise; use
        :meth:`lens_centres_px`)."""
        if not self.is_axis_aligned:
            raise ValueError(
                "SubimageGrid.centres_px: a grid with a rotation "
                f"({self.rotation_deg:g} deg) or a per-lens residual has no per-axis centres; "
                "use SubimageGrid.lens_centres_px()"
            )
        n = self.lenses[axis]
        return self.centre_px[axis] + self.pitch_px[axis] * (np.arange(n) - (n - 1) / 2)

    @property
    def radius_px(self) -> float:
        return 0.5 * self.diameter_px


@dataclass(frozen=True)
class MlaFrame:
    """The object-space frame a decoded light field is in: the MLA's (issue 13).

    With the views sampled along the lattice's axes (:class:`Decoder`), a rotated, shifted MLA
    records the light field that the aligned camera records of the world turned by
    ``-rotation_deg`` about the optical axis and shifted (the main-lens aperture is a disc, so
    turning it changes nothing). A world point p = (x, y, z) mm appears at

        p' = (R(-t) ((x, y) - p0(z)), z),   p0(z) = offset_mm / M(z) = -offset_mm (s_o + z) / s_i,

    where ``p0(z)`` is the object point at depth z that images onto the centre lens's centre
    (M(z) = -s_i / (s_o + z) < 0: the image is inverted, which turns nothing, so the angle is the
    same in object space). A network trained on the aligned camera therefore reconstructs the
    volume in the primed coordinates, on the config's voxel grid; :meth:`to_world` takes its
    positions back (``docs/conventions.md``, "Misaligned MLA"; derivation in ``docs/decode.md``).

    Attributes:
        rotation_deg: the lattice's rotation against the sensor (degrees, +x towards +y).
        offset_mm: the centre lens's position (x, y) on the MLA plane (mm).
        object_distance_mm, image_distance_mm: s_o and s_i of the main lens (mm).
    """

    rotation_deg: float
    offset_mm: tuple[float, float]
    object_distance_mm: float
    image_distance_mm: float

    @classmethod
    def from_camera(cls, cam: Camera) -> MlaFrame:
        """The frame of a camera's own (true) MLA: ``[mla] rotation_deg`` and ``offset_um``."""
        return cls(
            math.degrees(cam.mla_rotation),
            (float(cam.mla_offset[0]), float(cam.mla_offset[1])),
            float(cam.object_distance),
            float(cam.image_distance),
        )

    @classmethod
    def from_grid(cls, grid: SubimageGrid, cam: Camera) -> MlaFrame:
        """The frame a decoder of ``grid`` (e.g. a calibration) puts its views in: the grid's
        rotation, and the centre lens's MLA position from the grid's ``centre_px`` (the
        sub-image centre of an MLA point c is ``c (s_i + s_mu) / s_i / p_x + (N - 1)/2`` px, so
        ``c = (centre_px - (N - 1)/2) p_x s_i / (s_i + s_mu)``). ``cam`` gives the optics (a run
        record's camera); ``from_grid(SubimageGrid.from_camera(cam), cam)`` is
        ``from_camera(cam)``."""
        g = (cam.image_distance + cam.mla_distance) / cam.image_distance
        off = tuple(
            float((grid.centre_px[a] - (grid.pixels[a] - 1) / 2) * cam.pixel / g) for a in (0, 1)
        )
        return cls(
            grid.rotation_deg, off, float(cam.object_distance), float(cam.image_distance)
        )  # fmt: skip

    @property
    def is_identity(self) -> bool:
        """True when the MLA's frame is the world's (no rotation, no offset)."""
        return self.rotation_deg == 0.0 and self.offset_mm == (0.0, 0.0)

    def _rp0(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.shape[-1] != 3:
            raise ValueError(f"positions must be (..., 3) x, y, z mm (got shape {xyz.shape})")
        scale = -(self.object_distance_mm + xyz[..., 2]) / self.image_distance_mm  # 1 / M(z)
        p0 = np.stack([self.offset_mm[0] * scale, self.offset_mm[1] * scale], axis=-1)
        t = math.radians(self.rotation_deg)
        return xyz, p0, math.cos(t), math.sin(t)

    def to_mla(self, xyz: np.ndarray) -> np.ndarray:
        """World positions (..., 3) x, y, z mm -> the MLA's frame (same shape): p' above."""
        xyz, p0, c, s = self._rp0(xyz)
        d = xyz[..., :2] - p0
        out = xyz.copy()
        out[..., 0] = c * d[..., 0] + s * d[..., 1]
        out[..., 1] = -s * d[..., 0] + c * d[..., 1]
        return out

    def to_world(self, xyz: np.ndarray) -> np.ndarray:
        """Positions (..., 3) x, y, z mm in the MLA's frame -> the world's: ``R(t) p' + p0(z)``."""
        xyz, p0, c, s = self._rp0(xyz)
        out = xyz.copy()
        out[..., 0] = c * xyz[..., 0] - s * xyz[..., 1] + p0[..., 0]
        out[..., 1] = s * xyz[..., 0] + c * xyz[..., 1] + p0[..., 1]
        return out

    def particles_to_mla(self, particles: np.ndarray) -> np.ndarray:
        """A particle table (P, 5) with its positions in the MLA's frame (the other columns as
        they are): the truth a network trained on the aligned camera should reconstruct."""
        P = np.array(particles, dtype=np.float64).reshape(-1, 5)
        P[:, :3] = self.to_mla(P[:, :3])
        return P


# --------------------------------------------------------------------------------------------
# geometry helpers


def volume_crop(cfg: Config, lenses: tuple[int, int] | None = None) -> Crop:
    """The lenses the measurement volume images onto, centred on the axis: ((x0, nx), (y0, ny)).

    The volume spans +-size/2 and images onto +-size |M| / 2 on the MLA; the crop is the lenses
    whose cells [c_k - p/2, c_k + p/2) overlap that span, symmetric about the central lens:
    ``n = 2 floor(size |M| / (2 p) + 1/2 - 1e-9) + 1`` (141 x 141 from lens 12 on the paper
    camera). This equals :func:`lfsim.camera.optics.lens_grid` whenever that is odd; an even one
    (a volume edge through a lens centre) gets one lens more, since a crop of an even number of
    lenses cannot be centred on the axis.

    Light from particles near the volume's lateral faces reaches up to half the defocus blur
    (2.2 lenses at z = +-3.55 mm on the paper camera) beyond the crop in the outermost views; the
    crop drops it, as the paper's 141 x 141 sub-aperture images do.
    """
    pitch = um_to_mm(cfg.mla.pitch_um)
    m = abs(cfg.main_lens.magnification)
    lenses = lenses or cfg.mla.lenses
    out = []
    for axis in (0, 1):
        half = cfg.volume.size_mm[axis] * m / (2 * pitch)
        n = 2 * int(math.floor(half + 0.5 - 1e-9)) + 1
        total = lenses[axis]
        if n > total:
            raise ValueError(
                f"volume.size_mm[{axis}]: the volume images onto {n} lenses but the MLA has {total}"
            )
        out.append(((total - n) // 2, n))
    return (out[0], out[1])


def view_offsets(views_per_axis: int) -> np.ndarray:
    """Offsets (u, v) in px of the n_p^2 views from the sub-image centre, (n_p^2, 2) float64.

    View ``v = jy * n_p + jx`` has ``uv[v] = (jx - (n_p - 1) / 2, jy - (n_p - 1) / 2)``: row-major,
    x fastest, so ``views.reshape(n_p, n_p, ...)[jy, jx]`` is laid out like the sub-image itself.
    """
    n = int(views_per_axis)
    off = np.arange(n) - (n - 1) / 2
    u, v = np.meshgrid(off, off)  # v varies along rows (jy), u along columns (jx)
    return np.column_stack([u.ravel(), v.ravel()])


def view_aperture_points(cam: Camera, uv: np.ndarray) -> np.ndarray:
    """The main-lens aperture point each view sees, (V, 2) mm: ``(a, b) = -(u, v) p_x s_i / s_mu``.

    Derivation (per axis, ``docs/conventions.md`` ray transfer): a ray leaving aperture point a
    reaches MLA point x_mla in lens k with slope (x_mla - a) / s_i; the microlens (focal length
    f_m, centre c_k) and the gap s_mu put it on the sensor at
    ``x_mla (1 - s_mu/f_m) + (s_mu/f_m) c_k + s_mu (x_mla - a) / s_i``. Relative to the sub-image
    centre c_k (s_i + s_mu)/s_i the offset is ``-a s_mu / s_i + (x_mla - c_k)(1 - s_mu/f_m + s_mu/s_i)``;
    the second term is at most p_m s_mu / (2 s_i) = 0.2 um (0.04 px) on the paper camera, so
    offset u (mm) <-> a = -u s_i / s_mu. One pixel of offset is 1.375 mm of aperture there.
    """
    uv = np.asarray(uv, dtype=np.float64)
    return -uv * cam.pixel * cam.image_distance / cam.mla_distance


def disparity_slope(cam: Camera, z: Any) -> np.ndarray:
    """How far a point at depth z moves across views: lenses per pixel of view offset.

    A point at lateral u0 and depth z crosses the MLA at ``x_mla = A a + m0`` (``A = -s_i z /
    (L s_o)``, ``L = s_o + z``, :meth:`lfsim.camera.optics.Camera.axis_map`); view offset u px sees
    aperture point a = -u p_x s_i / s_mu (:func:`view_aperture_points`), so its image in that view
    sits at ``m0 - A u p_x s_i / s_mu``: linear in the view index with the slope

        d(x_mla / p_m) / du = s_i^2 z p_x / ((s_o + z) s_o s_mu p_m)   [lenses per px]

    in sensor orientation (lens index growing with +x on the MLA); negate it for
    ``orientation = "object"``. Positive for z > 0 (beyond the focal plane): 0.2398 lenses per
    view at z = 3.55 mm on the paper camera, 4.3 lenses across the 18 views.
    """
    z = np.asarray(z, dtype=np.float64)
    si, so, smu = cam.image_distance, cam.object_distance, cam.mla_distance
    return si * si * z * cam.pixel / ((so + z) * so * smu * cam.mla_pitch)


# --------------------------------------------------------------------------------------------
# the decoder


@dataclass(frozen=True)
class _Axis:
    """1-D taps of one axis: output sample s (view-major: j * K + k) reads pixels i0[s], i1[s]."""

    i0: np.ndarray  # (J*K,) intp
    i1: np.ndarray  # (J*K,) intp
    w0: np.ndarray  # (J*K,) float32
    w1: np.ndarray  # (J*K,) float32
    lo: int  # first pixel any tap reads
    hi: int  # last pixel any tap reads (inclusive)


def _axis_taps(
    centres_px: np.ndarray, offsets_px: np.ndarray, n_pixels: int, interpolation: str
) -> _Axis:
    pos = (offsets_px[:, None] + centres_px[None, :]).ravel()  # (J*K,), view-major
    if interpolation == "nearest":
        i0 = np.floor(pos + 0.5).astype(np.intp)
        w = np.zeros_like(pos)
    else:
        i0 = np.floor(pos).astype(np.intp)
        w = pos - i0
    i1 = i0 + 1
    # taps off the sensor read 0 (their weight is 0, their index clamped to the sensor)
    w0 = np.where((i0 >= 0) & (i0 < n_pixels), 1.0 - w, 0.0)
    w1 = np.where((i1 >= 0) & (i1 < n_pixels) & (w > 0), w, 0.0)
    i0c = np.clip(i0, 0, n_pixels - 1)
    i1c = np.clip(i1, 0, n_pixels - 1)
    used = np.concatenate([i0c[w0 > 0], i1c[w1 > 0]])
    lo = int(used.min()) if used.size else 0
    hi = int(used.max()) if used.size else 0
    return _Axis(
        i0=i0c - lo,
        i1=i1c - lo,
        w0=w0.astype(np.float32),
        w1=w1.astype(np.float32),
        lo=lo,
        hi=hi,
    )


@dataclass(frozen=True)
class _Taps2D:
    """2-D taps of a non-separable grid (rotated, or with a per-lens residual): output sample s
    (view-major over the selected views, then lens row, lens col) reads the flat footprint
    pixels ``base[s] + offsets[t]`` with weight ``w[t, s]``, t = 0..3 for (row, col) +
    (0, 0), (0, 1), (1, 0), (1, 1); nearest has the one tap t = 0."""

    base: np.ndarray  # (S,) int32: flat index (row - rows[0]) * width + (col - cols[0])
    w: np.ndarray  # (4, S) float32 (nearest: (1, S))
    rows: tuple[int, int]  # first and last raw row of the footprint (inclusive)
    cols: tuple[int, int]  # first and last raw col of the footprint (inclusive)

    @property
    def width(self) -> int:
        return self.cols[1] - self.cols[0] + 1

    @property
    def offsets(self) -> tuple[int, ...]:
        """Flat offsets of the taps from ``base``."""
        w = self.width
        return (0,) if self.w.shape[0] == 1 else (0, 1, w, w + 1)


def _tap_pair(pos: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear taps of 1-D positions ``pos`` (px) on ``n >= 2`` pixels: (i0, w0, w1) for the
    pixels i0 and i0 + 1, both on the sensor. The weights are :func:`_axis_taps`'s (1 - f, f;
    a tap off the sensor weighs 0); where one of the two taps is off the sensor the pair is
    moved inwards by one pixel and the weight of the tap that stays moves with it."""
    i0 = np.floor(pos).astype(np.int64)
    f = pos - i0
    w0 = np.where((i0 >= 0) & (i0 < n), 1.0 - f, 0.0)
    w1 = np.where((i0 + 1 >= 0) & (i0 + 1 < n) & (f > 0), f, 0.0)
    left = i0 == -1  # pixel i0 off, pixel 0 on: read (0, 1) with weights (w1, 0)
    right = i0 == n - 1  # pixel n off: read (n - 2, n - 1) with weights (0, w0)
    w0, w1 = (
        np.where(left, w1, np.where(right, 0.0, w0)),
        np.where(left, 0.0, np.where(right, w0, w1)),
    )
    i0 = np.where(left, 0, np.where(right, n - 2, i0))
    off = (i0 < 0) | (i0 > n - 2)  # both pixels off the sensor: weight 0, any index
    return np.where(off, 0, i0), np.where(off, 0.0, w0), np.where(off, 0.0, w1)


def _taps_2d(
    centres_px: np.ndarray, offsets_px: np.ndarray, pixels: tuple[int, int], interpolation: str
) -> _Taps2D:
    """Taps of the sample points ``centres_px[None] + offsets_px[:, None]`` (sample s = view
    j, then lens: ``centres_px`` (K, 2), ``offsets_px`` (J, 2), (col, row) px) on a sensor of
    ``pixels`` (cols, rows): bilinear (4 taps: per axis the weights of the separable path, so
    an aligned grid decodes to the same values) or nearest (1 tap); taps off the sensor weigh 0.
    Built a few views at a time (the paper camera's 6.4 M samples would otherwise need ~1 GB of
    float64 temporaries)."""
    cols, rows = pixels
    nearest = interpolation == "nearest"
    if not nearest and min(cols, rows) < 2:
        raise ValueError("bilinear decoding of a non-aligned grid needs >= 2 pixels per axis")
    K, J = centres_px.shape[0], offsets_px.shape[0]
    ix = np.empty(J * K, dtype=np.int32)
    iy = np.empty(J * K, dtype=np.int32)
    w = np.empty((1 if nearest else 4, J * K), dtype=np.float32)
    on = np.empty(J * K, dtype=bool)
    step = max(1, _GATHER_CHUNK * 8 // K)  # views per pass
    for j0 in range(0, J, step):
        sl = slice(j0 * K, min(J, j0 + step) * K)
        pts = (offsets_px[j0 : j0 + step, None, :] + centres_px[None, :, :]).reshape(-1, 2)
        x, y = pts[:, 0], pts[:, 1]
        if nearest:
            cx, cy = np.floor(x + 0.5), np.floor(y + 0.5)
            ok = (cx >= 0) & (cx < cols) & (cy >= 0) & (cy < rows)
            w[0, sl] = ok
            on[sl] = ok
        else:
            cx, wx0, wx1 = _tap_pair(x, cols)
            cy, wy0, wy1 = _tap_pair(y, rows)
            w[0, sl], w[1, sl], w[2, sl], w[3, sl] = wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1
            on[sl] = ((wx0 > 0) | (wx1 > 0)) & ((wy0 > 0) | (wy1 > 0))
        ix[sl] = np.clip(cx, -1, cols)  # weight-0 taps may lie anywhere: clipped below
        iy[sl] = np.clip(cy, -1, rows)
    span = 0 if nearest else 1  # the footprint holds each tap (and the pixel after it)
    if on.any():
        r_lo, r_hi = int(iy[on].min()), int(iy[on].max()) + span
        c_lo, c_hi = int(ix[on].min()), int(ix[on].max()) + span
    else:
        r_lo, r_hi, c_lo, c_hi = 0, min(span, rows - 1), 0, min(span, cols - 1)
    np.clip(ix, c_lo, c_hi - span, out=ix)  # taps of weight 0: any index inside the footprint
    np.clip(iy, r_lo, r_hi - span, out=iy)
    width = c_hi - c_lo + 1
    iy -= r_lo
    iy *= width
    ix -= c_lo
    iy += ix
    return _Taps2D(base=iy, w=w, rows=(r_lo, r_hi), cols=(c_lo, c_hi))


#: samples per chunk of the 2-D gather (4 taps x 8192 samples x 4 bytes = 128 kB: stays in L2)
_GATHER_CHUNK = 8192


class Decoder:
    """Decodes raw images of one sub-image grid into sub-aperture stacks (paper Eq. 7-8).

    Build it with :func:`decoder_for` (cached). Call it on a numpy image, or use :meth:`torch`
    on a tensor of any device.

    Attributes:
        grid: the :class:`SubimageGrid`.
        crop: ((x0, nx), (y0, ny)): the lenses decoded (MLA lens indices).
        uv: (V, 2) float64, each view's offset (u, v) from the sub-image centre, px.
        view_index: (V, 2) int, (jx, jy) of each view on the n_p x n_p grid.
        lens_x, lens_y: (nx,), (ny,) int, the MLA lens index of each output column / row.
        shape: (V, ny, nx), the output shape.
        footprint: the part of the raw image read.
    """

    def __init__(
        self,
        grid: SubimageGrid,
        crop: Crop | None = None,
        views: Views = "all",
        orientation: Orientation = "sensor",
        interpolation: Interpolation = "bilinear",
    ):
        self.grid = grid
        self.views = _choice(views, _VIEWS, "views")
        self.orientation = _choice(orientation, _ORIENTATIONS, "orientation")
        self.interpolation = _choice(interpolation, _INTERPOLATIONS, "interpolation")
        if crop is None:
            crop = ((0, grid.lenses[0]), (0, grid.lenses[1]))
        crop = (tuple(int(v) for v in crop[0]), tuple(int(v) for v in crop[1]))
        for axis, (start, count) in enumerate(crop):
            if count < 1 or start < 0 or start + count > grid.lenses[axis]:
                raise ValueError(
                    f"crop along {'xy'[axis]} ({start}, {count}) does not fit {grid.lenses[axis]} lenses"
                )
        self.crop: Crop = crop  # type: ignore[assignment]
        off = grid.off_sensor(self.crop)
        if off:
            raise ValueError(f"the decoded lenses' {off[4:]}")
        n_p = grid.views_per_axis
        offsets = np.arange(n_p) - (n_p - 1) / 2
        uv_all = view_offsets(n_p)
        if self.views == "aperture":
            keep = np.hypot(uv_all[:, 0], uv_all[:, 1]) <= grid.radius_px + 1e-9
            self._select: np.ndarray | None = np.nonzero(keep)[0]
        else:
            self._select = None
        sel = self._select if self._select is not None else np.arange(n_p * n_p)
        self.uv = uv_all[sel]
        self.view_index = np.column_stack([sel % n_p, sel // n_p])
        lens = []
        for start, count in crop:
            k = np.arange(start, start + count)
            lens.append(k[::-1] if self.orientation == "object" else k)
        self.lens_x, self.lens_y = lens
        self._ax: list[_Axis] | None = None
        self._taps: _Taps2D | None = None
        if grid.is_axis_aligned:  # separable: columns, then rows
            self._ax = [
                _axis_taps(grid.centres_px(a)[lens[a]], offsets, grid.pixels[a], self.interpolation)
                for a in (0, 1)
            ]
        else:  # sample point = c(kx, ky) + R(rotation) (u, v): a 2-D gather of the chosen views
            c = grid.lens_centres_px()[np.ix_(self.lens_y, self.lens_x)].reshape(-1, 2)
            duv = self.uv @ grid.rotation_matrix().T  # (V, 2): R (u, v)
            self._taps = _taps_2d(c, duv, grid.pixels, self.interpolation)
        self.shape = (len(sel), len(self.lens_y), len(self.lens_x))
        self._torch_cache: dict[Any, tuple[Any, ...]] = {}

    @property
    def separable(self) -> bool:
        """True on the separable fast path (an :attr:`SubimageGrid.is_axis_aligned` grid); a
        rotated grid or one with a residual decodes by a 2-D gather (4 taps per sample)."""
        return self._ax is not None

    @property
    def footprint(self) -> tuple[slice, slice]:
        """(rows, cols) slices of the raw image the decoder reads: nothing outside matters."""
        if self._ax is None:
            t = self._taps
            return slice(t.rows[0], t.rows[1] + 1), slice(t.cols[0], t.cols[1] + 1)
        ax, ay = self._ax
        return slice(ay.lo, ay.hi + 1), slice(ax.lo, ax.hi + 1)

    def __repr__(self) -> str:
        return (
            f"<Decoder {self.shape[0]} views x {self.shape[1]} x {self.shape[2]} lenses, "
            f"{self.interpolation}, {self.orientation} orientation>"
        )

    # -- numpy ------------------------------------------------------------------------------

    def _check_shape(self, shape: tuple[int, ...]) -> None:
        want = sensor_shape(self.grid.pixels)
        if tuple(shape[-2:]) != want:
            raise ValueError(
                f"raw image is {shape[-2]} x {shape[-1]} (rows x cols) but the grid's sensor is "
                f"{want[0]} x {want[1]}"
            )

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        """Decode one raw image.

        Args:
            raw: (rows, cols) array, any real dtype (computed in float32), ``raw[row, col]``.

        Returns:
            (V, ny, nx) float32 sub-aperture images: ``out[v, r, c]`` is view ``uv[v]`` of lens
            (``lens_x[c]``, ``lens_y[r]``).

        Raises:
            ValueError: a raw image of another shape, or with NaN/Inf where the decoder reads
            (:meth:`torch` does not check: a device sync per batch).
        """
        raw = np.asarray(raw)
        if raw.ndim != 2:
            raise ValueError(f"raw must be a 2-D (rows, cols) image (got shape {raw.shape})")
        self._check_shape(raw.shape)
        block = raw[self.footprint].astype(np.float32, copy=False)
        why = nonfinite(block, "pixels the decoder reads")  # NaN views would pass silently
        if why:
            raise ValueError(f"the raw image: {why}")
        if self._ax is None:
            return self._gather(block)
        ax, ay = self._ax
        n_p = self.grid.views_per_axis
        ny, nx = len(self.lens_y), len(self.lens_x)
        bilinear = self.interpolation == "bilinear"
        # columns first, (rows used, n_p * nx) view-major (jx, kx), in blocks of rows that stay
        # in cache (np.take with out= and mode="clip" writes in place; the indices are in range)
        cols = np.empty((block.shape[0], ax.i0.size), dtype=np.float32)
        tmp = np.empty((_ROW_BLOCK, ax.i0.size), dtype=np.float32)
        for r in range(0, block.shape[0], _ROW_BLOCK):
            src = block[r : r + _ROW_BLOCK]
            dst = cols[r : r + src.shape[0]]
            np.take(src, ax.i0, axis=1, out=dst, mode="clip")
            dst *= ax.w0
            if bilinear:
                t = tmp[: src.shape[0]]
                np.take(src, ax.i1, axis=1, out=t, mode="clip")
                t *= ax.w1
                dst += t
        # then rows, one view row jy at a time, written straight into (jx, row, col) order
        out = np.empty((n_p, n_p, ny, nx), dtype=np.float32)
        top = np.empty((ny, n_p * nx), dtype=np.float32)
        below = np.empty((ny, n_p * nx), dtype=np.float32)
        for jy in range(n_p):
            s = slice(jy * ny, (jy + 1) * ny)
            dst = out[jy].transpose(1, 0, 2)  # (ny, n_p, nx) view
            np.take(cols, ay.i0[s], axis=0, out=top, mode="clip")
            top *= ay.w0[s, None]
            if bilinear:
                np.take(cols, ay.i1[s], axis=0, out=below, mode="clip")
                below *= ay.w1[s, None]
                np.add(top.reshape(ny, n_p, nx), below.reshape(ny, n_p, nx), out=dst)
            else:
                dst[...] = top.reshape(ny, n_p, nx)
        out = out.reshape(n_p * n_p, ny, nx)
        return out if self._select is None else out[self._select]

    def _gather(self, block: np.ndarray) -> np.ndarray:
        """The 2-D path: ``out[s] = sum_t w[t, s] block.flat[base[s] + offsets[t]]``, in chunks
        that stay in cache (np.take of each tap into a buffer, then a multiply-add)."""
        t = self._taps
        flat = np.ascontiguousarray(block).reshape(-1)
        n = t.base.size
        out = np.empty(n, dtype=np.float32)
        m = min(n, _GATHER_CHUNK)
        tmp = np.empty(m, dtype=np.float32)
        idx = np.empty(m, dtype=np.intp)
        for a in range(0, n, _GATHER_CHUNK):
            b = min(n, a + _GATHER_CHUNK)
            dst, buf, ii = out[a:b], tmp[: b - a], idx[: b - a]
            for k, off in enumerate(t.offsets):
                np.add(t.base[a:b], off, out=ii, casting="unsafe")
                if k == 0:
                    np.take(flat, ii, out=dst, mode="clip")
                    dst *= t.w[0, a:b]
                else:
                    np.take(flat, ii, out=buf, mode="clip")
                    buf *= t.w[k, a:b]
                    dst += buf
        return out.reshape(self.shape)

    # -- torch ------------------------------------------------------------------------------

    def _torch_taps(self, device: Any, dtype: Any) -> tuple[Any, ...]:
        import torch  # heavy: torch

        key = (str(device), dtype)
        if key not in self._torch_cache and self._ax is None:
            tp = self._taps
            base = torch.as_tensor(tp.base.astype(np.int64), device=device)
            idx = torch.cat([base + off for off in tp.offsets])  # (T * S,)
            w = torch.as_tensor(tp.w, device=device).to(dtype)  # (T, S)
            self._torch_cache[key] = (idx, w)
        if key not in self._torch_cache:
            t = []
            for a in self._ax:
                t += [
                    torch.as_tensor(a.i0, dtype=torch.long, device=device),
                    torch.as_tensor(a.i1, dtype=torch.long, device=device),
                    torch.as_tensor(a.w0, device=device).to(dtype),
                    torch.as_tensor(a.w1, device=device).to(dtype),
                ]
            sel = None
            if self._select is not None:
                sel = torch.as_tensor(self._select, dtype=torch.long, device=device)
            self._torch_cache[key] = (*t, sel)
        return self._torch_cache[key]

    def torch(self, raw: torch.Tensor) -> torch.Tensor:
        """Decode a tensor of raw images on its own device (CPU or CUDA), differentiably.

        Args:
            raw: (..., rows, cols) floating tensor (float32, float16, bfloat16, float64).

        Returns:
            (..., V, ny, nx) tensor of the same dtype and device, equal to :meth:`__call__`
            up to rounding.
        """
        import torch  # heavy: torch

        if not isinstance(raw, torch.Tensor) or not raw.is_floating_point():
            raise TypeError("raw must be a floating-point torch.Tensor")
        if raw.ndim < 2:
            raise ValueError(f"raw must be (..., rows, cols) (got shape {tuple(raw.shape)})")
        self._check_shape(tuple(raw.shape))
        if self._ax is None:  # the 2-D gather: one index_select of every tap, weighted, summed
            idx, w = self._torch_taps(raw.device, raw.dtype)
            block = raw[(..., *self.footprint)]
            lead = block.shape[:-2]
            taps = block.reshape(*lead, -1).index_select(-1, idx).reshape(*lead, *w.shape)
            return (taps * w).sum(dim=-2).reshape(*lead, *self.shape)
        xi0, xi1, xw0, xw1, yi0, yi1, yw0, yw1, sel = self._torch_taps(raw.device, raw.dtype)
        ax, ay = self._ax
        n_p = self.grid.views_per_axis
        ny, nx = len(self.lens_y), len(self.lens_x)
        block = raw[..., ay.lo : ay.hi + 1, ax.lo : ax.hi + 1]
        cols = block.index_select(-1, xi0) * xw0
        if self.interpolation == "bilinear":
            cols = cols + block.index_select(-1, xi1) * xw1
        rows = cols.index_select(-2, yi0) * yw0[:, None]
        if self.interpolation == "bilinear":
            rows = rows + cols.index_select(-2, yi1) * yw1[:, None]
        lead = rows.shape[:-2]
        out = rows.reshape(*lead, n_p, ny, n_p, nx).transpose(-3, -2)
        out = out.reshape(*lead, n_p * n_p, ny, nx)
        return out if sel is None else out.index_select(-3, sel)


@functools.lru_cache(maxsize=16)
def decoder_for(
    grid: SubimageGrid,
    crop: Crop | None = None,
    views: Views = "all",
    orientation: Orientation = "sensor",
    interpolation: Interpolation = "bilinear",
) -> Decoder:
    """The :class:`Decoder` of a grid, built once per process and argument set (LRU cache)."""
    return Decoder(grid, crop, views, orientation, interpolation)


# --------------------------------------------------------------------------------------------
# the views file (``lftrain decode --out VIEWS.h5``)

#: the layout of a views file, stored in its ``layout`` attribute
VIEWS_LAYOUT = (
    "views[v, row, col]; v = jy * n_p + jx; uv[v] = (jx, jy) - (n_p - 1) / 2 "
    "px (x, y) from the sub-image centre, along the MLA lattice's axes (turned by "
    "rotation_deg from the sensor's); aperture_mm = -uv * p_x * s_i / s_mu in the same axes; "
    "lens_x[col], lens_y[row] = MLA lens indices (docs/decode.md)"
)


def save_views(
    path: str | os.PathLike[str], views: np.ndarray, decoder: Decoder, cam: Camera, **attrs: Any
) -> None:
    """Write a views file (HDF5, atomically): datasets ``views`` (float32, V x rows x cols),
    ``uv`` (V x 2, px), ``aperture_mm`` (:func:`view_aperture_points`), ``lens_x``, ``lens_y``
    (and ``residual_px``, (ny, nx, 2) px, when the grid has one); attributes: the decoder's grid
    (``pitch_px``, ``centre_px``, ``rotation_deg``, ``views_per_axis``), its
    settings (``views_selection``, ``orientation``, ``interpolation``), ``layout`` and ``attrs``
    (e.g. ``input``, ``config_toml``, ``grid``, ``calibration``). Built in memory, then
    written atomically (:func:`lfsim.common.io.write_bytes`): a full disk is an
    :class:`lfsim.common.errors.EnvironmentFailure` naming ``path``, nothing half-written."""
    g = decoder.grid

    def fill(f) -> None:
        f.create_dataset(
            "views", data=views, chunks=(1, *views.shape[1:]), compression="gzip",
            compression_opts=4,
        )  # fmt: skip
        f.create_dataset("uv", data=decoder.uv.astype(np.float32))
        f.create_dataset("aperture_mm", data=view_aperture_points(cam, decoder.uv))
        f.create_dataset("lens_x", data=decoder.lens_x)
        f.create_dataset("lens_y", data=decoder.lens_y)
        if g.residual_px is not None:
            f.create_dataset("residual_px", data=g.residual_px)
        f.attrs.update(
            {
                **attrs,
                "pitch_px": list(g.pitch_px),
                "centre_px": list(g.centre_px),
                "rotation_deg": g.rotation_deg,
                "views_per_axis": g.views_per_axis,
                "views_selection": decoder.views,
                "orientation": decoder.orientation,
                "interpolation": decoder.interpolation,
                "layout": VIEWS_LAYOUT,
            }
        )

    write_bytes(path, hdf5_bytes(fill))


# --------------------------------------------------------------------------------------------
# shift-and-add refocusing


def _shift_1d(img: np.ndarray, shift: float, axis: int) -> np.ndarray:
    """``out[k] = img[k + shift]`` along ``axis`` by linear interpolation, 0 outside."""
    n = img.shape[axis]
    pos = np.arange(n) + shift
    i0 = np.floor(pos).astype(np.intp)
    w = pos - i0
    out = np.zeros_like(img)
    for i, wt in ((i0, 1.0 - w), (i0 + 1, w)):
        ok = (i >= 0) & (i < n) & (wt > 0)
        taken = np.take(img, np.clip(i, 0, n - 1), axis=axis)
        shape = [1] * img.ndim
        shape[axis] = n
        out += taken * np.where(ok, wt, 0.0).reshape(shape).astype(img.dtype)
    return out


def refocus(views: np.ndarray, uv: np.ndarray, slope: float) -> np.ndarray:
    """Shift-and-add refocusing: the mean over views of view v shifted by ``slope * uv[v]``.

    ``out[r, c] = mean_v views[v](r + slope * v_v, c + slope * u_v)`` (bilinear in the lens grid,
    0 outside). With ``slope = disparity_slope(cam, z)`` (sensor orientation; its negative in
    object orientation) every view's image of a point at depth z is moved back onto the lens it
    crosses at ``u = 0``, so points at z come out sharp and points elsewhere blurred over
    ``|slope(z) - slope(z')| * (n_p - 1)`` lenses.

    Args:
        views: (V, ny, nx) sub-aperture stack.
        uv: (V, 2) view offsets in px (:attr:`Decoder.uv`).
        slope: lenses per px of view offset.

    Returns:
        (ny, nx) float64 refocused image.
    """
    views = np.asarray(views, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    if views.ndim != 3 or uv.shape != (views.shape[0], 2):
        raise ValueError(f"views (V, ny, nx) and uv (V, 2) do not match: {views.shape}, {uv.shape}")
    acc = np.zeros(views.shape[1:])
    for img, (u, v) in zip(views, uv, strict=True):
        acc += _shift_1d(_shift_1d(img, slope * u, axis=1), slope * v, axis=0)
    return acc / views.shape[0]


# --------------------------------------------------------------------------------------------
# the inverse, for tests: a light field written into a raw image


def encode_views(views: np.ndarray, decoder: Decoder) -> np.ndarray:
    """Write a light field into a raw image: the reference inverse of the decoder.

    Each pixel belongs to the lens of the crop whose sub-image centre is nearest (per axis: the
    sub-image cell of half-width pitch/2); its value is the light field of that lens at the
    pixel's offset from the centre, interpolated bilinearly between the view offsets (and
    extrapolated linearly beyond the outermost views). Pixels outside the crop's cells are 0.

    For a light field that is bilinear in (u, v) per lens, ``decoder(encode_views(V, decoder))``
    returns ``V`` exactly (to float32 rounding) at every view whose interpolation taps lie in the
    lens's own cell (``|u| + 1 < pitch/2`` px always does): bilinear interpolation reproduces a
    bilinear function.

    Args:
        views: (n_p^2, ny, nx) light field in the decoder's layout (``views = "all"``).
        decoder: the decoder whose grid, crop and orientation define the layout.

    Returns:
        (rows, cols) float32 raw image.
    """
    if decoder.views != "all":
        raise ValueError("encode_views needs a decoder with views='all'")
    if not decoder.grid.is_axis_aligned:
        raise ValueError("encode_views needs an axis-aligned grid (no rotation, no residual)")
    views = np.asarray(views, dtype=np.float64)
    if views.shape != decoder.shape:
        raise ValueError(f"views must have shape {decoder.shape} (got {views.shape})")
    g = decoder.grid
    n_p = g.views_per_axis
    lf = views.reshape(n_p, n_p, *views.shape[1:])  # [jy, jx, row, col]
    per_axis = []
    for axis, lens in enumerate((decoder.lens_x, decoder.lens_y)):
        n_pix, n_lens = g.pixels[axis], g.lenses[axis]
        x = np.arange(n_pix, dtype=np.float64)
        k = np.floor((x - g.centre_px[axis]) / g.pitch_px[axis] + (n_lens - 1) / 2 + 0.5)
        k = k.astype(np.intp)
        where = np.full(n_lens + 2, -1, dtype=np.intp)  # MLA lens -> output index, -1: none
        where[lens + 1] = np.arange(lens.size)
        out_idx = where[np.clip(k, -1, n_lens) + 1]
        offset = x - g.centres_px(axis)[np.clip(k, 0, n_lens - 1)]
        f = offset + (n_p - 1) / 2
        j0 = np.clip(np.floor(f), 0, max(n_p - 2, 0)).astype(np.intp)
        t = f - j0 if n_p > 1 else np.zeros_like(f)
        per_axis.append((out_idx, j0, t))
    (cx, jx0, tx), (cy, jy0, ty) = per_axis
    raw = np.zeros(sensor_shape(g.pixels))
    rows = np.nonzero(cy >= 0)[0]
    cols = np.nonzero(cx >= 0)[0]
    R, C = np.meshgrid(rows, cols, indexing="ij")
    jx1 = np.minimum(jx0 + 1, n_p - 1)
    jy1 = np.minimum(jy0 + 1, n_p - 1)
    val = np.zeros(R.shape)
    for jy, wy in ((jy0[R], 1.0 - ty[R]), (jy1[R], ty[R])):
        for jx, wx in ((jx0[C], 1.0 - tx[C]), (jx1[C], tx[C])):
            val += wy * wx * lf[jy, jx, cy[R], cx[C]]
    raw[R, C] = val
    return raw.astype(np.float32)
