"""The analytic tracer against truths derived by hand (the Monte Carlo check is test_montecarlo)."""

import math

import numpy as np
import pytest

from lfsim.camera.geometry import (
    disc_rect_area,
    disc_rect_bilinear,
    disc_rect_moments,
    disc_square_fraction,
    linear_corner_integral,
    linear_corner_terms_x,
    linear_corner_terms_y,
    particle_square_side,
)
from lfsim.renderers.analytic import render_image, render_psf
from tests.helpers import particle_table

R = 12.5  # paper aperture radius, mm
D10 = 0.010  # 10 um particle


def grid_integral(a0, a1, b0, b1, radius, fn, n=2000):
    """Midpoint-rule integral of fn(a, b) over disc ∩ rectangle (error ~ perimeter / n)."""
    a = a0 + (np.arange(n) + 0.5) * (a1 - a0) / n
    b = b0 + (np.arange(n) + 0.5) * (b1 - b0) / n
    aa, bb = np.meshgrid(a, b)
    inside = aa**2 + bb**2 <= radius**2
    return float((fn(aa, bb) * inside).sum() * (a1 - a0) * (b1 - b0) / n**2)


def random_rect(rng, half=15):
    """A random rectangle [a0, a1] x [b0, b1] within +-``half`` (a's corners drawn first)."""
    a0, a1 = np.sort(rng.uniform(-half, half, 2))
    b0, b1 = np.sort(rng.uniform(-half, half, 2))
    return a0, a1, b0, b1


def test_disc_rect_area_known_values():
    assert disc_rect_area(-R, R, -R, R, R) == pytest.approx(math.pi * R * R, rel=1e-14)
    assert disc_rect_area(-20, 20, -20, 20, R) == pytest.approx(math.pi * R * R, rel=1e-14)
    assert disc_rect_area(0, R, 0, R, R) == pytest.approx(math.pi * R * R / 4, rel=1e-14)
    assert disc_rect_area(-R, 0, -R, R, R) == pytest.approx(math.pi * R * R / 2, rel=1e-14)
    assert disc_rect_area(1, 2, 1, 2, R) == pytest.approx(1.0, rel=1e-14)  # inside
    assert disc_rect_area(12, 13, 12, 13, R) == 0.0  # outside, beyond the rim
    # circular segment beyond x = R/2: R^2 (theta - sin theta) / 2 with theta = 2 acos(1/2)
    theta = 2 * math.acos(0.5)
    assert disc_rect_area(R / 2, R, -R, R, R) == pytest.approx(
        R * R * (theta - math.sin(theta)) / 2
    )


def test_disc_rect_moments_against_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(12):
        a0, a1, b0, b1 = random_rect(rng)
        got = disc_rect_moments(a0, a1, b0, b1, R)
        fns = [lambda a, b: 1.0 + 0 * a, lambda a, b: a, lambda a, b: b, lambda a, b: a * b]
        for g, fn in zip(got, fns, strict=True):
            want = grid_integral(a0, a1, b0, b1, R, fn)
            # midpoint rule on a 2000^2 grid: rim error ~ 2 pi R h^2-ish; 1e-3 of R^2 is ample
            assert float(g) == pytest.approx(want, abs=2e-3 * R * R * max(1, R) / 10)


def test_disc_rect_bilinear_against_brute_force():
    rng = np.random.default_rng(5)
    for _ in range(8):
        a0, a1, b0, b1 = random_rect(rng)
        wa, qa, wb, qb = rng.uniform(-1, 1, 4)
        am, bm = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
        got = disc_rect_bilinear(a0, a1, b0, b1, R, wa, qa, wb, qb)

        def weight(a, b, wa=wa, qa=qa, wb=wb, qb=qb, am=am, bm=bm):
            return (wa + qa * (a - am)) * (wb + qb * (b - bm))

        want = grid_integral(a0, a1, b0, b1, R, weight)
        # the same midpoint-rule error bound as the moments' test
        assert float(got) == pytest.approx(want, abs=2e-3 * R * R * max(1, R) / 10)


def _linear_rect(a0, a1, b0, b1, radius, ax, qx, ay, qy):
    """∫ (ax + qx a)(ay + qy b) over disc ∩ rectangle from the per-edge terms."""
    tx = [linear_corner_terms_x(e, radius, ax, qx) for e in (a0, a1)]
    ty = [linear_corner_terms_y(e, radius, ay, qy) for e in (b0, b1)]

    def g(i, j):
        return linear_corner_integral(tx[i], ty[j])

    return g(1, 1) - g(0, 1) - g(1, 0) + g(0, 0)


