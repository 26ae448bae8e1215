"""The exact analytic ray tracer: geometric image of a particle field by area integration.

The independent reference every renderer is checked against (``docs/analytic.md``).

For a point source and a fixed lens k, the MLA position and the sensor position are affine in the
aperture point (a, b), separately per axis (:meth:`lfsim.camera.optics.Camera.axis_map`).  The aperture
points that pass lens (k, l) and land in pixel (i, j) therefore form an axis-aligned rectangle,
and the pixel's irradiance is the area of (aperture disc ∩ rectangle) / (pi R^2), times the
particle's flux: closed form, no Monte Carlo noise.

Finite particle size.  A particle of diameter d is a uniformly bright, axis-aligned square of the
same area (side d sqrt(pi) / 2), which keeps the problem separable per axis.  Its extent moves a
ray's MLA crossing by ``mla_per_object`` (about -1 mm/mm), so the lens a ray passes becomes a
*fraction* phi_k(a) that ramps linearly from 0 to 1 across each lens edge, and the pixel value is
the integral of phi_k(a) phi_l(b) over disc ∩ rectangle: a first-moment integral, also closed form
(:func:`lfsim.camera.geometry.disc_rect_bilinear`).  This makes the image continuous as a particle
crosses a lens edge, at focus too.  What the particle's extent does on the *sensor* is
neglected: it moves a ray there by ``s_mu / L`` per mm (0.004), at most 0.02 um = 0.003 px for
a 10 um particle.

Speed (``docs/analytic.md``, "How the pairs are evaluated"): rectangles wholly inside the
aperture are the product of their segments' integrals and are found without a test per pair;
only those cut by the rim use the closed form, with its roots and arcsines taken once per
segment end (:func:`lfsim.camera.geometry.linear_corner_integral`).

Every length is in mm; arrays are float64.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from lfsim.camera.geometry import (
    linear_corner_integral,
    linear_corner_terms_x,
    linear_corner_terms_y,
    particle_square_side,
)
from lfsim.camera.optics import Camera
from lfsim.common.sysinfo import default_threads
from lfsim.fields.particles import DIAMETER, INTENSITY, X, Y, Z
from lfsim.renderers import forkpool

__all__ = [
    "Contributions",
    "RenderStats",
    "Psf",
    "contributions",
    "render_image",
    "render_psf",
]


# --------------------------------------------------------------------------------------------
# per-axis segments


def _ragged(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(parent, local) for every element of the ragged ranges ``range(counts[i])``."""
    counts = np.asarray(counts, dtype=np.int64)
    parent = np.repeat(np.arange(counts.size), counts)
    starts = np.cumsum(counts) - counts
    local = np.arange(parent.size) - np.repeat(starts, counts)
    return parent, local


@dataclass
class _Segments:
    """1-D pieces of the aperture along one axis: for particle ``pid``, aperture coordinates in
    [lo, hi] pass one lens and land in pixel ``pix`` (column or row, may lie off the sensor),
    weighted by the lens fraction, linear from ``w_lo`` at ``lo`` to ``w_hi`` at ``hi``."""

    pid: np.ndarray
    pix: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    w_lo: np.ndarray
    w_hi: np.ndarray


def _lens_pieces(cam: Camera, axis: int, A, m0, w):
    """Pieces of the aperture (one axis of the MLA's own frame) that pass one lens.

    ``A`` and ``m0``: the MLA position along the axis of the lens lattice is ``A a + m0`` (mm,
    ``A`` already 0-guarded); ``w``: half-width of the particle's image on the MLA. Returns
    (pid, c, lo, hi, w_lo, w_hi): the particle, the lens's lattice centre (mm, no offset), the
    piece [lo, hi] in aperture coordinates (clipped to [-R, R]) and the lens fraction at its ends.
    """
    R = cam.aperture_radius
    p = cam.mla_pitch
    n = cam.lenses[axis]
    k_lo, k_hi, none = _lens_range(cam, axis, A, m0, w)
    count = np.where(none, 0, k_hi - k_lo + 1)
    pid, local = _ragged(count)
    k = k_lo[pid] + local
    c = (k - (n - 1) / 2) * p
    A_r, m0_r, w_r = A[pid], m0[pid], w[pid]

    # three pieces in MLA coordinates: ramp up [e0, e1], plateau [e1, e2], ramp down [e2, e3]
    # (2 w <= p: config validation keeps a particle's image smaller than a lens)
    e = np.stack(
        [c - 0.5 * p - w_r, c - 0.5 * p + w_r, c + 0.5 * p - w_r, c + 0.5 * p + w_r], axis=1
    )
    t = (e - m0_r[:, None]) / A_r[:, None]  # the same breakpoints in aperture coordinates
    lo = np.clip(np.minimum(t[:, :-1], t[:, 1:]), -R, R)  # (rows, 3)
    hi = np.clip(np.maximum(t[:, :-1], t[:, 1:]), -R, R)
    keep = hi > lo
    rows, piece = np.nonzero(keep)
    lo, hi = lo[rows, piece], hi[rows, piece]
    A_s, m0_s, w_s, e_s = A_r[rows], m0_r[rows], w_r[rows], e[rows]
    two_w = np.where(w_s > 0, 2.0 * w_s, 1.0)

    def phi(a):
        m = A_s * a + m0_s
        up = (m - e_s[:, 0]) / two_w
        down = (e_s[:, 3] - m) / two_w
        val = np.where(piece == 0, up, np.where(piece == 2, down, 1.0))
        return np.clip(val, 0.0, 1.0)

    return pid[rows], c[rows], lo, hi, phi(lo), phi(hi)


def _lens_range(cam: Camera, axis: int, A, m0, w):
    """(k_lo, k_hi, none): the first and last lens (int64, clipped to the array) that the light
    of a particle reaches along one axis (MLA position ``A a + m0`` for a in [-R, R], widened
    by ``w``, the half-width of its image on the MLA), and where it reaches none."""
    R, p, n = cam.aperture_radius, cam.mla_pitch, cam.lenses[axis]
    # (+ a hair, so that a lens whose edge the light only touches, e.g. a point exactly on an
    # edge at exact focus, is still visited; pieces of zero length are dropped later)
    reach = np.abs(A) * R + w + 1e-9 * p
    k_lo_raw = np.floor((m0 - reach) / p + n / 2).astype(np.int64)
    k_hi_raw = np.floor((m0 + reach) / p + n / 2).astype(np.int64)
    none = (k_hi_raw < 0) | (k_lo_raw > n - 1)
    return np.clip(k_lo_raw, 0, n - 1), np.clip(k_hi_raw, 0, n - 1), none


