"""Exact sub-aperture images of ideal point particles: the reference the decoder is measured
against (a slow, readable reference beside the fast path; not used in training).

What the decoder estimates, for view (u, v) of lens k, is the light a pixel would have recorded
had it been centred exactly on the sample point ``centre_k + (u, v)`` instead of on the sensor's
pixel grid. For an ideal point at (x0, y0, z) that is closed form, like the raw image itself
(``lfsim.renderers.analytic``): per axis, the aperture points whose rays pass lens k' and land in the box
``[S - p_x/2, S + p_x/2]`` around the sample point S form an interval (the MLA and sensor
positions are affine in the aperture point: :meth:`lfsim.camera.optics.Camera.axis_map`), so the light
is ``flux * area(aperture disc ∩ rectangle) / (pi R^2)`` (:func:`lfsim.renderers.analytic.disc_rect_area`),
summed over the lenses k' whose light can reach the box (k and its two neighbours per axis).

The difference between :meth:`lftrain.data.decode.Decoder.__call__` of the exact raw image
(:func:`lfsim.renderers.analytic.render_image`) and :func:`exact_views` is then the decoder's own error:
interpolating between pixel centres instead of integrating at the sample point. With a
sub-image grid aligned to the pixels (sample points on pixel centres) it would be zero.
"""

from __future__ import annotations

import math

import numpy as np

from lfsim.camera.geometry import disc_rect_area
from lfsim.camera.optics import Camera
from lftrain.data.decode import Decoder, SubimageGrid

__all__ = ["exact_views"]


def _axis_intervals(cam: Camera, axis: int, u0: float, z: float, lenses: np.ndarray, off_px):
    """Aperture intervals, per (view offset j, output lens k, neighbour dk): (lo, hi, ok)."""
    am = cam.axis_map(np.array([u0]), np.array([z]))
    A, m0 = float(am.mla_slope[0]), float(am.mla_offset[0])
    beta, sigma0, kappa = float(am.sensor_slope[0]), float(am.sensor_offset[0]), am.sensor_per_lens
    R, p, px = cam.aperture_radius, cam.mla_pitch, cam.pixel
    n = cam.lenses[axis]
    S = np.asarray(cam.subimage_centre(lenses, axis))[None, :] + np.asarray(off_px)[:, None] * px
    S = S[:, :, None]  # (J, K, 1)
    kk = lenses[None, :, None] + np.array([-1, 0, 1])[None, None, :]  # (1, K, 3)
    on_mla = (kk >= 0) & (kk < n)
    c = (kk - (n - 1) / 2) * p + cam.mla_offset[axis]  # lens centres, the MLA offset included
    # passes lens k': c - p/2 <= A a + m0 < c + p/2
    if A == 0.0:
        hit = (m0 >= c - p / 2) & (m0 < c + p / 2)
        lo1 = np.where(hit, -R, np.inf)
        hi1 = np.where(hit, R, -np.inf)
    else:
        t0, t1 = (c - p / 2 - m0) / A, (c + p / 2 - m0) / A
        lo1, hi1 = np.minimum(t0, t1), np.maximum(t0, t1)
    # lands in the box around the sample point: S - px/2 <= beta a + sigma0 + kappa c <= S + px/2
    s0 = (S - px / 2 - sigma0 - kappa * c) / beta
    s1 = (S + px / 2 - sigma0 - kappa * c) / beta
    lo = np.maximum(np.maximum(lo1, np.minimum(s0, s1)), -R)
    hi = np.minimum(np.minimum(hi1, np.maximum(s0, s1)), R)
    ok = (hi > lo) & on_mla
    return lo, hi, ok


def exact_views(cam: Camera, particles: np.ndarray, decoder: Decoder) -> np.ndarray:
    """Exact sub-aperture images of ideal points, in the decoder's layout.

    Args:
        cam: the camera; the decoder's grid must be its geometry
            (:meth:`SubimageGrid.from_camera`). An MLA offset is handled exactly; a rotated MLA
            is refused (ValueError): the closed form is per axis.
        particles: (P, 5) table with diameter 0 (ideal points): x_mm, y_mm, z_mm, 0, flux.
        decoder: defines the views, crop and orientation.

    Returns:
        (V, ny, nx) float64 in the raw image's units (flux per pixel area, as
        :func:`lfsim.renderers.analytic.render_image` gives before normalisation).
    """
    if cam.mla_rotation != 0.0:
        raise ValueError(
            "exact_views: the closed form is per axis and a rotated MLA (mla.rotation_deg "
            f"{math.degrees(cam.mla_rotation):g}) is not separable; it handles aligned and "
            "shifted arrays only"
        )
    if decoder.grid != SubimageGrid.from_camera(cam):
        raise ValueError("exact_views needs a decoder on the camera's own (geometric) grid")
    P = np.atleast_2d(np.asarray(particles, dtype=np.float64))
    if P.shape[1] != 5 or np.any(P[:, 3] != 0):
        raise ValueError("exact_views takes ideal points: a (P, 5) table with diameter 0")
    n_p = decoder.grid.views_per_axis
    off = np.arange(n_p) - (n_p - 1) / 2
    R = cam.aperture_radius
    ny, nx = len(decoder.lens_y), len(decoder.lens_x)
    out = np.zeros((n_p, n_p, ny, nx))
    for x0, y0, z, _, flux in P:
        lx, hx, okx = _axis_intervals(cam, 0, x0, z, decoder.lens_x, off)
        ly, hy, oky = _axis_intervals(cam, 1, y0, z, decoder.lens_y, off)
        jx, kx, dx = np.nonzero(okx)
        jy, ky, dy = np.nonzero(oky)
        if not (jx.size and jy.size):
            continue
        a0, a1 = lx[jx, kx, dx], hx[jx, kx, dx]
        b0, b1 = ly[jy, ky, dy], hy[jy, ky, dy]
        area = disc_rect_area(a0[None, :], a1[None, :], b0[:, None], b1[:, None], R)
        vals = area * (flux / (math.pi * R * R))
        np.add.at(out, (jy[:, None], jx[None, :], ky[:, None], kx[None, :]), vals)
    out = out.reshape(n_p * n_p, ny, nx)
    sel = decoder.view_index[:, 1] * n_p + decoder.view_index[:, 0]
    return out[sel]
