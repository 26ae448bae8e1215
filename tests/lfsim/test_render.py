"""Mitsuba rendering: the fast forward kernel, ptracer, against the analytic tracer."""

import numpy as np
import pytest

from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image
from lfsim.renderers.render import WEIGHT_ONE, render_mitsuba, render_ptracer
from lfsim.renderers.scene import load_scene, sensor_of
from tests.helpers import CONFIGS, chi2_score

D10 = 0.010


@pytest.fixture(scope="module")
def tiny_scene():
    return load_scene(CONFIGS.parent / "scenes" / "tiny.xml")


def field(cfg, c=1.0, seed=3):
    return generate_particles(cfg, c, seed)


def test_scene_loads_from_xml_with_config_numbers(tiny_scene, tiny_cam):
    sensor = sensor_of(tiny_scene)
    assert sensor.camera == tiny_cam
    assert list(sensor.film().size()) == [201, 201]


def test_fast_kernel_matches_analytic_within_noise(tiny_scene, tiny_cfg, tiny_cam):
    table = field(tiny_cfg, 0.6)
    exact, st = render_image(tiny_cam, table)
    n = 1 << 17
    res = render_mitsuba(tiny_scene, table, n, seed=11, sampling="independent")
    # flux: every ray carries its particle's quantised intensity; the rays that miss the MLA
    # are the only ones lost
    assert res.flux_total == pytest.approx(table[:, 4].sum(), rel=1e-6)
    assert res.flux_on_sensor == pytest.approx(st.flux_on_sensor, rel=5 / np.sqrt(n * len(table)))
    score, dark = chi2_score(res.image, exact, n)
    assert score < 5, score
    # no light where the analytic image is dark, but for the sensor shift the tracer neglects
    assert dark < 1e-3 * res.flux_on_sensor
    assert np.corrcoef(res.image.ravel(), exact.ravel())[0, 1] > 0.995


def test_criterion_rejects_a_wrong_image(tiny_scene, tiny_cfg, tiny_cam):
    table = field(tiny_cfg, 0.6)
    exact, _ = render_image(tiny_cam, table)
    res = render_mitsuba(tiny_scene, table, 1 << 17, seed=11, sampling="independent")
    # the image one pixel off, or 5 % too bright, is told apart from noise
    assert chi2_score(np.roll(res.image, 1, axis=1), exact, 1 << 17)[0] > 50
    assert chi2_score(res.image * 1.05, exact, 1 << 17)[0] > 10


def test_error_falls_as_one_over_root_n_and_stratified_beats_independent(
    tiny_scene, tiny_cfg, tiny_cam
):
    table = field(tiny_cfg, 0.2)
    exact, _ = render_image(tiny_cam, table)

    def err(n, sampling, seed):
        img = render_mitsuba(tiny_scene, table, n, seed=seed, sampling=sampling).image
        return np.abs(img - exact).sum() / exact.sum()

    ns = [1 << 10, 1 << 13, 1 << 16]
    e = [np.mean([err(n, "independent", s) for s in range(3)]) for n in ns]
    slope = np.polyfit(np.log(ns), np.log(e), 1)[0]
    assert -0.6 < slope < -0.4, slope  # independent samples: N^-1/2
    assert err(1 << 16, "stratified", 0) < 0.7 * e[-1]


def test_same_seed_same_bytes_whatever_the_batching(tiny_scene, tiny_cfg):
    table = field(tiny_cfg, 1.0)
    a = render_mitsuba(tiny_scene, table, 4096, seed=7).image
    b = render_mitsuba(tiny_scene, table, 4096, seed=7, batch_rays=1000).image
    c = render_mitsuba(
        load_scene(CONFIGS.parent / "scenes" / "tiny.xml"), table, 4096, seed=7
    ).image
    assert a.tobytes() == b.tobytes() == c.tobytes()
    d = render_mitsuba(tiny_scene, table, 4096, seed=8).image
    assert not np.array_equal(a, d)
    # a particle's rays depend only on (seed, its index): rendering a prefix of the table alone
    # gives that prefix's share of the image exactly
    head = render_mitsuba(tiny_scene, table[:3], 4096, seed=7).image
    rest = render_mitsuba(tiny_scene, table, 4096, seed=7).image - head
    assert (rest >= -1e-15).all()


def test_weights_are_integers_of_the_intensity(tiny_scene, tiny_cfg):
    table = field(tiny_cfg, 0.2)
    res = render_mitsuba(tiny_scene, table, 1000, seed=1)
    counts = res.image * WEIGHT_ONE * 1000
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-3)


def test_empty_field_and_field_outside_the_view(tiny_scene):
    res = render_mitsuba(tiny_scene, np.zeros((0, 5)), 1000, seed=1)
    assert res.image.shape == (201, 201) and res.image.sum() == 0
    far = np.array([[40.0, 0.0, 0.0, D10, 1.0]])
    res = render_mitsuba(tiny_scene, far, 1000, seed=1)
    assert res.image.sum() == 0 and res.flux_total == pytest.approx(1.0)


def test_ptracer_agrees_with_the_fast_kernel(tiny_scene, tiny_cfg, tiny_cam):
    table = field(tiny_cfg, 0.4)
    exact, _ = render_image(tiny_cam, table)
    n = 1 << 16
    fast = render_mitsuba(tiny_scene, table, n, seed=2).image
    pt = render_ptracer(tiny_scene, table, n, seed=2)
    assert pt.flux_on_sensor == pytest.approx(fast.sum(), rel=0.02)
    # ptracer picks particles by intensity, so its rays per particle vary: judge it by its own
    # mean ray count per unit flux
    rays_per_flux = pt.rays / table[:, 4].sum()
    assert chi2_score(pt.image, exact, rays_per_flux)[0] < 5
    assert np.corrcoef(pt.image.ravel(), fast.ravel())[0, 1] > 0.99


def test_normalise_is_the_float32_of_the_quotient():
    """normalise divides into a float32 array directly: the bytes of the plain
    (image / peak).astype(float32), for float64 and float32 images; an empty or dark image
    keeps the scale 1."""
    from lfsim.renderers.render import normalise

    rng = np.random.default_rng(3)
    for image in (rng.random((31, 17)) * 3.7, (rng.random((8, 9)) * 0.3).astype(np.float32)):
        raw, scale = normalise(image)
        assert scale == float(image.max())
        want = (image / scale).astype(np.float32)
        assert raw.dtype == np.float32 and raw.tobytes() == want.tobytes()
    for dark in (np.zeros((3, 4)), np.zeros((0, 5))):
        raw, scale = normalise(dark)
        assert scale == 1.0 and raw.shape == dark.shape and not raw.any()