def _axis_map_on_mla(cam: Camera, axis: int, u0, z, half_size):
    """(am, A, m0, w) of :func:`_axis_segments`: the per-axis maps, the MLA slope guarded at
    exact focus, the MLA position relative to the lattice's centre lens, and the half-width of
    the particle's image on the MLA."""
    am = cam.axis_map(u0, z)
    # exact focus: x_mla is constant over the aperture; a vanishing slope of either sign gives the
    # same pieces (all of them outside [-R, R] but the one holding m0)
    A = np.where(am.mla_slope == 0.0, 1e-300, am.mla_slope)
    off = cam.mla_offset[axis]
    # the lattice of a shifted MLA: positions relative to its centre lens
    m0 = am.mla_offset - off if off != 0.0 else am.mla_offset
    w = np.abs(am.mla_per_object) * half_size  # half-width of the particle's image on the MLA
    return am, A, m0, w


def _axis_segments(cam: Camera, axis: int, u0, z, half_size) -> _Segments:
    """Pieces of the aperture along one axis of an unrotated MLA, split by lens and pixel."""
    am, A, m0, w = _axis_map_on_mla(cam, axis, u0, z, half_size)
    off = cam.mla_offset[axis]
    seg_pid, c_s, lo, hi, w_lo, w_hi = _lens_pieces(cam, axis, A, m0, w)
    if off != 0.0:
        c_s = c_s + off

    # split each piece by pixel
    beta = am.sensor_slope[seg_pid]
    sigma = am.sensor_offset[seg_pid] + am.sensor_per_lens * c_s
    s_lo, s_hi = beta * lo + sigma, beta * hi + sigma
    q_lo = cam.pixel_index(np.minimum(s_lo, s_hi), axis)
    q_hi = cam.pixel_index(np.maximum(s_lo, s_hi), axis)
    par, loc = _ragged(q_hi - q_lo + 1)
    pix = q_lo[par] + loc
    edge = (pix - cam.pixels[axis] / 2) * cam.pixel
    # per piece, gathered once per segment below: the pixel edges' aperture coordinates are
    # (edge - sigma) / beta and (edge + pixel - sigma) / beta; the lens fraction is linear
    flat = beta == 0.0
    if flat.any():
        # beta = 0: the piece lands at one sensor position whatever the aperture point (a point
        # on the main lens's front focal plane, z = f - s_o: its light leaves the lens
        # collimated and each microlens focuses it onto the sensor): the whole piece falls into
        # its one pixel
        b = np.where(flat, 1.0, beta)[par]
        ta = np.where(flat[par], -np.inf, (edge - sigma[par]) / b)
        tb = np.where(flat[par], np.inf, (edge + cam.pixel - sigma[par]) / b)
    else:
        b = beta[par]
        d = edge - sigma[par]
        ta = d / b
        tb = (d + cam.pixel) / b
    plo, phi_ = lo[par], hi[par]
    new_lo = np.maximum(np.minimum(ta, tb), plo)
    new_hi = np.minimum(np.maximum(ta, tb), phi_)
    ok = new_hi > new_lo
    if not ok.all():
        keep = np.flatnonzero(ok)
        par, pix, new_lo, new_hi, plo = (v.take(keep) for v in (par, pix, new_lo, new_hi, plo))
    slope = ((w_hi - w_lo) / (hi - lo))[par]
    w0 = w_lo[par]
    return _Segments(
        pid=seg_pid[par],
        pix=pix,
        lo=new_lo,
        hi=new_hi,
        w_lo=w0 + slope * (new_lo - plo),
        w_hi=w0 + slope * (new_hi - plo),
    )


# --------------------------------------------------------------------------------------------
# 2-D pairs of an aligned MLA
#
# Every (x-segment, y-segment) pair of one particle is a rectangle of the aperture that sends
# its light through one lens into one pixel. Three kinds, told apart by the segments' nearest
# and farthest squared distances to the optical axis (near, far; per segment):
#   inside  far_x + far_y <= R^2: the rectangle lies in the aperture disc; its integral is the
#           product of the two segments' own integrals (no per-pair test, no trigonometry);
#   rim     near_x + near_y < R^2 < far_x + far_y: cut by the rim, the closed form of
#           lfsim.camera.geometry.linear_corner_integral (its roots and arcsines once per segment end);
#   dead    near_x + near_y >= R^2: outside the aperture, no light.
# The y-segments of each particle are sorted by far_y, so that for one x-segment the inside
# y-segments are a prefix of that order: one searchsorted per x-segment finds it, and only the
# pairs beyond it are tested (near) and evaluated. Segments and their per-end terms are computed
# per block of particles; the pairs, ~620 per particle at the paper's 10 um and z within
# +-3.55 mm, in batches of particles small enough for the CPU's caches.


@dataclass
class _Pairs:
    """The live pairs of a batch of particles (indices into its :class:`_AlignedField`'s
    segments, the y ones in its sorted order), values in the particle table's flux units
    (intensity / (pi R^2) folded in, clamped at 0), in two groups: inside the aperture,
    ``n_in[i]`` pairs for x-segment x0 + i in order (y-segments ``iy_in``), and cut by its rim
    (``jx``, ``jy``)."""

    x0: int
    n_in: np.ndarray
    iy_in: np.ndarray
    value_in: np.ndarray
    jx: np.ndarray
    jy: np.ndarray
    value_rim: np.ndarray

    @property
    def ix_in(self) -> np.ndarray:
        return np.repeat(np.arange(self.x0, self.x0 + self.n_in.size), self.n_in)

    @property
    def evaluations(self) -> int:
        return int(self.iy_in.size + self.jy.size)