def test_linear_corner_integral_known_values():
    # weight 1: the disc, a quarter, a half; weight a over the right half: 2 R^3 / 3
    assert _linear_rect(-R, R, -R, R, R, 1, 0, 1, 0) == pytest.approx(math.pi * R * R, rel=1e-14)
    assert _linear_rect(-20, 20, -20, 20, R, 1, 0, 1, 0) == pytest.approx(
        math.pi * R * R, rel=1e-14
    )
    assert _linear_rect(0, R, 0, R, R, 1, 0, 1, 0) == pytest.approx(math.pi * R * R / 4, rel=1e-14)
    assert _linear_rect(0, R, -R, R, R, 0, 1, 1, 0) == pytest.approx(2 * R**3 / 3, rel=1e-14)
    # ∫ ab over the first quadrant of the disc: R^4 / 8
    assert _linear_rect(0, R, 0, R, R, 0, 1, 0, 1) == pytest.approx(R**4 / 8, rel=1e-14)
    assert _linear_rect(1, 2, 1, 3, R, 1, 0, 1, 0) == pytest.approx(2.0, rel=1e-14)  # inside
    assert _linear_rect(12, 13, 12, 13, R, 1, 0, 1, 0) == pytest.approx(0.0, abs=1e-12)


def test_linear_corner_integral_matches_the_moments():
    """The tracer's per-edge form against disc_rect_bilinear (corner moments) on 20,000 random
    rectangles inside, outside and across the rim: both are exact, so they agree to float64
    rounding of terms ~R^2 |weight| (bound 1e-12 of R^2 times the largest weight)."""
    rng = np.random.default_rng(11)
    n = 20000
    a0, a1 = np.sort(rng.uniform(-15, 15, (2, n)), axis=0)
    b0, b1 = np.sort(rng.uniform(-15, 15, (2, n)), axis=0)
    wa, wb = rng.uniform(0, 1, (2, n))
    qa, qb = rng.uniform(-3, 3, (2, n))
    want = disc_rect_bilinear(a0, a1, b0, b1, R, wa, qa, wb, qb)
    am, bm = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    got = _linear_rect(a0, a1, b0, b1, R, wa - qa * am, qa, wb - qb * bm, qb)
    weight = (np.abs(wa) + np.abs(qa) * 30) * (np.abs(wb) + np.abs(qb) * 30)
    assert np.abs(got - want).max() <= 1e-12 * R * R * weight.max()


def test_linear_corner_integral_against_brute_force():
    rng = np.random.default_rng(13)
    for _ in range(6):
        a0, a1, b0, b1 = random_rect(rng)
        ax, qx, ay, qy = rng.uniform(-1, 1, 4)
        got = float(_linear_rect(a0, a1, b0, b1, R, ax, qx, ay, qy))

        def weight(a, b, ax=ax, qx=qx, ay=ay, qy=qy):
            return (ax + qx * a) * (ay + qy * b)

        want = grid_integral(a0, a1, b0, b1, R, weight)
        # the midpoint-rule bound of the moments' test
        assert got == pytest.approx(want, abs=2e-3 * R * R * max(1, R) / 10)


def test_linear_corner_integral_is_well_conditioned():
    """A rim rectangle of the paper camera (C = 1 ppm field, seed 1234) with its y edge 33 nm
    from the axis and its x edge on the aperture's rim, weight (alpha + q a) with q = 1.31 /mm:
    against the integral in closed form at 50 digits (mpmath), ∫ (alpha + q a) (b1 + h(a)) da,
    h = sqrt(R^2 - a^2) (the lower edge b0 lies below -h over the whole piece). The per-edge
    terms are exact to float64 rounding of the corner values (~1e4 here: 1e-11 of the result);
    the per-corner moments (disc_rect_bilinear, the tracer before issue 15) lose more than 1e-7
    of it in asin(sqrt(R^2 - Y^2) / R) near 1."""
    mp = pytest.importorskip("mpmath")
    a0, a1, b0, b1 = -12.5, -12.442457066576248, -1.3594614667712621, -3.340254890623317e-05
    q, w = 1.3075096024720487, 0.9623810309970171  # the lens fraction: w at the centre, slope q
    alpha = w - q * 0.5 * (a0 + a1)
    got = float(_linear_rect(a0, a1, b0, b1, R, alpha, q, 1.0, 0.0))
    with mp.workdps(50):
        r, A0, A1, B1 = (mp.mpf(v) for v in (R, a0, a1, b1))
        assert mp.mpf(b0) < -mp.sqrt(r * r - A1 * A1)  # b0 is below the disc over [a0, a1]

        def S(a):  # ∫ h
            return (a * mp.sqrt(r * r - a * a) + r * r * mp.asin(a / r)) / 2

        def T(a):  # ∫ a h
            return -((r * r - a * a) ** mp.mpf(1.5)) / 3

        al, qq = mp.mpf(alpha), mp.mpf(q)
        exact = al * (B1 * (A1 - A0) + S(A1) - S(A0)) + qq * (
            B1 * (A1 * A1 - A0 * A0) / 2 + T(A1) - T(A0)
        )
    assert got == pytest.approx(float(exact), rel=1e-10)
    # the per-corner form is off by far more here (why the tracer does not use it)
    am = 0.5 * (a0 + a1)
    per_corner = float(disc_rect_bilinear(a0, a1, b0, b1, R, alpha + q * am, q, 1.0, 0.0))
    assert abs(per_corner - float(exact)) > 1e-7 * float(exact)


