"""Metrics on hand-built volumes (paper Eq. 5, 10, 11)."""

import numpy as np
import pytest

from lftrain.evaluate.metrics import detect, match, otsu_threshold, quality, score, true_voxels

SIZE = (2.0, 2.0, 2.0)  # mm: 20 x 20 x 20 voxels of 0.1 mm
H = 0.1


def field(n=12, seed=0):
    """n particles at voxel centres at least 4 voxels apart, and their one-voxel volume."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.integers(2, 18, 3)
        if all(np.abs(p - q).max() >= 4 for q in pts):
            pts.append(p)
    pts = np.array(pts)  # (iz, iy, ix)
    vol = np.zeros((20, 20, 20))
    vol[tuple(pts.T)] = 1.0
    xyz = (pts[:, [2, 1, 0]] + 0.5) * H - 1.0
    table = np.column_stack([xyz, np.full(n, 0.01), np.ones(n)])
    return vol, table, pts


def test_identical_volumes():
    vol, table, _ = field()
    s = score(vol, vol, table, SIZE, H)
    assert s.q == pytest.approx(1.0)
    assert (s.recall, s.ghost_rate, s.precision, s.ghosts_per_true) == (1.0, 1.0, 1.0, 0.0)
    assert s.detected == s.true == s.valid == 12
    assert s.elongation_z_mm == pytest.approx(0.1) and s.elongation_ratio == pytest.approx(1.0)


@pytest.mark.parametrize(("shift", "recall"), [(1, 1.0), (2, 0.0)])
def test_shifted_by_one_and_two_voxels(shift, recall):
    vol, table, _ = field()
    rec = np.roll(vol, shift, axis=0)  # along z
    s = score(rec, vol, table, SIZE, H)
    assert s.q == 0.0  # no overlap
    assert s.recall == recall and s.ghost_rate == 1.0  # as many detections as particles
    assert s.ghosts_per_true == 1.0 - recall


def test_empty_reconstruction_and_empty_truth():
    vol, table, _ = field()
    s = score(np.zeros_like(vol), vol, table, SIZE, H)
    assert s.q == 0.0 and s.recall == 0.0 and s.ghost_rate == 0.0 and s.detected == 0
    assert quality(np.zeros(5), np.zeros(5)) == 1.0
    s = score(vol, np.zeros_like(vol), np.zeros((0, 5)), SIZE, H)
    assert np.isnan(s.recall) and s.detected == 12


def test_all_ghosts():
    vol, table, pts = field()
    ghosts = np.zeros_like(vol)
    ghosts[tuple((pts + 4 * np.sign(10 - pts) + 0).T)] = 0.8  # far from every true particle
    s = score(ghosts, vol, table, SIZE, H)
    assert s.recall == 0.0 and s.precision == 0.0
    assert s.ghost_rate == pytest.approx(s.detected / 12) and s.ghosts_per_true == s.ghost_rate


def test_elongated_blob_and_background():
    vol, table, pts = field(n=1)
    z, y, x = pts[0]
    rec = np.zeros_like(vol)
    prof = 1.0 - 0.08 * np.abs(np.arange(20) - z)  # a streak along z, peaked at the particle
    rec[:, y, x] = np.clip(prof, 0, None)
    rec += 0.01 * np.random.default_rng(1).random(rec.shape)  # a weak background everywhere
    s = score(rec, vol, table, SIZE, H)
    assert s.recall == 1.0 and s.detected == 1
    assert s.elongation_z_mm > 0.5 and s.elongation_ratio > 5


def test_plateau_counts_once_and_match_is_one_to_one():
    vol = np.zeros((5, 5, 5))
    vol[2, 2, 1:3] = 1.0  # two equal maxima side by side: one particle at their centroid
    det, _, n = detect(vol)
    assert n == 1 and det.shape == (1, 3) and det[0] == pytest.approx([2, 2, 1.5])
    assert match(np.array([[2, 2, 2], [2, 2, 3]]), np.array([[2, 2, 2]])) == 1


def test_otsu_and_true_voxels():
    v = np.concatenate([np.full(100, 0.1), np.full(20, 0.9)])
    assert 0.1 <= otsu_threshold(v) < 0.9
    t = true_voxels(np.array([[-0.95, 0.0, 0.99, 0.01, 1.0]]), SIZE, H)
    assert t.tolist() == [[19, 10, 0]]