@dataclass
class _Scatter:
    """A batch's light for the image: ``parts`` of (flat pixel index, value) on the sensor, in
    flux units; where the rest went; the rectangle integrals evaluated."""

    parts: list[tuple[np.ndarray, np.ndarray]]
    on_sensor: float
    off_sensor: float
    evaluations: int


def _ranges(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(parent, index) over the ragged ranges ``range(starts[i], starts[i] + counts[i])``."""
    parent = np.repeat(np.arange(counts.size), counts)
    first = np.cumsum(counts) - counts
    return parent, np.arange(parent.size) + np.repeat(starts - first, counts)


def _edge_terms(terms, R, lo, hi, w_lo, w_hi, scale=1.0) -> np.ndarray:
    """(6, 2 segments): the corner terms of each segment's ends for its lens fraction, linear
    from ``w_lo`` at ``lo`` to ``w_hi`` at ``hi``, times ``scale`` (alpha + q t): columns
    0 .. n-1 the lo ends, n .. 2n-1 the hi ends."""
    q = (w_hi - w_lo) / (hi - lo)
    alpha = (0.5 * (w_lo + w_hi) - q * 0.5 * (lo + hi)) * scale
    q = q * scale
    return terms(
        np.concatenate([lo, hi]), R, np.concatenate([alpha, alpha]), np.concatenate([q, q])
    )


class _AlignedField:
    """A block of particles on an aligned (unrotated) MLA: its per-axis segments and what each
    pair of them needs, per segment, computed for the whole block (fewer, longer numpy calls);
    its pairs in batches of particles (:meth:`pairs`) whose arrays fit the CPU's caches.
    x-segments in particle order; y-segments in particle order and by ``far`` within a particle
    (the key ``pid K + far``, see :meth:`pairs`). ``rows`` (r0, r1): keep only the y-segments
    that land in rows r0 .. r1 - 1 (a band of :func:`_render_bands`): the pairs of the others
    are dropped, those kept are the same pairs with the same values in the same order."""

    def __init__(self, cam: Camera, P: np.ndarray, rows: tuple[int, int] | None = None):
        R = cam.aperture_radius
        R2 = R * R
        self.R2 = R2
        # K: a power of two >= 2 R^2 > far (<= R^2): the particles' ranges of keys do not mix
        self.K = 2.0 ** math.ceil(math.log2(2.0 * R2))
        n = P.shape[0]
        half = 0.5 * particle_square_side(P[:, DIAMETER])
        sx = _axis_segments(cam, 0, P[:, X], P[:, Z], half)
        sy = _axis_segments(cam, 1, P[:, Y], P[:, Z], half)

        self.x_pid, self.x_pix = sx.pid, sx.pix
        self.x_near = np.maximum(0.0, np.maximum(sx.lo, -sx.hi)) ** 2
        self.x_far = np.maximum(np.abs(sx.lo), np.abs(sx.hi)) ** 2
        # flux per aperture area, folded into the x side of every pair
        scale = (P[:, INTENSITY] / (math.pi * R2))[sx.pid]
        # a rectangle wholly inside the aperture integrates (wm + q (a - am)) (...) to
        # wm_x span_x * wm_y span_y: the first moments about its centre vanish
        self.x_value = 0.5 * (sx.w_lo + sx.w_hi) * (sx.hi - sx.lo) * scale
        self.x_terms = _edge_terms(linear_corner_terms_x, R, sx.lo, sx.hi, sx.w_lo, sx.w_hi, scale)

        key = sy.pid * self.K + np.maximum(np.abs(sy.lo), np.abs(sy.hi)) ** 2
        order = np.argsort(key, kind="stable")
        if rows is not None:  # a sub-sequence of the sorted order: still sorted
            pix = sy.pix.take(order)
            order = order.take(np.flatnonzero((pix >= rows[0]) & (pix < rows[1])))
        self.y_key = key[order]
        self.y_pix = sy.pix[order]
        lo, hi, w_lo, w_hi = sy.lo[order], sy.hi[order], sy.w_lo[order], sy.w_hi[order]
        self.y_near = np.maximum(0.0, np.maximum(lo, -hi)) ** 2
        self.y_value = 0.5 * (w_lo + w_hi) * (hi - lo)
        self.y_terms = _edge_terms(linear_corner_terms_y, R, lo, hi, w_lo, w_hi)
        # per particle (and one past the last): where its segments start
        self.x_first = np.searchsorted(self.x_pid, np.arange(n + 1))
        self.y_first = np.searchsorted(sy.pid[order], np.arange(n + 1))
        self._sensor = None  # ((rows, cols), all on the sensor, row offsets): see scatter

    def pairs(self, p0: int, p1: int) -> _Pairs:
        """The live pairs of particles p0 .. p1 - 1 of the block."""
        R2 = self.R2
        xs = slice(int(self.x_first[p0]), int(self.x_first[p1]))
        x_pid, x_far = self.x_pid[xs], self.x_far[xs]
        y_start = self.y_first[x_pid]
        y_end = self.y_first[x_pid + 1]
        # The end of each x-segment's inside prefix, far_y <= R^2 - far_x among its particle's
        # y-segments: a search for pid K + (R^2 - far_x) among the keys pid K + far_y. The sums
        # round at ~pid K 1.1e-16 (6e-11 mm^2 in a block of 512 on the paper camera, K = 512):
        # a rectangle whose corner lies that close to the rim (~ that / 2R = 2e-12 mm from it)
        # may fall on either side, where the product and the rim formula agree to ~1e-17 mm^2
        # (a pixel's rectangle is ~1 mm^2). No pair is lost or counted twice either way.
        y_in = np.searchsorted(self.y_key, x_pid * self.K + (R2 - x_far), side="right")
        y_in = np.clip(y_in, y_start, y_end)
        # (the x side by np.repeat: cheaper than a gather through the pairs' x index)
        n_in = y_in - y_start
        first = np.cumsum(n_in) - n_in
        iy_in = np.arange(int(n_in.sum())) + np.repeat(y_start - first, n_in)
        value_in = np.repeat(self.x_value[xs], n_in) * self.y_value[iy_in]

        # the pairs beyond the prefix: dead or cut by the rim
        n_out = y_end - y_in
        ix, iy = _ranges(y_in, n_out)
        ix += xs.start
        # (np.take of np.flatnonzero, not ix[live]: boolean indexing with a mask without
        # pattern is several times slower; the x side by np.repeat)
        live = np.flatnonzero(np.repeat(self.x_near[xs], n_out) + self.y_near[iy] < R2)
        jx, jy = ix.take(live), iy.take(live)
        # (6, n) each, every row contiguous: lo ends at the segment's index, hi ends n later
        x0 = np.take(self.x_terms, jx, axis=1)
        x1 = np.take(self.x_terms, jx + self.x_pid.size, axis=1)
        y0 = np.take(self.y_terms, jy, axis=1)
        y1 = np.take(self.y_terms, jy + self.y_pix.size, axis=1)
        # G(x1, y1) - G(x0, y1) - G(x1, y0) + G(x0, y0)
        rim = (
            linear_corner_integral(x1, y1)
            - linear_corner_integral(x0, y1)
            - linear_corner_integral(x1, y0)
            + linear_corner_integral(x0, y0)
        )
        value_rim = np.maximum(rim, 0.0)  # (the flux scale is in the x terms)
        return _Pairs(xs.start, n_in, iy_in, value_in, jx, jy, value_rim)

    def scatter(self, p0: int, p1: int, rows: int, cols: int) -> _Scatter:
        """The light of particles p0 .. p1 - 1 as flat pixel indices and values: a pair's
        index is its y-segment's row offset plus its x-segment's column, and a block that stays
        on the sensor (the usual case) needs no mask."""
        pr = self.pairs(p0, p1)
        total = float(pr.value_in.sum()) + float(pr.value_rim.sum())
        if self._sensor is None or self._sensor[0] != (rows, cols):  # once per block
            on = bool(
                (self.x_pix >= 0).all()
                and (self.x_pix < cols).all()
                and (self.y_pix >= 0).all()
                and (self.y_pix < rows).all()
            )
            self._sensor = ((rows, cols), on, self.y_pix * cols)
        _, on_sensor, y_off = self._sensor
        groups = [
            (np.repeat(self.x_pix[pr.x0 : pr.x0 + pr.n_in.size], pr.n_in), pr.iy_in, pr.value_in),
            (self.x_pix.take(pr.jx), pr.jy, pr.value_rim),
        ]
        if on_sensor:
            parts = [(y_off.take(iy) + col, value) for col, iy, value in groups]
            return _Scatter(parts, total, 0.0, pr.evaluations)
        parts = []
        for col, iy, value in groups:
            row = self.y_pix.take(iy)
            on = np.flatnonzero((row >= 0) & (row < rows) & (col >= 0) & (col < cols))
            parts.append((row.take(on) * cols + col.take(on), value.take(on)))
        on_sum = sum(float(v.sum()) for _, v in parts)
        return _Scatter(parts, on_sum, total - on_sum, pr.evaluations)


# --------------------------------------------------------------------------------------------
# 2-D contributions


@dataclass
class Contributions:
    """Sparse image of a batch of particles: particle ``pid`` puts ``value`` into pixel
    (``row``, ``col``); rows/cols outside the sensor are light that misses it."""

    pid: np.ndarray  # (n,) int64, index into the particle table
    row: np.ndarray  # (n,) int64
    col: np.ndarray  # (n,) int64
    value: np.ndarray  # (n,) float64, flux units of the particle table's intensity
    evaluations: int  # rectangle integrals evaluated (the tracer's unit of work)

    def on(self, shape: tuple[int, int]) -> np.ndarray:
        rows, cols = shape
        return (self.row >= 0) & (self.row < rows) & (self.col >= 0) & (self.col < cols)


def contributions(cam: Camera, particles: np.ndarray) -> Contributions:
    """Exact pixel contributions of a (small) batch of particles.

    Args:
        cam: the camera.
        particles: (P, 5) table: x_mm, y_mm, z_mm, diameter_mm, intensity (flux into the
            aperture, arbitrary units).

    Returns:
        :class:`Contributions`; the values of one particle sum to its intensity minus the light
        that misses the MLA (off-sensor entries included).
    """
    P = np.atleast_2d(np.asarray(particles, dtype=np.float64))
    if P.shape[1] != 5:
        raise ValueError(f"particle table must have 5 columns, got shape {P.shape}")
    half = 0.5 * particle_square_side(P[:, DIAMETER])
    if cam.mla_rotation != 0.0:
        return _rotated_contributions(cam, P, half)
    field = _AlignedField(cam, P)
    pairs = field.pairs(0, P.shape[0])
    ix = np.concatenate([pairs.ix_in, pairs.jx])
    iy = np.concatenate([pairs.iy_in, pairs.jy])
    return Contributions(
        pid=field.x_pid[ix],
        row=field.y_pix[iy],
        col=field.x_pix[ix],
        value=np.concatenate([pairs.value_in, pairs.value_rim]),
        evaluations=pairs.evaluations,
    )


# --------------------------------------------------------------------------------------------
# a rotated MLA (docs/analytic.md, "A rotated MLA")
#
# In the MLA's own frame (coordinates u, v: the lattice axes) the lens cells are axis-aligned
# and the aperture is the same disc (it is round), so the pieces of the aperture that pass one
# lens are rectangles in rotated aperture coordinates (u_a, v_a) = R(-theta) (a, b), exactly as
# in the aligned case (:func:`_lens_pieces`, per lattice axis). The pixels, axis-aligned on the
# sensor, are *rotated* rectangles there. A pixel's value is the integral over
# disc ∩ lens piece ∩ pixel of the lens fraction, a bilinear polynomial in (u_a, v_a); the
# region is a disc ∩ a convex polygon (two rectangles), integrated exactly by Green's theorem as
# a sum over the polygon's edges of (disc ∩ triangle(origin, edge)) (:func:`_fan_integral`).


def _clip_to_box(P, Q, lo, hi):
    """Liang-Barsky: the part [t0, t1] of segments P -> Q (..., 2) inside boxes [lo, hi] (..., 2);
    returns the clipped end points (a zero-length segment where none is inside)."""
    d = Q - P
    t0 = np.zeros(P.shape[:-1])
    t1 = np.ones(P.shape[:-1])
    for ax in (0, 1):
        dd, pp = d[..., ax], P[..., ax]
        flat = dd == 0.0
        safe = np.where(flat, 1.0, dd)
        ta = (lo[..., ax] - pp) / safe
        tb = (hi[..., ax] - pp) / safe
        enter = np.where(
            flat, np.where((pp >= lo[..., ax]) & (pp <= hi[..., ax]), 0.0, 2.0), np.minimum(ta, tb)
        )
        leave = np.where(
            flat, np.where((pp >= lo[..., ax]) & (pp <= hi[..., ax]), 1.0, -1.0), np.maximum(ta, tb)
        )
        t0 = np.maximum(t0, enter)
        t1 = np.minimum(t1, leave)
    t1 = np.maximum(t1, t0)  # empty -> zero length
    t0 = np.minimum(t0, 1.0)
    t1 = np.minimum(t1, 1.0)
    return P + t0[..., None] * d, P + t1[..., None] * d


def _poly(c, u, v):
    return c[..., 0] + c[..., 1] * u + c[..., 2] * v + c[..., 3] * u * v


def _fan_integral(P, Q, R, c):
    """∫ of c0 + c1 u + c2 v + c3 u v over disc(R) ∩ triangle(0, P, Q), signed by the
    triangle's orientation; P, Q (..., 2), c (..., 4) broadcast against P[..., 0]."""
    d = Q - P
    qa = (d * d).sum(-1)
    qb = 2.0 * (P * d).sum(-1)
    qc = (P * P).sum(-1) - R * R
    disc = qb * qb - 4.0 * qa * qc
    has = (disc > 0.0) & (qa > 0.0)
    sq = np.sqrt(np.where(has, disc, 0.0))
    den = np.where(has, 2.0 * qa, 1.0)
    t1 = np.clip(np.where(has, (-qb - sq) / den, 1.0), 0.0, 1.0)
    t2 = np.clip(np.where(has, (-qb + sq) / den, 1.0), 0.0, 1.0)
    # the ends exactly where a piece is empty: a sector between two rounded copies of a point
    # near the origin would open an arbitrary angle
    X1 = np.where((t1 <= 0.0)[..., None], P, P + t1[..., None] * d)
    X2 = np.where((t2 >= 1.0)[..., None], Q, P + t2[..., None] * d)

    def sector(A, B):  # outside the disc: the disc's sector between the rays to A and B
        ax, ay, bx, by = A[..., 0], A[..., 1], B[..., 0], B[..., 1]
        delta = np.arctan2(ax * by - ay * bx, ax * bx + ay * by)
        ra = np.hypot(ax, ay)
        rb = np.hypot(bx, by)
        ra = np.where(ra > 0, ra, 1.0)
        rb = np.where(rb > 0, rb, 1.0)
        ca, sa, cb, sb = ax / ra, ay / ra, bx / rb, by / rb
        return (
            c[..., 0] * (R * R / 2) * delta
            + c[..., 1] * (R**3 / 3) * (sb - sa)
            + c[..., 2] * (R**3 / 3) * (ca - cb)
            + c[..., 3] * (R**4 / 8) * (sb * sb - sa * sa)
        )

    def triangle(A, B):  # inside the disc: the edge-midpoint rule is exact for degree 2
        area = 0.5 * (A[..., 0] * B[..., 1] - A[..., 1] * B[..., 0])
        M = 0.5 * (A + B)
        f = _poly(c, 0.5 * A[..., 0], 0.5 * A[..., 1]) + _poly(c, 0.5 * B[..., 0], 0.5 * B[..., 1])
        return area / 3.0 * (f + _poly(c, M[..., 0], M[..., 1]))

    return sector(P, X1) + triangle(X1, X2) + sector(X2, Q)


def _rotated_contributions(cam: Camera, P: np.ndarray, half: np.ndarray) -> Contributions:
    R = cam.aperture_radius
    th = cam.mla_rotation
    cs, sn = math.cos(th), math.sin(th)
    amx = cam.axis_map(P[:, X], P[:, Z])
    amy = cam.axis_map(P[:, Y], P[:, Z])
    # A, beta and mla_per_object depend on z only: the same along x and y
    A = np.where(amx.mla_slope == 0.0, 1e-300, amx.mla_slope)
    m0u, m0v = cam.mla_frame(amx.mla_offset, amy.mla_offset)
    # the analytic tracer's particle: a square of the disc's area, here aligned with the lenses
    w = np.abs(amx.mla_per_object) * half
    pu, cu, ulo, uhi, uw0, uw1 = _lens_pieces(cam, 0, A, m0u, w)
    pv, cv, vlo, vhi, vw0, vw1 = _lens_pieces(cam, 1, A, m0v, w)

    # pair every u-piece with every v-piece of the same particle
    n_particles = P.shape[0]
    nv = np.bincount(pv, minlength=n_particles)
    v_start = np.cumsum(nv) - nv
    iu, loc = _ragged(nv[pu])
    iv = v_start[pu[iu]] + loc
    near = np.maximum(0.0, np.maximum(ulo, -uhi))[iu] ** 2
    near = near + np.maximum(0.0, np.maximum(vlo, -vhi))[iv] ** 2
    live = near < R * R
    iu, iv = iu[live], iv[live]
    pid = pu[iu]
    u0, u1, v0, v1 = ulo[iu], uhi[iu], vlo[iv], vhi[iv]
    # lens fraction (wu_m + qu (u - u_m)) (wv_m + qv (v - v_m)) -> c0 + c1 u + c2 v + c3 u v
    qu = (uw1[iu] - uw0[iu]) / (u1 - u0)
    qv = (vw1[iv] - vw0[iv]) / (v1 - v0)
    au = 0.5 * (uw0[iu] + uw1[iu]) - qu * 0.5 * (u0 + u1)
    av = 0.5 * (vw0[iv] + vw1[iv]) - qv * 0.5 * (v0 + v1)
    coef = np.stack([au * av, qu * av, au * qv, qu * qv], axis=-1)

    # the lens's centre on the MLA (rotated, shifted) and the piece's image on the sensor
    kx = np.rint(cu[iu] / cam.mla_pitch + (cam.lenses[0] - 1) / 2)
    ky = np.rint(cv[iv] / cam.mla_pitch + (cam.lenses[1] - 1) / 2)
    ckx, cky = cam.lens_centre_xy(kx, ky)
    beta = amx.sensor_slope[pid]
    if np.any(beta == 0.0):
        raise ValueError("a particle on the main lens's front focal plane (no real image)")
    sig_x = amx.sensor_offset[pid] + amx.sensor_per_lens * ckx
    sig_y = amy.sensor_offset[pid] + amy.sensor_per_lens * cky
    # the rectangle's corners in aperture coordinates (a, b) = R(theta) (u, v)
    cu4 = np.stack([u0, u1, u1, u0], axis=-1)
    cv4 = np.stack([v0, v0, v1, v1], axis=-1)
    ca4 = cs * cu4 - sn * cv4
    cb4 = sn * cu4 + cs * cv4
    sx4 = beta[:, None] * ca4 + sig_x[:, None]
    sy4 = beta[:, None] * cb4 + sig_y[:, None]
    c_lo = cam.pixel_index(sx4.min(-1), 0)
    c_hi = cam.pixel_index(sx4.max(-1), 0)
    r_lo = cam.pixel_index(sy4.min(-1), 1)
    r_hi = cam.pixel_index(sy4.max(-1), 1)
    ncol = c_hi - c_lo + 1
    par, loc = _ragged(ncol * (r_hi - r_lo + 1))
    col = c_lo[par] + loc % ncol[par]
    row = r_lo[par] + loc // ncol[par]

    # the pixel in aperture coordinates (a, b): an axis-aligned box (beta is a scalar)
    ex = (col - cam.pixels[0] / 2) * cam.pixel
    ey = (row - cam.pixels[1] / 2) * cam.pixel
    b_par = beta[par]
    ta, tb = (ex - sig_x[par]) / b_par, (ex + cam.pixel - sig_x[par]) / b_par
    sa, sb = (ey - sig_y[par]) / b_par, (ey + cam.pixel - sig_y[par]) / b_par
    box_lo = np.stack([np.minimum(ta, tb), np.minimum(sa, sb)], axis=-1)
    box_hi = np.stack([np.maximum(ta, tb), np.maximum(sa, sb)], axis=-1)
    # edges of the pixel box (counter-clockwise in (a, b), and so in (u, v)) clipped to the
    # rectangle, and the rectangle's edges clipped to the pixel box
    bx4 = np.stack([box_lo[:, 0], box_hi[:, 0], box_hi[:, 0], box_lo[:, 0]], axis=-1)
    by4 = np.stack([box_lo[:, 1], box_lo[:, 1], box_hi[:, 1], box_hi[:, 1]], axis=-1)
    bu4 = cs * bx4 + sn * by4
    bv4 = -sn * bx4 + cs * by4
    Pb = np.stack([bu4, bv4], axis=-1)  # (n, 4, 2) in (u, v)
    Qb = np.roll(Pb, -1, axis=1)
    rect_lo = np.stack([u0[par], v0[par]], axis=-1)[:, None, :]
    rect_hi = np.stack([u1[par], v1[par]], axis=-1)[:, None, :]
    Pb, Qb = _clip_to_box(
        Pb, Qb, np.broadcast_to(rect_lo, Pb.shape), np.broadcast_to(rect_hi, Pb.shape)
    )
    Pr = np.stack([ca4[par], cb4[par]], axis=-1)  # (n, 4, 2) in (a, b)
    Qr = np.roll(Pr, -1, axis=1)
    Pr, Qr = _clip_to_box(
        Pr,
        Qr,
        np.broadcast_to(box_lo[:, None, :], Pr.shape),
        np.broadcast_to(box_hi[:, None, :], Pr.shape),
    )

    def to_uv(E):
        return np.stack([cs * E[..., 0] + sn * E[..., 1], -sn * E[..., 0] + cs * E[..., 1]], -1)

    Pr, Qr = to_uv(Pr), to_uv(Qr)
    cf = coef[par][:, None, :]
    value = _fan_integral(Pb, Qb, R, cf).sum(-1) + _fan_integral(Pr, Qr, R, cf).sum(-1)
    pid = pid[par]
    value = np.maximum(value, 0.0) * (P[:, INTENSITY] / (math.pi * R * R))[pid]
    keep = value > 0.0
    return Contributions(
        pid=pid[keep],
        row=row[keep],
        col=col[keep],
        value=value[keep],
        evaluations=int(par.size),
    )


# --------------------------------------------------------------------------------------------
# images


@dataclass(frozen=True)
class RenderStats:
    """Where a render's light went, in the particle table's flux units."""

    particles: int
    flux_total: float  # sum of intensities: all light entering the aperture
    flux_on_sensor: float
    flux_off_sensor: float  # passed a lens but landed outside the sensor
    flux_off_mla: float  # reached the MLA plane outside the lens array
    evaluations: int  # rectangle integrals evaluated

    @property
    def lost_fraction(self) -> float:
        return 0.0 if self.flux_total == 0 else 1.0 - self.flux_on_sensor / self.flux_total


#: particles whose segments :func:`render_image` computes at once (:class:`_AlignedField`):
#: a few batches, so that the per-segment work runs in fewer, longer numpy calls
BATCHES_PER_BLOCK = 4


#: blocks per worker below which render_image runs in one process
BANDS_MIN_BLOCKS = 3


def _block(chunk: int) -> int:
    return chunk * BATCHES_PER_BLOCK


def _bounded_map(pool: ThreadPoolExecutor, fn, items, ahead: int) -> Iterator:
    """``pool.map(fn, items)`` in order, with at most ``ahead`` items submitted and not yet
    consumed (``pool.map`` submits them all at once and holds every result until it is read)."""
    pending = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= ahead:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def _chunks(n: int, size: int) -> Iterator[slice]:
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def _scatter_of_contributions(c: Contributions, rows: int, cols: int) -> _Scatter:
    on = c.on((rows, cols))
    value = c.value[on]
    on_sum = float(value.sum())
    return _Scatter(
        [(c.row[on] * cols + c.col[on], value)], on_sum, float(c.value[~on].sum()), c.evaluations
    )


def render_image(
    cam: Camera,
    particles: np.ndarray,
    *,
    chunk: int = 128,
    threads: int | None = None,
) -> tuple[np.ndarray, RenderStats]:
    """Exact raw image of a particle field.

    Args:
        cam: the camera.
        particles: (P, 5) table x_mm, y_mm, z_mm, diameter_mm, intensity.
        chunk: particles per batch of pairs (128: their arrays, ~30k elements, stay in the
            CPU's L2 cache); segments are computed per block of 4 batches. Memory beyond the
            image: ~13 kB per particle of a block, at most 2 blocks per worker in flight
            (paper camera: 20 MB with 1 worker).
        threads: workers; default: the CPUs. On an aligned MLA (and where ``os.fork`` exists)
            they are this process and forked ones kept for the next call
            (:mod:`lfsim.renderers.forkpool`), each adding the light of one band of rows
            (:func:`_render_bands`): numpy's many short calls hold the GIL between them, so
            threads gave no speed-up here (benchmarks/analytic.py). A rotated MLA uses threads.

    Returns:
        image (rows, cols) float64 in flux units, and :class:`RenderStats`. The image and the
        stats are the same bytes whatever ``threads``: every pixel receives its light in the
        same order (block, batch, pair), and the sums are taken in that order too. ``chunk``
        changes them by float64 rounding only.
    """
    P = np.atleast_2d(np.asarray(particles, dtype=np.float64)).reshape(-1, 5)
    cols, rows = cam.pixels
    threads = threads or default_threads()

    # Particles sorted by y: a batch then lights a narrow band of rows, which stays in the
    # CPU's caches while its light is added.
    P = P[np.argsort(P[:, Y], kind="stable")]

    def work(block: slice) -> list[_Scatter]:
        Pb = P[block]
        if cam.mla_rotation != 0.0:
            return [
                _scatter_of_contributions(contributions(cam, Pb[b]), rows, cols)
                for b in _chunks(Pb.shape[0], chunk)
            ]
        return _aligned_scatters(cam, Pb, chunk, rows, cols)

    blocks = list(_chunks(P.shape[0], _block(chunk)))
    # (bands pay a few ms of set-up and the blocks that reach two bands twice: below a few
    # blocks per worker, C = 0.1 on the paper camera, one worker is as fast)
    banded = None
    if (
        threads > 1
        and len(blocks) >= BANDS_MIN_BLOCKS * threads
        and cam.mla_rotation == 0.0
        and hasattr(os, "fork")
    ):
        banded = _render_bands(cam, P, blocks, chunk, rows, cols, threads)
    if banded is not None:
        image, per_block = banded
    else:
        image = np.zeros(rows * cols)
        per_block = []
        with ThreadPoolExecutor(max_workers=threads) as pool:
            # one thread: the blocks in this one, each added while its arrays are in the caches
            results = (
                map(work, blocks) if threads == 1 else _bounded_map(pool, work, blocks, 2 * threads)
            )
            # the light is added here, in block and batch order (np.add.at into the image: no
            # per-batch partial image to allocate)
            for scatters in results:
                for sc in scatters:
                    for idx, value in sc.parts:
                        np.add.at(image, idx, value)
                per_block.append(_block_stats(scatters))
    on_sum = off_sum = 0.0
    evals = 0
    for stats in per_block:  # in block and batch order, whoever computed them
        for on, off, n in stats:
            on_sum += on
            off_sum += off
            evals += n
    total = float(P[:, INTENSITY].sum())
    stats = RenderStats(
        particles=P.shape[0],
        flux_total=total,
        flux_on_sensor=on_sum,
        flux_off_sensor=off_sum,
        flux_off_mla=max(0.0, total - on_sum - off_sum),
        evaluations=evals,
    )
    return image.reshape(rows, cols), stats


def _aligned_scatters(cam, Pb, chunk: int, rows: int, cols: int, band=None) -> list[_Scatter]:
    """A block's light on an aligned MLA, batch by batch (``band``: only its pairs that land in
    those rows, :class:`_AlignedField`)."""
    field = _AlignedField(cam, Pb, band)
    return [field.scatter(b.start, b.stop, rows, cols) for b in _chunks(Pb.shape[0], chunk)]


def _block_stats(scatters: list[_Scatter]) -> list[tuple[float, float, int]]:
    return [(sc.on_sensor, sc.off_sensor, sc.evaluations) for sc in scatters]


def _row_bounds(cam: Camera, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): rows that each particle's light can reach on an aligned MLA, conservatively
    (a row of margin each side; hi < lo where it reaches no lens). The y-axis segments
    (:func:`_axis_segments`) are affine in the aperture coordinate b in [-R, R] and in the
    lens centre between the first and last lens it reaches, so their sensor positions lie
    between the values at the corners."""
    R, p, n = cam.aperture_radius, cam.mla_pitch, cam.lenses[1]
    half = 0.5 * particle_square_side(P[:, DIAMETER])
    am, A, m0, w = _axis_map_on_mla(cam, 1, P[:, Y], P[:, Z], half)
    k_lo, k_hi, none = _lens_range(cam, 1, A, m0, w)  # the lenses _axis_segments visits
    off = cam.mla_offset[1]
    c_lo = (k_lo - (n - 1) / 2) * p + off
    c_hi = (k_hi - (n - 1) / 2) * p + off
    spread = np.abs(am.sensor_slope) * R
    s_lo = am.sensor_offset + am.sensor_per_lens * c_lo - spread
    s_hi = am.sensor_offset + am.sensor_per_lens * c_hi + spread
    lo = cam.pixel_index(s_lo, 1) - 1
    hi = cam.pixel_index(s_hi, 1) + 1
    return np.where(none, 1, lo), np.where(none, 0, hi)


def _render_bands(cam, P, blocks, chunk: int, rows: int, cols: int, workers: int):
    """The light of every block added by ``workers`` processes (the caller and forked workers
    kept between calls, :mod:`lfsim.renderers.forkpool`), each into its own band of rows. Each computes
    the blocks that reach its band (:func:`_row_bounds`) in block order and adds the part of
    their light that falls in it, so every pixel gets the same additions in the same order as
    with one worker: the same bytes. A block's stats come from its owner, the band holding the
    middle of its rows, which computes it whole; another band's worker computes only its pairs
    that land there. Returns (flat image, per-block stats), or ``None`` where the workers are
    busy (another thread): the caller then renders alone."""
    lo, hi = _row_bounds(cam, P)
    b_lo = np.array([lo[b].min() for b in blocks])
    b_hi = np.array([hi[b].max() for b in blocks])
    edges = np.linspace(0, rows, workers + 1).round().astype(np.int64)
    reaches = (b_lo[:, None] < edges[None, 1:]) & (b_hi[:, None] >= edges[None, :-1])
    # (a block off the sensor reaches no band: the first one takes it, for its stats)
    mid = np.clip((b_lo + b_hi) // 2, 0, rows - 1)
    owner = np.clip(np.searchsorted(edges, mid, side="right") - 1, 0, workers - 1)
    owner = np.where(reaches.any(axis=1), owner, 0)
    plan = ([(b.start, b.stop) for b in blocks], reaches, owner, b_lo, b_hi, edges)
    # the caller's band goes straight into the image, the workers' (rows edges[1] onwards)
    # into the mapping shared with them, copied into the image at the end
    shared_from = int(edges[1]) * cols
    args = (cam, P, chunk, rows, cols, plan)
    for attempt in (1, 2):
        pool = forkpool.workers(workers - 1, (rows * cols - shared_from) * 8)
        if pool is None:
            return None
        image = np.zeros(rows * cols)
        failed = True
        try:
            k = 1
            for k in range(1, workers):
                pool.submit(k - 1, _band_job, shared_from, *args, k)
            per = _band_into(image, 0, *args, 0)
            for k in range(1, workers):
                per.update(pool.result(k - 1))
            image[shared_from:] = np.frombuffer(pool.shared, dtype=np.float64)[
                : rows * cols - shared_from
            ]
            failed = False
        except forkpool.WorkerError as e:
            # a worker killed since the last image (or during this one): once more, with a
            # fresh set; a job that raised is not retried
            if attempt == 2 or not isinstance(e, forkpool.WorkerDied):
                raise RuntimeError(
                    f"analytic tracer: the worker for rows {edges[k]}..{edges[k + 1] - 1}: {e}"
                ) from None
        finally:
            # a worker that failed or did not answer (Ctrl-C here) may still be writing or
            # hold a half-sent reply: that set of workers is ended
            forkpool.release(failed)
        if not failed:
            return image, [per[b] for b in range(len(blocks))]
    raise AssertionError("unreachable")


def _band_job(shared, base: int, *args):
    """A worker's part of :func:`_render_bands`: its band into the shared mapping."""
    return _band_into(np.frombuffer(shared, dtype=np.float64), base, *args)


def _band_into(target, base, cam, P, chunk, rows, cols, plan, k) -> dict[int, list]:
    """Band ``k`` of ``plan`` (:func:`_render_bands`) added into ``target``, whose element 0
    is the image's flat pixel ``base``; returns the stats of the blocks ``k`` owns."""
    spans, reaches, owner, b_lo, b_hi, edges = plan
    r0, r1 = int(edges[k]), int(edges[k + 1])
    lo_idx, hi_idx = r0 * cols, r1 * cols
    if base:
        target[lo_idx - base : hi_idx - base] = 0.0
    mine = {}
    for b, (start, stop) in enumerate(spans):
        if not (reaches[b, k] or owner[b] == k):
            continue
        # its owner computes a block whole (its stats are the whole block's); another band's
        # worker only its pairs that land in this band
        band = None if owner[b] == k else (r0, r1)
        scatters = _aligned_scatters(cam, P[start:stop], chunk, rows, cols, band)
        inside = r0 <= b_lo[b] and b_hi[b] < r1
        for sc in scatters:
            for idx, value in sc.parts:
                if idx.size and not inside:
                    keep = np.flatnonzero((idx >= lo_idx) & (idx < hi_idx))
                    idx, value = idx.take(keep), value.take(keep)
                np.add.at(target, idx - base if base else idx, value)
        if owner[b] == k:
            mine[b] = _block_stats(scatters)
    return mine


@dataclass(frozen=True)
class Psf:
    """A single particle's image, cropped to its lit pixels."""

    image: np.ndarray  # (h, w) float64; (0, 0) when no light reaches the sensor
    row0: int  # sensor row of image[0, 0]
    col0: int  # sensor column of image[0, 0]
    stats: RenderStats

    def full(self, cam: Camera) -> np.ndarray:
        """The PSF pasted into a full (rows, cols) sensor image."""
        out = np.zeros((cam.pixels[1], cam.pixels[0]))
        h, w = self.image.shape
        out[self.row0 : self.row0 + h, self.col0 : self.col0 + w] = self.image
        return out


def render_psf(
    cam: Camera, x: float, y: float, z: float, diameter: float = 0.0, flux: float = 1.0
) -> Psf:
    """Exact PSF of one particle at (x, y, z) mm with the given diameter (mm; 0: ideal point).

    ``flux`` is the light entering the aperture: the crop sums to it when none leaves the
    sensor or misses the MLA (``stats`` says how much did).
    """
    table = np.array([[x, y, z, diameter, flux]], dtype=np.float64)
    c = contributions(cam, table)
    cols, rows = cam.pixels
    on = c.on((rows, cols)) & (c.value > 0)
    on_sum = float(c.value[on].sum())
    off_sum = float(c.value[~c.on((rows, cols))].sum())
    stats = RenderStats(
        particles=1,
        flux_total=float(flux),
        flux_on_sensor=on_sum,
        flux_off_sensor=off_sum,
        flux_off_mla=max(0.0, float(flux) - on_sum - off_sum),
        evaluations=c.evaluations,
    )
    if not on.any():
        return Psf(np.zeros((0, 0)), 0, 0, stats)
    r, cc, v = c.row[on], c.col[on], c.value[on]
    r0, c0 = int(r.min()), int(cc.min())
    img = np.zeros((int(r.max()) - r0 + 1, int(cc.max()) - c0 + 1))
    np.add.at(img, (r - r0, cc - c0), v)
    return Psf(img, r0, c0, stats)
