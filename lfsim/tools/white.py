"""White (uniformly lit) images of a camera, for calibrating the sub-image centres.

A uniformly radiant object filling the field (a diffuser) sends the same radiance through every
aperture point to every lens, so each lens's sub-image is the image of the main-lens aperture
through that lens (paraxial, thin lenses; ``docs/conventions.md``):

* A ray from aperture point a through MLA point x_mla of lens k (centre c_k) lands on the sensor
  at ``x_mla (1 - s_mu/f_m) + (s_mu/f_m) c_k + s_mu (x_mla - a) / s_i`` (per axis). For a fixed
  x_mla the aperture disc (radius R) maps to a disc of radius ``rho = R s_mu / s_i`` (the
  sub-image diameter D s_mu / s_i: 100 um = 18.18 px on the paper camera) centred at
  ``c_k (s_i + s_mu)/s_i + (x_mla - c_k) g`` with ``g = 1 - s_mu/f_m + s_mu/s_i``.
* Averaged over the lens cell (x_mla - c_k uniform in [-p_m/2, p_m/2]^2, the light reaching a
  lens is uniform over it) the sub-image is that disc, centred at the sub-image centre
  ``c_k (s_i + s_mu)/s_i``, smeared by a square of side ``p_m g`` (0.4 um = 0.073 px on the paper
  camera: it softens the rim by 0.04 px).
* A pixel's value is the mean over the lens cell of the area of (disc ∩ pixel) over the pixel's
  area, summed over lenses: a pixel wholly inside a sub-image is 1. The mean is computed in
  closed form (:func:`white_image`), not by quadrature: the area has a square-root kink where a
  pixel edge is tangent to the disc, and a 3-point Gauss rule is still off by 3e-4 there.
  ``lens_cell=False`` gives the sharp disc instead (up to 6e-3 different at the rim).
* Nothing else is modelled: no cos^4 fall-off (<= 2 %, DESIGN.md §2) and no mechanical
  vignetting. At the MLA border the sub-images of the outermost lenses are cut by the sensor's
  edge (165 x 18.25 px = 3012 px > 3001 px on the paper camera: 5.5 px of each edge lens are
  lost), and where the MLA is smaller than the sensor the border stays dark.

* A misaligned MLA (docs/conventions.md "Misaligned MLA"): each disc sits at its lens's own
  sub-image centre (:meth:`lfsim.camera.optics.Camera.subimage_centre_xy`), exact for the sharp disc.
  The lens-cell smear is then taken aligned with the pixels rather than turned with the lens:
  against a 24 x 24-point average of exact sharp-disc images over the turned cell, the image of
  ``configs/tiny-misaligned.toml`` differs by at most 7.3e-6 of a pixel's value (quadrature
  included); the smear is centrally symmetric either way, so every sub-image's centre is
  unchanged.

When sub-images overlap (image-side f-number below the microlens one) the overlaps add and the
image is divided by its maximum; the factor is returned (``raw = flux / scale``).

``python -m lfsim white --config FILE --out WHITE.h5`` (:mod:`lfsim.cli.white`) writes the image
as dataset ``raw`` (float32, rows x cols) at the root of an HDF5 file, with the config and the
geometry as attributes (:func:`write_white`; :func:`read_white` reads it back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lfsim.camera.config import Config, to_toml
from lfsim.camera.geometry import disc_rect_bilinear
from lfsim.camera.optics import Camera
from lfsim.common.hdf5 import check_confined
from lfsim.common.io import hdf5_bytes, write_bytes

__all__ = ["white_image", "white_memory_bytes", "write_white", "read_white", "WhiteFile"]


def _axis_windows(cam: Camera, axis: int, reach_px: float):
    """Per lens along ``axis``: the pixels a sub-image can touch, as (lens, window) arrays.

    Returns (idx, lo, ok): pixel indices (n_lens, W), the pixel's lower edge relative to the
    sub-image centre in px, and whether the pixel is on the sensor.
    """
    n_pix = cam.pixels[axis]
    k = np.arange(cam.lenses[axis])
    centre = np.asarray(cam.subimage_centre(k, axis)) / cam.pixel + (n_pix - 1) / 2  # px
    first = np.ceil(centre - reach_px - 0.5).astype(np.int64)
    width = int(math.ceil(2 * reach_px)) + 2
    idx = first[:, None] + np.arange(width)[None, :]
    lo = idx - 0.5 - centre[:, None]
    ok = (idx >= 0) & (idx < n_pix)
    return np.clip(idx, 0, n_pix - 1), lo, ok


def _trapezoid_pieces(lo: np.ndarray, h: float):
    """The pixel [lo, lo + 1] (px) convolved with a box of width h, over h: T(y) / h.

    ``T(y) = |[lo, lo + 1] ∩ [y - h/2, y + h/2]|`` is a trapezoid; returns its three linear
    pieces as (start, end, weight at start, weight at end), each of shape lo.shape + (3,).
    """
    if h <= 0:  # the sharp disc: T / h is the pixel's indicator
        z = np.zeros(lo.shape + (3,))
        start = np.stack([lo, lo, lo + 1], axis=-1)
        end = np.stack([lo, lo + 1, lo + 1], axis=-1)
        w = np.stack([np.zeros_like(lo), np.ones_like(lo), np.zeros_like(lo)], axis=-1)
        return start, end, w + z, w + z
    top = min(h, 1.0) / h
    b = np.stack(
        [lo - h / 2, lo + min(h, 1.0) - h / 2, lo + 1 - min(h, 1.0) + h / 2, lo + 1 + h / 2]
    )
    b = np.moveaxis(b, 0, -1)
    start, end = b[..., :-1], b[..., 1:]
    w0 = np.broadcast_to(np.array([0.0, top, top]), start.shape)
    w1 = np.broadcast_to(np.array([top, top, 0.0]), start.shape)
    return start, end, w0, w1


def white_image(
    cam: Camera, *, lens_cell: bool = True, centres_px: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """The exact white image of a camera (module docstring).

    A pixel's value is ``(1/h^2) ∫∫ [pixel] [lens-cell smear] [disc]``: with the smear a square of
    side h, this is the integral over the disc of ``Tx(x) Ty(y) / h^2``, where T is the pixel
    convolved with the smear (a trapezoid per axis): piecewise linear, so the integral is a sum
    of closed-form first moments over disc ∩ rectangles (:func:`lfsim.camera.geometry.disc_rect_bilinear`).

    Args:
        cam: the camera.
        lens_cell: average over the lens cell (True, exact for a uniformly lit object); False
            gives the sharp disc at the sub-image centre (the rim differs by up to ~6e-3 of a
            pixel's value on the paper camera).
        centres_px: None (the camera's sub-image centres), or (ny, nx, 2) float64 centres
            (col, row) px to put the discs at instead: a lattice distorted in ways the camera
            model has not (a bowed MLA, manufacturing errors), for tests of
            :mod:`lftrain.data.calibrate`'s residual field. Rendered by the misaligned path.

    Returns:
        (raw, scale): raw (rows, cols) float32 in [0, 1], ``raw[row, col]``, a pixel wholly inside
        one sub-image = 1; and ``scale``, the lit fraction per unit of raw (1 unless sub-images
        overlap).
    """
    si, smu, fm = cam.image_distance, cam.mla_distance, cam.mla_focal_length
    rho = cam.aperture_radius * smu / si / cam.pixel  # disc radius, px
    g = 1.0 - smu / fm + smu / si
    h = cam.mla_pitch * abs(g) / cam.pixel if lens_cell else 0.0  # side of the smear, px
    reach = rho + h / 2
    if not cam.mla_aligned or centres_px is not None:
        image = _misaligned_image(cam, rho, h, reach, centres_px)
        peak = float(image.max())
        scale = peak if peak > 1.0 + 1e-6 else 1.0
        return np.clip(image / scale, 0.0, 1.0).astype(np.float32), scale
    ix, xlo, xok = _axis_windows(cam, 0, reach)
    iy, ylo, yok = _axis_windows(cam, 1, reach)
    xs, xe, xw0, xw1 = _trapezoid_pieces(xlo, h)  # (Kx, Wx, 3)
    ys, ye, yw0, yw1 = _trapezoid_pieces(ylo, h)  # (Ky, Wy, 3)
    cols, rows = cam.pixels
    image = np.zeros((rows, cols))
    r2 = rho * rho
    # the support of a pixel's weight is the pixel grown by h/2: wholly inside the disc -> 1,
    # wholly outside -> 0; only the rim needs areas
    far_x = np.maximum(np.abs(xlo - h / 2), np.abs(xlo + 1 + h / 2))
    near_x = np.maximum(0.0, np.maximum(xlo - h / 2, -(xlo + 1 + h / 2)))
    far_y = np.maximum(np.abs(ylo - h / 2), np.abs(ylo + 1 + h / 2))
    near_y = np.maximum(0.0, np.maximum(ylo - h / 2, -(ylo + 1 + h / 2)))
    for ky in range(cam.lenses[1]):
        inside = far_y[ky][:, None, None] ** 2 + far_x[None] ** 2 <= r2  # (Wy, Kx, Wx)
        outside = near_y[ky][:, None, None] ** 2 + near_x[None] ** 2 >= r2
        value = inside.astype(np.float64)
        wy, kx, wx = np.nonzero(~inside & ~outside)
        if wy.size:
            acc = np.zeros(wy.size)
            for py in range(3):
                b0, b1 = ys[ky, wy, py], ye[ky, wy, py]
                vy0, vy1 = yw0[ky, wy, py], yw1[ky, wy, py]
                for px in range(3):
                    a0, a1 = xs[kx, wx, px], xe[kx, wx, px]
                    vx0, vx1 = xw0[kx, wx, px], xw1[kx, wx, px]
                    acc += _linear_rect_integral(a0, a1, vx0, vx1, b0, b1, vy0, vy1, rho)
            value[wy, kx, wx] = acc
        value = np.where(yok[ky][:, None, None] & xok[None], value, 0.0)
        r = np.broadcast_to(iy[ky][:, None, None], value.shape)
        c = np.broadcast_to(ix[None], value.shape)
        np.add.at(image, (r.ravel(), c.ravel()), value.ravel())
    peak = float(image.max())
    # a pixel's value is a lit fraction, so it exceeds 1 only where sub-images overlap
    scale = peak if peak > 1.0 + 1e-6 else 1.0
    return np.clip(image / scale, 0.0, 1.0).astype(np.float32), scale


def _misaligned_image(
    cam: Camera, rho: float, h: float, reach: float, centres_px: np.ndarray | None = None
) -> np.ndarray:
    """:func:`white_image` of a rotated, shifted MLA (float64 flux image, rows x cols).

    Each lens's disc sits at its own sub-image centre (:meth:`Camera.subimage_centre_xy`), so
    the windows are per lens in x and y. The lens-cell smear is taken as the square of side h
    aligned with the pixels, not turned with the lens (module docstring, "misaligned MLA")."""
    cols, rows = cam.pixels
    nx, ny = cam.lenses
    kx, ky = np.meshgrid(np.arange(nx), np.arange(ny))  # (ny, nx)
    if centres_px is None:
        sx, sy = cam.subimage_centre_xy(kx, ky)
        cx = sx / cam.pixel + (cols - 1) / 2  # px, (ny, nx)
        cy = sy / cam.pixel + (rows - 1) / 2
    else:
        centres_px = np.asarray(centres_px, dtype=np.float64)
        if centres_px.shape != (ny, nx, 2):
            raise ValueError(f"centres_px must have shape ({ny}, {nx}, 2), got {centres_px.shape}")
        cx, cy = centres_px[..., 0], centres_px[..., 1]
    width = int(math.ceil(2 * reach)) + 2
    image = np.zeros((rows, cols))
    for j in range(ny):
        xi = np.ceil(cx[j] - reach - 0.5).astype(np.int64)[:, None] + np.arange(width)  # (nx, W)
        yi = np.ceil(cy[j] - reach - 0.5).astype(np.int64)[:, None] + np.arange(width)
        xlo = xi - 0.5 - cx[j][:, None]
        ylo = yi - 0.5 - cy[j][:, None]
        xs, xe, xw0, xw1 = _trapezoid_pieces(xlo, h)  # (nx, W, 3)
        ys, ye, yw0, yw1 = _trapezoid_pieces(ylo, h)
        shape = (nx, width, width)  # (lens, y window, x window)
        acc = np.zeros(shape)
        for py in range(3):
            for px in range(3):
                args = [
                    np.broadcast_to(v[:, None, :, px], shape).ravel() for v in (xs, xe, xw0, xw1)
                ] + [np.broadcast_to(v[:, :, None, py], shape).ravel() for v in (ys, ye, yw0, yw1)]
                acc += _linear_rect_integral(*args[:4], *args[4:], rho).reshape(shape)
        r = np.broadcast_to(yi[:, :, None], shape)
        c = np.broadcast_to(xi[:, None, :], shape)
        ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        np.add.at(image, (r[ok], c[ok]), acc[ok])
    return image


def white_memory_bytes(cam: Camera) -> float:
    """About the memory :func:`white_image` needs (bytes): the float64 image, its clipped and
    float32 copies, and the per-row work arrays."""
    cols, rows = cam.pixels
    return 4 * 8.0 * rows * cols + 64e6


def _linear_rect_integral(a0, a1, wa0, wa1, b0, b1, wb0, wb1, R):
    """∫ over disc(R) ∩ [a0, a1] x [b0, b1] of wx(a) wy(b), each weight linear between its ends."""
    out = np.zeros(np.shape(a0))
    ok = (a1 > a0) & (b1 > b0)
    far = np.maximum(np.abs(a0), np.abs(a1)) ** 2 + np.maximum(np.abs(b0), np.abs(b1)) ** 2
    near = np.maximum(0.0, np.maximum(a0, -a1)) ** 2 + np.maximum(0.0, np.maximum(b0, -b1)) ** 2
    # a rectangle wholly inside the disc integrates to the product of the 1-D integrals
    whole = ok & (far <= R * R)
    out[whole] = (
        0.5 * (wa0 + wa1)[whole] * (a1 - a0)[whole] * 0.5 * (wb0 + wb1)[whole] * (b1 - b0)[whole]
    )
    cut = np.nonzero(ok & ~whole & (near < R * R))[0]
    if not cut.size:
        return out
    a0, a1, wa0, wa1 = a0[cut], a1[cut], wa0[cut], wa1[cut]
    b0, b1, wb0, wb1 = b0[cut], b1[cut], wb0[cut], wb1[cut]
    xm, ym = 0.5 * (wa0 + wa1), 0.5 * (wb0 + wb1)
    qx, qy = (wa1 - wa0) / (a1 - a0), (wb1 - wb0) / (b1 - b0)
    # ∫ (xm + qx (a - am)) (ym + qy (b - bm)), as in lfsim.renderers.analytic.contributions
    out[cut] = np.maximum(disc_rect_bilinear(a0, a1, b0, b1, R, xm, qx, ym, qy), 0.0)
    return out


# --------------------------------------------------------------------------------------------
# white.h5: written and read here


@dataclass(frozen=True)
class WhiteFile:
    """A ``white.h5`` read back (:func:`write_white`)."""

    raw: np.ndarray  # (rows, cols) float32 in [0, 1], raw[row, col]
    raw_scale: float  # lit fraction per unit of raw (1 unless sub-images overlap)
    lens_cell: bool  # averaged over the lens cell (False: the sharp disc)
    config_toml: str  # the resolved config it was rendered for
    attrs: dict[str, Any]  # every attribute, as stored


def write_white(
    path: str | Path,
    cfg: Config,
    raw: np.ndarray,
    scale: float,
    *,
    lens_cell: bool,
    what: str = "--out",
) -> None:
    """Write a white image of ``cfg``'s camera (:func:`white_image`'s ``raw, scale``) atomically:
    dataset ``raw`` (float32, rows x cols, gzip) at the root of an HDF5 file, with the resolved
    config and the sub-image geometry as attributes (what ``lftrain calibrate`` reads).

    Through :func:`lfsim.common.io.write_bytes`: a folder at ``path`` is a
    :class:`lfsim.common.errors.BadInput`, a full disk an :class:`lfsim.common.errors.EnvironmentFailure`
    naming ``path`` (``what`` names the option in messages); nothing half-written stays."""
    cam = Camera.from_config(cfg)

    def fill(f) -> None:
        f.create_dataset(
            "raw",
            data=raw,
            chunks=(min(64, raw.shape[0]), raw.shape[1]),
            compression="gzip",
            compression_opts=4,
        )
        f.attrs.update(
            {
                "kind": "white",
                "config_toml": to_toml(cfg),
                "raw_scale": scale,
                "lens_cell": int(lens_cell),
                "subimage_pitch_px": cam.subimage_pitch / cam.pixel,
                "subimage_diameter_px": cam.subimage_diameter / cam.pixel,
            }
        )

    # built in memory, then written by Python: a full disk is an EnvironmentFailure naming the
    # file, never an HDF5 library left with a half-written file (which crashed the process)
    write_bytes(path, hdf5_bytes(fill), what=what)


def read_white(path: str | Path) -> WhiteFile:
    """Read a file written by :func:`write_white`."""
    with h5py.File(path, "r") as f:
        check_confined(f, path)  # BadInput: an external link, a virtual or external dataset
        raw = f["raw"][...]
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
    return WhiteFile(
        raw=raw,
        raw_scale=float(attrs["raw_scale"]),
        lens_cell=bool(attrs["lens_cell"]),
        config_toml=str(attrs["config_toml"]),
        attrs=attrs,
    )