def test_disc_square_fraction_and_the_equal_area_square():
    d = 2.0
    assert disc_square_fraction(d, d) == pytest.approx(1.0, rel=1e-14)  # circumscribed square
    # inscribed square (side d / sqrt 2): its area over the disc's, 2 / pi
    assert disc_square_fraction(d, d / math.sqrt(2)) == pytest.approx(2 / math.pi, rel=1e-14)
    side = float(particle_square_side(d))
    assert side * side == pytest.approx(math.pi * d * d / 4, rel=1e-15)


def test_psf_flux_is_conserved_everywhere_in_the_volume(paper_cam):
    rng = np.random.default_rng(4)
    for _ in range(40):
        x, y = rng.uniform(-7.05, 7.05, 2)
        z = rng.uniform(-3.55, 3.55)
        for d in (0.0, D10):
            psf = render_psf(paper_cam, x, y, z, d)
            assert psf.stats.flux_on_sensor == pytest.approx(1.0, abs=1e-12)
            assert psf.image.sum() == pytest.approx(1.0, abs=1e-12)
            assert psf.image.min() >= 0.0


def test_image_flux_is_the_sum_of_intensities(paper_cam):
    table = particle_table(np.random.default_rng(5), 300, 7, D10)
    img, st = render_image(paper_cam, table)
    assert img.sum() == pytest.approx(table[:, 4].sum(), rel=1e-12)
    assert st.flux_off_sensor == 0.0 and st.flux_off_mla == pytest.approx(0.0, abs=1e-9)


def test_image_is_the_sum_of_its_psfs_whatever_the_chunking(tiny_cam):
    table = particle_table(np.random.default_rng(6), 9, 0.25, D10)
    want = sum(render_psf(tiny_cam, *row[:4], flux=row[4]).full(tiny_cam) for row in table)
    for chunk, threads in ((1, 1), (4, 2), (512, 1)):
        img, _ = render_image(tiny_cam, table, chunk=chunk, threads=threads)
        np.testing.assert_allclose(img, want, rtol=0, atol=1e-13)


def test_focused_subimage_is_the_aperture_disc_centred_behind_its_lens(paper_cam):
    cam = paper_cam
    r = 0.5 * cam.mla_pitch  # f-numbers match: the aperture's image just fills the lens
    for k in (82, 90, 30, 117):
        c = cam.lens_centres(0)[k]
        # the conjugate of lens (k, k) on the focal plane lights one sub-image only: the image
        # of the aperture, a uniform disc of diameter 100 um (18.18 px) at c_k (s_i + s_mu) / s_i
        psf = render_psf(cam, -c, -c, 0.0, 0.0)
        centre = c * (cam.image_distance + cam.mla_distance) / cam.image_distance
        cols = psf.col0 + np.arange(psf.image.shape[1])
        rows = psf.row0 + np.arange(psf.image.shape[0])
        x_lo = cam.pixel_centre(cols, 0) - 0.5 * cam.pixel - centre
        y_lo = cam.pixel_centre(rows, 1) - 0.5 * cam.pixel - centre
        xl, yl = np.meshgrid(x_lo, y_lo)
        want = disc_rect_area(xl, xl + cam.pixel, yl, yl + cam.pixel, r) / (math.pi * r * r)
        np.testing.assert_allclose(psf.image, want, rtol=0, atol=1e-13)
        assert psf.image.sum() == pytest.approx(1.0, abs=1e-12)
    # on the axis the disc sits on a pixel centre, so interior pixels are fully lit and the
    # lit area (sum / peak pixels) gives the diameter: 2 sqrt(area / pi) = 100 um / 5.5 um
    img = render_psf(cam, 0.0, 0.0, 0.0, 0.0).image
    assert 2 * math.sqrt(img.sum() / img.max() / math.pi) == pytest.approx(100 / 5.5, abs=1e-9)


