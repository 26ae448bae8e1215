"""Particle positions (lftrain.evaluate.positions): sub-voxel localisation and optimal matching."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from lftrain.evaluate.positions import (
    localize,
    match,
    match_sample,
    position_errors,
    true_positions,
)


def blob(shape, centre, sigma=0.8, sampled=True):
    """A Gaussian blob, point-sampled at voxel centres (the 3-point fit is exact for it)."""
    grids = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    r2 = sum((g - c) ** 2 for g, c in zip(grids, centre, strict=True))
    return np.exp(-0.5 * r2 / sigma**2)


def test_true_positions_put_voxel_centres_on_integers():
    size, h = (2.5, 2.5, 7.1), 0.1
    # x, y, z of the centre of voxel (ix, iy, iz) = (0, 24, 35)
    p = np.array([[-1.25 + 0.05, -1.25 + 2.45, -3.55 + 3.55, 0.01, 1.0]])
    np.testing.assert_allclose(true_positions(p, size, h), [[35, 24, 0]], atol=1e-9)


def test_gauss3_recovers_a_sampled_gaussian_exactly_and_centroid_is_biased():
    c = (10.3, 7.71, 5.45)
    vol = blob((21, 15, 11), c)
    peak = np.rint(np.array([c]))
    g = localize(vol, peak, "gauss3")
    np.testing.assert_allclose(g, [c], atol=1e-9)
    cen = localize(vol, peak, "centroid")
    err = np.abs(cen - np.array(c)).max()
    assert 1e-3 < err < 0.5  # the 3^3 centroid is pulled towards the peak voxel


def test_gauss3_falls_back_when_a_neighbour_is_dark():
    vol = np.zeros((5, 5, 5))
    vol[2, 2, 2], vol[2, 2, 3] = 1.0, 0.5  # the -x neighbour is 0: no logarithm
    out = localize(vol, np.array([[2, 2, 2]]), "gauss3")
    # parabola through (0, 1, 0.5): vertex at (0 - 0.5) / (2 (0 - 2 + 0.5)) = +1/6
    np.testing.assert_allclose(out, [[2, 2, 2 + 1 / 6]], atol=1e-12)
    # at a face of the grid no shift; never more than half a voxel
    edge = localize(vol, np.array([[0, 2, 2]]), "gauss3")
    assert edge[0, 0] == 0
    assert np.all(np.isfinite(localize(np.zeros((3, 3, 3)), np.array([[1, 1, 1]]))))


def test_centroid_keeps_to_its_component():
    vol = np.zeros((3, 3, 5))
    vol[1, 1, 1], vol[1, 1, 2] = 1.0, 0.9  # another particle's component touches it
    labels = np.zeros(vol.shape, dtype=int)
    labels[1, 1, 1], labels[1, 1, 2] = 1, 2
    alone = localize(vol, np.array([[1, 1, 1]]), "centroid", labels)
    np.testing.assert_allclose(alone, [[1, 1, 1]])
    pulled = localize(vol, np.array([[1, 1, 1]]), "centroid")
    assert pulled[0, 2] > 1.4


def test_optimal_assignment_beats_nearest_first():
    # nearest-first would pair d1-t0 (0.45) and leave d0 and t1 alone; the optimum pairs both
    d = np.array([[0.0, 0, 0], [0, 0, 1.0]])
    t = np.array([[0.0, 0, 0.55], [0, 0, 1.6]])
    pairs, dist = match(d, t, 0.65)
    assert pairs.tolist() == [[0, 0], [1, 1]]
    np.testing.assert_allclose(dist, [0.55, 0.6])


def test_match_equals_dense_assignment_on_random_fields():
    rng = np.random.default_rng(0)
    for trial in range(5):
        t = rng.uniform(0, 12, (120, 3))
        d = np.concatenate([t[:90] + rng.normal(0, 0.5, (90, 3)), rng.uniform(0, 12, (40, 3))])
        r = 1.5
        pairs, dist = match(d, t, r)
        full = np.linalg.norm(d[:, None] - t[None], axis=2)
        big = 1e6
        cost = np.where(full <= r, full, big)
        i, j = linear_sum_assignment(cost)
        ok = cost[i, j] < big
        assert len(pairs) == ok.sum(), trial
        assert dist.sum() == pytest.approx(cost[i, j][ok].sum(), rel=1e-9)
        assert np.all(dist <= r)
        assert len(set(pairs[:, 0])) == len(pairs) == len(set(pairs[:, 1]))


def test_match_refuses_a_bad_radius_and_handles_empty_sets():
    with pytest.raises(ValueError, match="radius"):
        match(np.zeros((1, 3)), np.zeros((1, 3)), 0)
    pairs, dist = match(np.zeros((0, 3)), np.zeros((4, 3)), 1)
    assert pairs.shape == (0, 2) and dist.shape == (0,)


def test_position_errors_pool_images_and_bin_by_depth():
    t1 = np.array([[1.0, 5, 5], [8.0, 5, 5]])
    d1 = np.array([[1.5, 5.1, 5], [20.0, 5, 5]])  # one hit (axial +0.5), one ghost
    t2 = np.array([[8.0, 2, 2]])
    d2 = np.array([[9.5, 2, 2.0]])  # a hit at 2 voxels, not at 1
    m = [match_sample(d1, t1), match_sample(d2, t2)]
    e = position_errors(m, voxel_mm=0.1, depth_voxels=24, depth_bins=2)
    assert e.true == 3 and e.detected == 3 and e.matched == 1
    assert e.recall == {"1": pytest.approx(1 / 3), "2": pytest.approx(2 / 3)}
    assert e.precision["2"] == pytest.approx(2 / 3)
    assert e.axial_bias_vox == pytest.approx(0.5) and e.axial_rms_um == pytest.approx(50.0)
    assert e.lateral_rms_vox == pytest.approx(np.sqrt(0.01 / 2))
    lo, hi = e.by_depth
    assert lo["true"] == 3 and hi["true"] == 0 and hi["detected"] == 1  # the ghost at iz = 20
    assert lo["z_mm"] == pytest.approx(-0.6) and hi["z_mm"] == pytest.approx(0.6)
    assert lo["recall"]["1"] == pytest.approx(1 / 3) and np.isnan(hi["recall"]["1"])


def test_rings_of_field_radius_show_perspective_as_a_negative_radial_bias():
    """Truths on a 141 x 141 x 71 grid; detections moved as a network that puts each particle
    under its chief ray would: by -(x, y) z / s_o (voxels, s_o = 200 mm, voxel 0.1 mm). The
    radial bias is -r |z| / s_o on average in each ring; unmoved detections give 0."""
    from lftrain.evaluate.positions import match_sample, position_errors

    rng = np.random.default_rng(0)
    n = 4000
    t = np.column_stack([rng.uniform(0, 70, n), rng.uniform(0, 140, n), rng.uniform(0, 140, n)])
    z_mm = (t[:, 0] - 35) * 0.1
    yx_mm = (t[:, 1:] - 70) * 0.1
    shift = -yx_mm * (z_mm / 200.0)[:, None] / 0.1  # voxels
    moved = t.copy()
    moved[:, 1:] += shift
    rings = (0.0, 2.0, 4.0, 6.0, 8.0)
    for det, biased in ((moved, True), (t, False)):
        m = match_sample(det, t, (1.0,))
        rows = position_errors([m], 0.1, 71, rings_mm=rings, lateral_voxels=(141, 141)).by_radius
        assert [r["r_lo_mm"] for r in rows] == [0.0, 2.0, 4.0, 6.0]
        for r in rows:
            mid = 0.5 * (r["r_lo_mm"] + r["r_hi_mm"])
            expect = -mid * 1.75 / 200 / 0.1 if biased else 0.0  # mean |z| = 1.75 mm
            assert r["radial_bias_vox"] == pytest.approx(expect, abs=0.03 + 0.15 * abs(expect))
            assert abs(r["lateral_bias_vox"]) < 0.03  # the signed pooled bias cannot see it
