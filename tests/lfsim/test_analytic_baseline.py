"""Today's analytic tracer against the one it replaced (issue 15: ``lfsim/analytic.py`` at
commit 3573a47, read from git history by :func:`benchmarks.analytic.load_baseline`): the same
images, to float64 rounding, on random fields that reach every branch of the new code (aligned
and shifted MLA: inside / rim / dead rectangles, the inside prefix search, light leaving the
sensor and the MLA, exact focus, lens edges; rotated and shifted MLA: the Green's-theorem path
and the new scatter into the image).

The bound: the issue allows 1e-6 of the largest pixel. Both tracers evaluate the same closed
forms in float64, but the rim rectangles are now summed from per-edge terms of size up to
~R^2 |weight| (~1e4 mm^2 on these cameras) where a pixel's rectangle is ~1 mm^2, and the old
per-corner form loses ~R / Y ulps of an arcsine at corners within ~1e-4 mm of the axis
(lfsim/geometry.py; test_analytic.test_linear_corner_integral_is_well_conditioned): the two
differ by ~1e-11 of the peak on these fields (their corners stay clear of that), by 1.3e-9 on
the paper camera's C = 1 field of benchmarks.analytic (where the old value is the wrong one).
The tests ask for 1e-9 of the peak, 1000x tighter than the issue's bound. Skipped, with the
reason, where git or the commit is not at hand."""

import dataclasses

import numpy as np
import pytest

from benchmarks.analytic import BASELINE_COMMIT, load_baseline
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers import analytic
from tests.helpers import CONFIGS

REL = 1e-9  # of the largest pixel (see the module docstring)


@pytest.fixture(scope="module")
def old():
    mod = load_baseline()
    if isinstance(mod, str):
        pytest.skip(f"the tracer of {BASELINE_COMMIT} is not at hand: {mod}")
    return mod


def _camera(name, pixels=None, **mla):
    cfg = load_config(CONFIGS / f"{name}.toml")
    if mla:
        cfg = dataclasses.replace(cfg, mla=dataclasses.replace(cfg.mla, **mla))
    if pixels:
        cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, pixels=pixels))
    return Camera.from_config(cfg)


def _field(cam: Camera, n: int, seed: int) -> np.ndarray:
    """n particles: positions out to 1.2x the lens array's half-width (light leaving the sensor
    and missing the MLA), a fifth exactly on a lens edge or 1 nm beside it, depths over
    +-3.55 mm with exact focus (z = 0) and near-focus ones, diameters 0 (ideal point) to 20 um,
    random intensities."""
    rng = np.random.default_rng(seed)
    half = 0.5 * cam.mla_pitch * cam.lenses[0]
    x = rng.uniform(-1.2 * half, 1.2 * half, n)
    y = rng.uniform(-1.2 * half, 1.2 * half, n)
    z = rng.uniform(-3.55, 3.55, n)
    k = rng.integers(-cam.lenses[0] // 2, cam.lenses[0] // 2 + 1, n)
    on_edge = rng.random(n) < 0.2
    x[on_edge] = (k[on_edge] + 0.5) * cam.mla_pitch + rng.choice([-1e-6, 0.0, 1e-6], on_edge.sum())
    z[rng.random(n) < 0.1] = 0.0
    near = rng.random(n) < 0.1
    z[near] = rng.choice([-1e-3, 1e-3, -0.05, 0.05], near.sum())
    d = rng.choice([0.0, 0.002, 0.010, 0.020], n)
    return np.column_stack([x, y, z, d, rng.uniform(0.5, 2.0, n)])


def _compare(old, cam, table, **kw):
    a, sa = old.render_image(cam, table, **kw)
    b, sb = analytic.render_image(cam, table, **kw)
    scale = a.max()
    assert scale > 0
    diff = np.abs(a - b)
    worst = np.unravel_index(np.argmax(diff), diff.shape)
    assert diff.max() <= REL * scale, (
        f"max |new - old| = {diff.max() / scale:.2e} of the peak at {worst}"
    )
    assert ((a > 0) != (b > 0)).sum() <= (
        diff > 0
    ).sum()  # no pixel lit by one alone beyond rounding
    for name in ("flux_total", "flux_on_sensor", "flux_off_sensor", "flux_off_mla"):
        assert getattr(sb, name) == pytest.approx(
            getattr(sa, name), rel=REL, abs=REL * sa.flux_total
        ), name
    # the same rectangles are live (a pair on the rim within ~1e-11 mm^2 may be counted on
    # either side by the new search: none in these fields)
    assert sb.evaluations == sa.evaluations
    return sa, sb


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_aligned_images_are_unchanged(old, seed):
    # a sensor of 191^2 px (1.05 mm) under the 1.1 mm MLA: the outer sub-images leave it
    cam = _camera("tiny", pixels=(191, 191))
    sa, _ = _compare(old, cam, _field(cam, 60, seed))
    # the fields reach the branches they are for: light off the sensor and off the MLA
    assert sa.flux_off_sensor > 0 and sa.flux_off_mla > 0


def test_shifted_mla_images_are_unchanged(old):
    cam = _camera("tiny", offset_um=(13.0, -7.0))
    assert cam.mla_rotation == 0.0 and cam.mla_offset != (0.0, 0.0)
    _compare(old, cam, _field(cam, 60, 4))


def test_rotated_and_shifted_mla_images_are_unchanged(old):
    cam = _camera("tiny-misaligned")
    assert cam.mla_rotation != 0.0
    _compare(old, cam, _field(cam, 25, 5))


def test_batching_and_threads_do_not_change_the_image(old):
    cam = _camera("tiny")
    table = _field(cam, 80, 6)
    ref, _ = old.render_image(cam, table, threads=1)
    for chunk, threads in ((1, 1), (7, 2), (1000, 2)):
        img, _ = analytic.render_image(cam, table, chunk=chunk, threads=threads)
        assert np.abs(img - ref).max() <= REL * ref.max(), (chunk, threads)


def test_paper_camera_image_is_unchanged(old):
    cam = _camera("paper")
    rng = np.random.default_rng(7)
    n = 300
    table = np.column_stack(
        [
            rng.uniform(-7.05, 7.05, n),
            rng.uniform(-7.05, 7.05, n),
            rng.uniform(-3.55, 3.55, n),
            np.full(n, 0.010),
            np.ones(n),
        ]
    )
    _compare(old, cam, table)


def test_contributions_are_unchanged(old):
    """lftrain.methods.weights builds MART's matrix from ``contributions``: the same (particle, pixel)
    entries with the same values (the order of the entries is free)."""
    cam = _camera("tiny")
    table = _field(cam, 40, 8)
    a = old.contributions(cam, table)
    b = analytic.contributions(cam, table)
    assert a.evaluations == b.evaluations
    shape = (table.shape[0], cam.pixels[1] + 400, cam.pixels[0] + 400)  # off-sensor entries too

    def dense(c):
        key = np.ravel_multi_index((c.pid, c.row + 200, c.col + 200), shape)
        uniq, inv = np.unique(key, return_inverse=True)
        return uniq, np.bincount(inv, weights=c.value)

    ka, va = dense(a)
    kb, vb = dense(b)
    lit_a, lit_b = ka[va > REL * va.max()], kb[vb > REL * va.max()]
    np.testing.assert_array_equal(lit_a, lit_b)
    full_a = dict(zip(ka, va, strict=True))
    got = np.array([full_a.get(k, 0.0) for k in kb])
    assert np.abs(got - vb).max() <= REL * va.max()