def lit(psf):
    return int((psf.image > 1e-12).sum())


def test_lit_pixel_counts_match_design(paper_cam):
    # DESIGN.md §2: ~290 px at focus, ~420-460 at z = +-3.55 mm, ~830 at z = 10 mm (ideal points)
    assert 280 <= lit(render_psf(paper_cam, 0.0, 0.0, 0.0)) <= 300
    rng = np.random.default_rng(7)
    xy = rng.uniform(-5, 5, (60, 2))
    for z, lo, hi in ((3.55, 420, 470), (-3.55, 420, 470), (10.0, 780, 880)):
        median = np.median([lit(render_psf(paper_cam, x, y, z)) for x, y in xy])
        assert lo <= median <= hi, (z, median)


@pytest.mark.parametrize("d", [0.0, D10])
def test_mirror_and_transpose_symmetry(paper_cam, d):
    cam = paper_cam
    for x, y, z in ((0.37, -1.21, 1.7), (2.05, 0.05, -3.0), (0.0, 0.83, 0.0)):
        img = render_psf(cam, x, y, z, d).full(cam)
        # the closed-form corner differences carry ~10 eps of the aperture area: 1e-13 of the flux
        kw = {"rtol": 0, "atol": 1e-13}
        np.testing.assert_allclose(render_psf(cam, -x, y, z, d).full(cam), img[:, ::-1], **kw)
        np.testing.assert_allclose(render_psf(cam, x, -y, z, d).full(cam), img[::-1, :], **kw)
        np.testing.assert_allclose(render_psf(cam, y, x, z, d).full(cam), img.T, **kw)


def l1(p, q, cam):
    return float(np.abs(p.full(cam) - q.full(cam)).sum())


def test_continuous_across_a_lens_edge_at_focus(paper_cam):
    cam = paper_cam
    # x0 = 0.05 mm images onto the edge between lenses 81 and 82 (M = -1)
    step = 0.5e-3
    offsets = np.arange(-8e-3, 8e-3 + 1e-12, step)
    psfs = [render_psf(cam, 0.05 + o, 0.3, 0.0, D10) for o in offsets]
    steps = [l1(p, q, cam) for p, q in zip(psfs[:-1], psfs[1:], strict=True)]
    # the particle's image (a square of side 10 sqrt(pi)/2 um) moves `step` across the edge:
    # at most step / side of the flux changes lens per step, so L1 <= 2 step / side
    side = D10 * math.sqrt(math.pi) / 2
    assert max(steps) <= 2 * step / side * (1 + 1e-9)
    # all the light moved to the neighbouring lens's sub-image (L1 = 2 but for the pixels the
    # two sub-images share across their 0.4 um gap)
    total = l1(psfs[0], psfs[-1], cam)
    assert total > 1.9
    # the hand-over happens while the particle's image straddles the edge, |offset| < side / 2
    steps = np.array(steps)
    away = (offsets[1:] <= -side / 2) | (offsets[:-1] >= side / 2)
    inside = (offsets[:-1] >= -side / 2) & (offsets[1:] <= side / 2)
    assert steps[away].max() < 1e-3  # only the sub-image's 0.002 um drift per step
    np.testing.assert_allclose(steps[inside], 2 * step / side, rtol=1e-2)
    # an ideal point jumps: the same bound fails for it
    a = render_psf(cam, 0.05 - 1e-6, 0.3, 0.0, 0.0)
    b = render_psf(cam, 0.05 + 1e-6, 0.3, 0.0, 0.0)
    # (its sub-images sit 16 um * s_mu / L = 0.06 um from the particle's: rel=1e-3)
    assert l1(a, b, cam) == pytest.approx(total, rel=1e-3) and total > 2 * step / side


