"""Random particle fields."""

import dataclasses

import numpy as np
import pytest

from lfsim.fields.particles import COLUMNS, generate_particles, illumination, particle_count


def test_counts_follow_the_concentration(paper_cfg):
    assert particle_count(paper_cfg, 0.1) == 1988  # DESIGN.md §4
    assert particle_count(paper_cfg, 1.0) == 19881
    with pytest.raises(ValueError, match="concentration_ppm"):
        particle_count(paper_cfg, 0.0)


def test_table_layout_and_bounds(paper_cfg):
    t = generate_particles(paper_cfg, 0.5, seed=1)
    assert t.shape == (particle_count(paper_cfg, 0.5), len(COLUMNS)) and t.dtype == np.float64
    half = np.array(paper_cfg.volume.size_mm) / 2
    assert (np.abs(t[:, :3]) <= half).all()
    # uniform: each half of the volume holds about half the particles (binomial, 5 sigma)
    n = t.shape[0]
    for axis in range(3):
        assert abs((t[:, axis] > 0).sum() - n / 2) < 5 * np.sqrt(n / 4)
    np.testing.assert_array_equal(t[:, 3], 0.010)


def test_seeded_and_reproducible(paper_cfg):
    a = generate_particles(paper_cfg, 0.3, seed=42)
    np.testing.assert_array_equal(a, generate_particles(paper_cfg, 0.3, seed=42))
    assert not np.array_equal(a, generate_particles(paper_cfg, 0.3, seed=43))
    ss = np.random.SeedSequence(42)
    np.testing.assert_array_equal(a, generate_particles(paper_cfg, 0.3, seed=ss))


def test_intensity_model(paper_cfg):
    t = generate_particles(paper_cfg, 0.2, seed=2)
    so = 200.0
    # top-hat, fixed diameter: only the aperture's solid angle varies, as 1 / (s_o + z)^2
    np.testing.assert_allclose(t[:, 4], (so / (so + t[:, 2])) ** 2, rtol=1e-14)


def test_gaussian_illumination(paper_cfg):
    cfg = dataclasses.replace(
        paper_cfg,
        particles=dataclasses.replace(
            paper_cfg.particles, illumination="gaussian", illumination_sigma_mm=1.5
        ),
    )
    assert illumination(cfg, 0.0) == 1.0
    assert illumination(cfg, 1.5) == pytest.approx(np.exp(-0.5))
    t = generate_particles(cfg, 0.2, seed=3)
    np.testing.assert_allclose(
        t[:, 4], np.exp(-0.5 * (t[:, 2] / 1.5) ** 2) * (200 / (200 + t[:, 2])) ** 2
    )


def test_lognormal_diameters(paper_cfg):
    cfg = dataclasses.replace(
        paper_cfg,
        particles=dataclasses.replace(
            paper_cfg.particles, diameter_distribution="lognormal", diameter_sigma=0.3
        ),
    )
    t = generate_particles(cfg, 1.0, seed=4)
    logd = np.log(t[:, 3] / 0.010)
    n = t.shape[0]
    assert abs(np.median(logd)) < 5 * 0.3 * 1.25 / np.sqrt(n)  # median d = 10 um
    assert np.std(logd) == pytest.approx(0.3, rel=5 / np.sqrt(2 * n))
    # intensity scales with the scattering cross-section, d^2
    np.testing.assert_allclose(t[:, 4], (t[:, 3] / 0.010) ** 2 * (200 / (200 + t[:, 2])) ** 2)
