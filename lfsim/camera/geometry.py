"""Area integrals of plane figures, in closed form: the aperture disc cut by rectangles.

The analytic tracer (:mod:`lfsim.renderers.analytic`), the white image (:mod:`lfsim.tools.white`), the config's
f-number check (:func:`lfsim.camera.optics.f_number_mismatch`) and lftrain's exact views all reduce to
integrals over (disc of radius R about the origin) ∩ (axis-aligned rectangle); they live here,
below every module that uses them (this module imports nothing of lfsim).

The particle model: a particle of diameter d is a uniformly bright axis-aligned square of the
same area, side ``d sqrt(pi) / 2`` (:func:`particle_square_side`; ``docs/analytic.md``).

Lengths in any one unit (mm in lfsim); arrays are float64.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "particle_square_side",
    "disc_rect_area",
    "disc_rect_moments",
    "disc_rect_bilinear",
    "linear_corner_terms_x",
    "linear_corner_terms_y",
    "linear_corner_integral",
    "disc_square_fraction",
]


def particle_square_side(diameter):
    """Side of the square with the area of a disc of ``diameter`` (the particle model)."""
    return np.asarray(diameter) * (math.sqrt(math.pi) / 2)


# --------------------------------------------------------------------------------------------
# disc ∩ rectangle: area and first moments in closed form


def _corner_moments(x: np.ndarray, y: np.ndarray, R: float, first: bool):
    """Signed integrals over {0<=u<=x, 0<=v<=y (signed), u^2+v^2<=R^2} of 1 (and u, v, uv).

    With X = min(|x|, R), Y = min(|y|, R) and u* = min(X, sqrt(R^2 - Y^2)) the region is the
    rectangle [0, u*] x [0, Y] plus the part of the disc over (u*, X]:
        F00 = Y u* + P(X) - P(u*),  P(t) = (t sqrt(R^2 - t^2) + R^2 asin(t/R)) / 2.
    F_mn is odd in x for m = 0 and even for m = 1 (likewise for y and n).
    """
    R2 = R * R
    sx, sy = np.sign(x), np.sign(y)
    X = np.minimum(np.abs(x), R)
    Y = np.minimum(np.abs(y), R)
    us = np.minimum(X, np.sqrt(np.maximum(R2 - Y * Y, 0.0)))
    hX = np.sqrt(np.maximum(R2 - X * X, 0.0))
    hu = np.sqrt(np.maximum(R2 - us * us, 0.0))
    ratio_X = np.minimum(X / R, 1.0)
    ratio_u = np.minimum(us / R, 1.0)
    f00 = Y * us + 0.5 * (X * hX - us * hu + R2 * (np.arcsin(ratio_X) - np.arcsin(ratio_u)))
    if not first:
        return (sx * sy * f00,)
    us2, X2, Y2 = us * us, X * X, Y * Y
    f10 = 0.5 * Y * us2 + (hu**3 - hX**3) / 3.0
    f01 = 0.5 * Y2 * us + 0.5 * (R2 * (X - us) - (X2 * X - us2 * us) / 3.0)
    f11 = 0.25 * Y2 * us2 + 0.25 * R2 * (X2 - us2) - (X2 * X2 - us2 * us2) / 8.0
    return sx * sy * f00, sy * f10, sx * f01, f11


def _rect(corner, a0, a1, b0, b1, R, first):
    c11 = corner(a1, b1, R, first)
    c01 = corner(a0, b1, R, first)
    c10 = corner(a1, b0, R, first)
    c00 = corner(a0, b0, R, first)
    return tuple(p - q - r + s for p, q, r, s in zip(c11, c01, c10, c00, strict=True))


def disc_rect_area(a0, a1, b0, b1, R: float) -> np.ndarray:
    """Area of the disc of radius R about the origin ∩ [a0, a1] x [b0, b1] (a0 <= a1, b0 <= b1).

    Exact up to rounding (~1e-16 R^2, clamped at 0: an area is never negative).
    """
    a0, a1, b0, b1 = (np.asarray(v, dtype=np.float64) for v in (a0, a1, b0, b1))
    (m00,) = _rect(_corner_moments, a0, a1, b0, b1, R, False)
    return np.maximum(m00, 0.0)


def disc_rect_moments(a0, a1, b0, b1, R: float):
    """(∫1, ∫a, ∫b, ∫ab) over disc(R) ∩ [a0, a1] x [b0, b1]; the area is clamped at 0."""
    a0, a1, b0, b1 = (np.asarray(v, dtype=np.float64) for v in (a0, a1, b0, b1))
    m00, m10, m01, m11 = _rect(_corner_moments, a0, a1, b0, b1, R, True)
    return np.maximum(m00, 0.0), m10, m01, m11


def disc_rect_bilinear(a0, a1, b0, b1, R: float, wa, qa, wb, qb) -> np.ndarray:
    """∫ (wa + qa (a - am)) (wb + qb (b - bm)) over disc(R) ∩ [a0, a1] x [b0, b1].

    A weight linear along each axis, ``wa``/``wb`` its value at the rectangle's centre
    (am, bm) and ``qa``/``qb`` its slope: the first moments of :func:`disc_rect_moments` taken
    about the centre. Not clamped (a caller with non-negative weights clamps at 0).
    """
    m00, m10, m01, m11 = disc_rect_moments(a0, a1, b0, b1, R)
    am, bm = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    c10 = m10 - am * m00
    c01 = m01 - bm * m00
    c11 = m11 - am * m01 - bm * m10 + am * bm * m00
    return wa * wb * m00 + wa * qb * c01 + qa * wb * c10 + qa * qb * c11


# --------------------------------------------------------------------------------------------
# disc ∩ rectangle with a weight linear along each axis, from terms per rectangle edge
#
# The tracer integrates (alpha_x + q_x a) (alpha_y + q_y b) over disc ∩ rectangle for millions
# of rectangles whose edges are shared: the x edges are the ends of one set of segments, the y
# edges of another. The corner integral G(x, y) over the signed region {0 <= a <= x, 0 <= b <= y}
# ∩ disc (the rectangle is G(x1, y1) - G(x0, y1) - G(x1, y0) + G(x0, y0)) splits into terms of
# the x edge alone and of the y edge alone:
#   * corner inside the disc (X <= h_Y, the test of _corner_moments): the region is the
#     rectangle, G = Lx(x) Ly(y), L(t) = alpha t + q t^2 / 2 (t clamped to [-R, R]);
#   * corner outside (u* = h_Y): each moment of _corner_moments is a sum of a function of X and
#     a function of Y (F00 = sx sy (P0(X) + Q0(Y)), F10 = sy (P1 + Q1), F01 = sx (P2 + Q2),
#     F11 = P3 + Q3), so G = A1 B1 + A2 B2 + C1 D1 + C2 D2 with
#       A1 = alpha_x sx P0 + q_x P1, A2 = alpha_x sx P2 + q_x P3, C1 = alpha_x sx, C2 = q_x,
#       B1 = alpha_y sy, B2 = q_y, D1 = alpha_y sy Q0 + q_y Q2, D2 = alpha_y sy Q1 + q_y Q3,
#     where (u* = h_Y, sqrt(R^2 - u*^2) = Y, asin(u*/R) = asin(h_Y/R)):
#       P0 = (X h_X + R^2 asin(X/R)) / 2,  Q0 = (Y h_Y - R^2 asin(h_Y/R)) / 2,
#       P1 = -h_X^3 / 3,                    Q1 = Y h_Y^2 / 2 + Y^3 / 3,
#       P2 = R^2 X / 2 - X^3 / 6,           Q2 = Y^2 h_Y / 2 - R^2 h_Y / 2 + h_Y^3 / 6,
#       P3 = R^2 X^2 / 4 - X^4 / 8,         Q3 = Y^2 h_Y^2 / 4 - R^2 h_Y^2 / 4 + h_Y^4 / 8.
# Per corner that is a test, a select and four products: the square roots and arcsines are
# taken once per edge. They are taken in a well-conditioned form, h = sqrt((R - t)(R + t)) and
# asin as atan2: the per-corner form (_corner_moments, with asin(sqrt(R^2 - Y^2) / R)) loses
# ~R / Y ulps of that arcsine at a corner outside the disc with Y near 0 (a y edge within
# ~1e-4 mm of the axis), which the slope terms multiply by ~R |q|: more than 1e-7 of such a
# rectangle's integral on the paper camera against a 50-digit evaluation, where this form is
# exact to rounding (test_linear_corner_integral_is_well_conditioned).


def linear_corner_terms_x(x, R: float, alpha, q, out: np.ndarray | None = None) -> np.ndarray:
    """Terms of an x edge for :func:`linear_corner_integral`: (6, ...) rows
    X, Lx, A1, A2, C1, C2 (see the comment above) for the weight ``alpha + q a``; written into
    ``out`` (6, ...) when given."""
    x, alpha, q = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, alpha, q)))
    if out is None:
        out = np.empty((6, *x.shape))
    R2 = R * R
    sx = np.sign(x)
    X = np.minimum(np.abs(x), R, out=out[0, ...])
    X2 = X * X
    # h_X from (R - X)(R + X) and asin(X / R) as atan2(X, h_X): both accurate to rounding
    # where X is near R (R^2 - X^2 and asin near 1 are not)
    hX = np.sqrt((R - X) * (R + X))
    P0 = 0.5 * (X * hX + R2 * np.arctan2(X, hX))
    P1 = (hX * hX * hX) * (-1.0 / 3.0)
    P2 = (0.5 * R2 - X2 / 6.0) * X
    P3 = (0.25 * R2 - X2 / 8.0) * X2
    xc = sx * X
    C1 = np.multiply(alpha, sx, out=out[4, ...])
    np.multiply(xc, alpha + (0.5 * q) * xc, out=out[1, ...])
    np.add(C1 * P0, q * P1, out=out[2, ...])
    np.add(C1 * P2, q * P3, out=out[3, ...])
    out[5] = q
    return out


def linear_corner_terms_y(y, R: float, alpha, q, out: np.ndarray | None = None) -> np.ndarray:
    """Terms of a y edge for :func:`linear_corner_integral`: (6, ...) rows
    h_Y, Ly, B1, B2, D1, D2 (see the comment above) for the weight ``alpha + q b``; written
    into ``out`` (6, ...) when given. (g_Y = sqrt(R^2 - h_Y^2) is Y itself, for Y <= R.)"""
    y, alpha, q = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (y, alpha, q)))
    if out is None:
        out = np.empty((6, *y.shape))
    R2 = R * R
    sy = np.sign(y)
    Y = np.minimum(np.abs(y), R)
    Y2 = Y * Y
    # h_Y from (R - Y)(R + Y) and asin(h_Y / R) as atan2(h_Y, Y): accurate to rounding where Y
    # is near 0 (asin(h_Y / R) is near 1, where it loses ~R / Y ulps) or near R
    hY = np.sqrt((R - Y) * (R + Y), out=out[0, ...])
    hY2 = hY * hY
    Q0 = 0.5 * (Y * hY - R2 * np.arctan2(hY, Y))
    Q1 = (0.5 * hY2 + Y2 / 3.0) * Y
    Q2 = (0.5 * Y2 - 0.5 * R2 + hY2 / 6.0) * hY
    Q3 = (0.25 * Y2 - 0.25 * R2 + hY2 / 8.0) * hY2
    yc = sy * Y
    B1 = np.multiply(alpha, sy, out=out[2, ...])
    np.multiply(yc, alpha + (0.5 * q) * yc, out=out[1, ...])
    out[3] = q
    np.add(B1 * Q0, q * Q2, out=out[4, ...])
    np.add(B1 * Q1, q * Q3, out=out[5, ...])
    return out


def linear_corner_integral(tx, ty) -> np.ndarray:
    """G(x, y): ∫ (alpha_x + q_x a) (alpha_y + q_y b) over the signed corner region
    {0 <= a <= x, 0 <= b <= y} ∩ disc, from :func:`linear_corner_terms_x` (``tx``) and
    :func:`linear_corner_terms_y` (``ty``) of its edges (arrays broadcast)."""
    X, Lx, A1, A2, C1, C2 = tx
    hY, Ly, B1, B2, D1, D2 = ty
    # the outside form summed in place, left to right, then the inside one copied over it where
    # the corner lies in the disc: the same values as the select as arithmetic
    # (inside (Lx Ly) + (1 - inside) (...)) in a third less time (fewer temporaries); np.where
    # on a mask without pattern is several times slower (branch mispredictions)
    shape = np.broadcast(X, Lx, A1, A2, C1, C2, hY, Ly, B1, B2, D1, D2).shape
    out, t = np.empty(shape), np.empty(shape)
    np.multiply(A1, B1, out=out)
    out += np.multiply(A2, B2, out=t)
    out += np.multiply(C1, D1, out=t)
    out += np.multiply(C2, D2, out=t)
    np.copyto(out, np.multiply(Lx, Ly, out=t), where=X <= hY)
    return out if shape else out[()]


def disc_square_fraction(diameter: float, side: float) -> float:
    """Fraction of a disc's area inside the concentric square of the given side."""
    r = 0.5 * diameter
    h = 0.5 * side
    area = float(disc_rect_area(np.array(-h), np.array(h), np.array(-h), np.array(h), r))
    return area / (math.pi * r * r)