@pytest.mark.parametrize(("x", "d"), [(0.0, 0.0), (0.0, D10), (0.05, D10), (0.0512, 0.0)])
def test_continuous_as_z_goes_to_zero(paper_cam, x, d):
    cam = paper_cam
    at_focus = render_psf(cam, x, 0.02, 0.0, d)
    dists = [
        l1(render_psf(cam, x, 0.02, z, d), at_focus, cam) for z in (1e-2, 1e-3, 1e-4, 1e-6, -1e-6)
    ]
    assert all(np.diff(dists[:4]) < 0)
    assert dists[3] < 1e-3 and dists[4] < 1e-3


@pytest.mark.parametrize(
    ("x", "y", "z", "d"),
    [
        (0.0, 0.0, 0.0, 0.0),
        (0.05, 0.05, 0.0, 0.0),  # lens corner at focus, ideal point
        (0.05, 0.05, 0.0, D10),  # lens corner at focus, finite particle
        (-0.05, 0.15, 1e-300, D10),
        (0.05, 0.05, -1e-12, 0.0),
    ],
)
def test_no_nan_at_degenerate_points(paper_cam, x, y, z, d):
    psf = render_psf(paper_cam, x, y, z, d)
    assert np.isfinite(psf.image).all()
    assert psf.image.min() >= 0
    assert psf.image.sum() == pytest.approx(1.0, abs=1e-12)


def test_no_nan_when_the_rim_maps_onto_a_lens_edge(paper_cam):
    cam = paper_cam
    # |A| R = p / 2 solves for z: A = -s_i z / (L s_o) with L = s_o + z
    target = 0.5 * cam.mla_pitch / cam.aperture_radius
    z = target * cam.object_distance**2 / (cam.image_distance - target * cam.object_distance)
    assert abs(float(cam.axis_map(0.0, z).mla_slope)) * cam.aperture_radius == pytest.approx(0.05)
    for d in (0.0, D10):
        psf = render_psf(cam, 0.0, 0.0, z, d)
        assert np.isfinite(psf.image).all() and psf.image.sum() == pytest.approx(1.0, abs=1e-12)


def test_point_outside_the_field_of_view_is_empty(paper_cam):
    psf = render_psf(paper_cam, 50.0, 0.0, 1.0, D10)
    assert psf.image.shape == (0, 0)
    assert psf.stats.flux_on_sensor == 0.0 and psf.stats.flux_off_mla == pytest.approx(1.0)
    img, st = render_image(
        paper_cam, np.array([[50.0, 0.0, 1.0, D10, 1.0], [0.0, 0.0, 0.0, D10, 2.0]])
    )
    assert img.sum() == pytest.approx(2.0) and st.flux_off_mla == pytest.approx(1.0)


def test_light_leaving_the_sensor_is_reported(paper_cam):
    cam = paper_cam
    # lens 164's sub-image is centred at 8.2 * 1.004 = 8.2328 mm with radius 0.05 mm, but the
    # sensor ends at 3001 * 5.5 um / 2 = 8.25275 mm: part of it falls off the sensor
    psf = render_psf(cam, -8.2, 0.0, 0.0, 0.0)
    st = psf.stats
    h = 8.25275 - 8.2328  # the chord of the sub-image disc that stays on the sensor
    r = 0.05
    off = (r * r * math.acos(h / r) - h * math.sqrt(r * r - h * h)) / (math.pi * r * r)
    assert st.flux_off_sensor == pytest.approx(off, rel=1e-9)
    assert st.flux_on_sensor == pytest.approx(1 - off, rel=1e-9)
    assert psf.image.sum() == pytest.approx(st.flux_on_sensor, rel=1e-12)
    # defocused with its blur centred on the MLA's edge (8.25 mm), half the light misses it
    z = 3.0
    x0 = -8.25 * (cam.object_distance + z) / cam.image_distance
    st = render_psf(cam, x0, 0.0, z, 0.0).stats
    assert st.flux_off_mla == pytest.approx(0.5, abs=1e-12)
    assert st.flux_on_sensor + st.flux_off_sensor + st.flux_off_mla == pytest.approx(1.0)


def test_particle_size_matters_at_moderate_defocus(paper_cam):
    # DESIGN.md §2: a 10 um particle differs from an ideal point by up to ~4 % relative L1 at
    # z ~ 1.7 mm (it softens the lens cuts by about half a pixel)
    rng = np.random.default_rng(8)
    worst = 0.0
    for x, y in rng.uniform(-3, 3, (30, 2)):
        p, q = render_psf(paper_cam, x, y, 1.7, 0.0), render_psf(paper_cam, x, y, 1.7, D10)
        worst = max(worst, l1(p, q, paper_cam))
    assert 0.02 < worst < 0.08
