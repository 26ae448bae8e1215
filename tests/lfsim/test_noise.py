"""Noise models: statistics with stated tolerances, clipping, determinism, dtypes, specs.

Tolerances: with N independent draws the standard error of a sample mean is sigma / sqrt(N) and
that of a sample variance is about var * sqrt(2 / N) (Gaussian-like data). Every bound below is
at least 5 standard errors, so a correct implementation fails with probability < 1e-6 (and the
seeds are fixed, so the tests are deterministic anyway); a wrong model (no read noise, std mu/2,
...) misses them by far more.
"""

import math

import numpy as np
import pytest

from lfsim.data.noise import (
    DEFAULT_BITS,
    DEFAULT_FULL_WELL_E,
    DEFAULT_READ_NOISE_E,
    NoiseSpec,
    camera_noise,
    gaussian_noise,
    sample_mu,
)

N_SIDE = 1000  # 10^6 pixels per statistics test
N = N_SIDE * N_SIDE


def rng(seed=1):
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------------------------
# gaussian_noise


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("mu", [0.002, 0.02])
def test_gaussian_noise_adds_mean_mu_and_std_mu_on_mid_grey(mu, dtype):
    # mid-grey 0.5 keeps 0.5 + mu +- 6 mu inside [0, 1] for mu <= 0.02: no clipping
    image = np.full((N_SIDE, N_SIDE), 0.5, dtype=dtype)
    added = gaussian_noise(image, mu, rng()).astype(np.float64) - 0.5
    se_mean = mu / math.sqrt(N)  # 2e-5 at mu = 0.02
    se_std = mu / math.sqrt(2 * N)
    # float32 rounding of values near 0.5 adds at most 3e-8 per pixel (uniform, zero mean)
    assert abs(added.mean() - mu) < 6 * se_mean
    assert abs(added.std() - mu) < 6 * se_std + 1e-7
    # a different model would be far outside: std mu / 2, or zero-mean noise
    assert abs(added.std() - mu / 2) > 100 * se_std
    assert abs(added.mean()) > 100 * se_mean


def test_gaussian_noise_clips_to_unit_range_and_clip_false_does_not():
    image = np.concatenate([np.zeros(50_000), np.ones(50_000)]).reshape(100, 1000)
    out = gaussian_noise(image, 0.2, rng())
    assert out.min() == 0.0 and out.max() == 1.0
    # N(0.2, 0.04) is < 0 with p = 0.16; 1 + N(0.2, 0.04) > 1 with p = 0.84
    assert 0.14 < np.mean(out[:50] == 0.0) < 0.18
    assert np.mean(out[50:] == 1.0) > 0.82
    raw = gaussian_noise(image, 0.2, rng(), clip=False)
    assert raw.min() < 0.0 and raw.max() > 1.0
    np.testing.assert_array_equal(np.clip(raw, 0, 1), out)


def test_gaussian_noise_is_deterministic_per_seed_and_independent_of_dtype():
    image = np.linspace(0, 1, 64 * 48).reshape(64, 48)
    a = gaussian_noise(image, 0.01, rng(7))
    b = gaussian_noise(image, 0.01, rng(7))
    c = gaussian_noise(image, 0.01, rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # the draws are made in float64, so a float32 image gets the same noise, rounded
    a32 = gaussian_noise(image.astype(np.float32), 0.01, rng(7))
    np.testing.assert_allclose(a32, a, atol=1e-7)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_gaussian_noise_keeps_dtype_and_batch_shape(dtype):
    batch = np.full((3, 20, 30), 0.5, dtype=dtype)
    out = gaussian_noise(batch, 0.02, rng())
    assert out.dtype == dtype and out.shape == batch.shape
    assert out is not batch
    # every image of the batch gets its own noise
    assert not np.array_equal(out[0], out[1])
    np.testing.assert_array_equal(batch, 0.5)  # the input is untouched


def test_gaussian_noise_mu_zero_is_a_copy_without_draws():
    image = np.linspace(-0.5, 1.5, 100, dtype=np.float32).reshape(10, 10)  # not clipped either
    g = rng()
    state = g.bit_generator.state
    out = gaussian_noise(image, 0.0, g)
    assert out is not image and out.dtype == image.dtype
    np.testing.assert_array_equal(out, image)
    assert g.bit_generator.state == state


@pytest.mark.parametrize("mu", [-0.01, 1.5, float("nan"), "0.1", True])
def test_gaussian_noise_rejects_bad_mu(mu):
    with pytest.raises(ValueError, match="mu"):
        gaussian_noise(np.zeros((4, 4)), mu, rng())


def test_gaussian_noise_rejects_bad_image_and_rng():
    with pytest.raises(TypeError, match="image"):
        gaussian_noise(np.zeros((4, 4), dtype=np.uint16), 0.01, rng())
    with pytest.raises(TypeError, match="image"):
        gaussian_noise([[0.5]], 0.01, rng())
    with pytest.raises(TypeError, match="rng"):
        gaussian_noise(np.zeros((4, 4)), 0.01, 42)


# --------------------------------------------------------------------------------------------
# sample_mu


def test_sample_mu_is_log_uniform_over_the_paper_range():
    g = rng(3)
    mus = np.array([sample_mu(g) for _ in range(20_000)])
    assert mus.min() >= 0.002 and mus.max() <= 0.02
    # log-uniform: ln(mu) uniform on [ln 0.002, ln 0.02]; fraction below x is
    # ln(x / 0.002) / ln(10). Standard error of a fraction: sqrt(p (1 - p) / n) < 0.0036.
    assert abs(np.mean(mus < 0.004) - math.log(2) / math.log(10)) < 0.02  # 0.301
    assert abs(np.mean(mus < math.sqrt(0.002 * 0.02)) - 0.5) < 0.02
    # a uniform draw would give 0.111 below 0.004
    assert sample_mu(rng(5)) == sample_mu(rng(5))
    assert sample_mu(g, 0.2, 0.2) == 0.2


@pytest.mark.parametrize(
    ("low", "high", "name"), [(0.0, 0.02, "low"), (0.02, 0.01, "high"), (0.01, 1.5, "high")]
)
def test_sample_mu_rejects_bad_range(low, high, name):
    with pytest.raises(ValueError, match=name):
        sample_mu(rng(), low, high)


# --------------------------------------------------------------------------------------------
# camera_noise

TOP = 2**DEFAULT_BITS - 1
Q_VAR = 1.0 / (12 * TOP**2)  # quantisation variance of the normalised output


def expected_var(lam, read=DEFAULT_READ_NOISE_E, fw=DEFAULT_FULL_WELL_E):
    """Output variance in the linear range: shot + read noise, scaled, plus quantisation."""
    return (lam + read**2) / fw**2 + Q_VAR


@pytest.mark.parametrize(
    ("flux", "read"),
    [
        (0.5, DEFAULT_READ_NOISE_E),  # 10^4 e-: shot-noise dominated
        (0.005, DEFAULT_READ_NOISE_E),  # 100 e-: read noise is 20 % of the variance
        (0.5, 0.0),  # no read noise (at low flux the integer electrons alias with the DN grid)
    ],
)
def test_camera_noise_variance_is_shot_plus_read_noise(flux, read):
    lam = flux * DEFAULT_FULL_WELL_E
    image = np.full((N_SIDE, N_SIDE), flux)
    out = camera_noise(image, rng(), read_noise_e=read).astype(np.float64)
    var = expected_var(lam, read)
    # the mean is unbiased (rint), far from both clip bounds (>= 8 sigma from 0 here)
    assert abs(out.mean() - flux) < 6 * math.sqrt(var / N)
    # sample variance: standard error var * sqrt(2 / N) = 0.14 % of var; allow 1 %
    assert out.var() == pytest.approx(var, rel=0.01)
    if read > 0 and flux < 0.01:  # the read noise is visible: shot noise alone is 20 % less
        assert out.var() > 1.1 * expected_var(lam, 0.0)


def test_camera_noise_output_is_quantised_float32_in_unit_range():
    image = np.linspace(0.0, 1.5, 200 * 300).reshape(200, 300)  # dark to saturated
    out = camera_noise(image, rng())
    assert out.dtype == np.float32 and out.shape == image.shape
    assert out.min() == 0.0 and out.max() == 1.0
    dn = out.astype(np.float64) * TOP
    # float32 rounding of k / 4095 is < 4095 * 6e-8 = 2.4e-4 DN
    np.testing.assert_allclose(dn, np.rint(dn), atol=1e-3)
    out8 = camera_noise(image, rng(), bits=8)
    dn8 = out8.astype(np.float64) * 255
    np.testing.assert_allclose(dn8, np.rint(dn8), atol=1e-4)
    assert len(np.unique(out8)) <= 256


def test_camera_noise_saturates_and_dark_is_zero_without_read_noise():
    assert np.all(camera_noise(np.full((50, 50), 2.0), rng()) == 1.0)
    np.testing.assert_array_equal(camera_noise(np.zeros((50, 50)), rng(), read_noise_e=0.0), 0.0)


def test_camera_noise_photons_per_unit_sets_the_exposure():
    # 10x fewer electrons per unit -> the same relative signal with 10x the shot-noise variance
    image = np.full((500, 500), 0.5)
    out = camera_noise(image, rng(), photons_per_unit=2000.0, read_noise_e=0.0)
    # expected mean 2000 * 0.5 / 20000 = 0.05 of full scale; variance 1000 / 20000^2
    assert out.mean() == pytest.approx(0.05, abs=1e-4)
    assert out.var() == pytest.approx(1000 / DEFAULT_FULL_WELL_E**2 + Q_VAR, rel=0.02)


def test_camera_noise_is_deterministic_per_seed():
    image = np.random.default_rng(0).random((40, 60)).astype(np.float32)
    np.testing.assert_array_equal(camera_noise(image, rng(4)), camera_noise(image, rng(4)))
    assert not np.array_equal(camera_noise(image, rng(4)), camera_noise(image, rng(5)))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"full_well_e": 0.0}, "full_well_e"),
        ({"full_well_e": -5.0}, "full_well_e"),
        ({"full_well_e": float("inf")}, "full_well_e"),
        ({"photons_per_unit": 0.0}, "photons_per_unit"),
        ({"read_noise_e": -1.0}, "read_noise_e"),
        ({"bits": 0}, "bits"),
        ({"bits": 25}, "bits"),
        ({"bits": 12.0}, "bits"),
        ({"bits": True}, "bits"),
    ],
)
def test_camera_noise_rejects_bad_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        camera_noise(np.zeros((4, 4)), rng(), **kwargs)


def test_camera_noise_rejects_bad_flux():
    with pytest.raises(ValueError, match="flux_image"):
        camera_noise(np.full((4, 4), -0.1), rng())
    with pytest.raises(ValueError, match="flux_image"):
        camera_noise(np.full((4, 4), np.nan), rng())
    with pytest.raises(TypeError, match="flux_image"):
        camera_noise(np.zeros((4, 4), dtype=np.int32), rng())


# --------------------------------------------------------------------------------------------
# NoiseSpec


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("none", NoiseSpec()),
        ("gaussian:0.01", NoiseSpec("gaussian", mu=0.01)),
        (" gaussian : mu=0.2 ", NoiseSpec("gaussian", mu=0.2)),
        ("camera", NoiseSpec("camera")),
        ("camera:read_noise_e=3,bits=12", NoiseSpec("camera", read_noise_e=3.0, bits=12)),
        (
            "camera:full_well_e=1e4, photons_per_unit=5000",
            NoiseSpec("camera", full_well_e=1e4, photons_per_unit=5000.0),
        ),
    ],
)
def test_noise_spec_parse(text, spec):
    parsed = NoiseSpec.parse(text)
    assert parsed == spec
    assert NoiseSpec.parse(parsed.to_text()) == parsed
    assert NoiseSpec.from_attrs(parsed.to_attrs()) == parsed


def test_noise_spec_camera_defaults_are_explicit_in_the_attrs():
    spec = NoiseSpec.parse("camera:full_well_e=10000")
    assert spec.photons_per_unit == 10000.0  # None resolves to the full well
    assert spec.to_attrs() == {
        "noise_kind": "camera",
        "noise_full_well_e": 10000.0,
        "noise_photons_per_unit": 10000.0,
        "noise_read_noise_e": DEFAULT_READ_NOISE_E,
        "noise_bits": DEFAULT_BITS,
    }
    assert NoiseSpec.parse("gaussian:0.01").to_attrs() == {
        "noise_kind": "gaussian",
        "noise_mu": 0.01,
    }
    assert NoiseSpec().to_attrs() == {"noise_kind": "none"}


def test_noise_spec_attrs_are_flat_scalars_and_read_back_from_numpy_types():
    spec = NoiseSpec("camera", read_noise_e=2.5, bits=10)
    attrs = spec.to_attrs()
    assert all(isinstance(k, str) and k.startswith("noise_") for k in attrs)
    assert all(type(v) in (str, int, float) for v in attrs.values())
    # as h5py returns them, mixed with a sample's other attributes
    stored = {
        k: (np.int64(v) if isinstance(v, int) else np.float64(v) if isinstance(v, float) else v)
        for k, v in attrs.items()
    }
    stored["raw_scale"] = np.float64(3.0)
    assert NoiseSpec.from_attrs(stored) == spec
    assert NoiseSpec.from_attrs({"raw_scale": 1.0}) == NoiseSpec()


@pytest.mark.parametrize(
    ("attrs", "match"),
    [
        ({"noise_mu": 0.1}, "noise_kind"),
        ({"noise_kind": "poisson"}, "noise_kind"),
        ({"noise_kind": "gaussian", "noise_mu": 0.1, "noise_bits": 12}, "noise_bits"),
    ],
)
def test_noise_spec_from_attrs_rejects_inconsistent_attrs(attrs, match):
    with pytest.raises(ValueError, match=match):
        NoiseSpec.from_attrs(attrs)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("gauss:0.01", "unknown kind 'gauss'"),
        ("gaussian", "needs a level"),
        ("gaussian:", "nothing after"),
        ("gaussian:abc", "mu must be a number"),
        ("gaussian:0", "mu must be > 0"),
        ("gaussian:1.5", r"mu must be in \[0, 1\]"),
        ("gaussian:0.01,0.02", "'0.02' is not KEY=VALUE"),
        ("camera:bits=12.5", "bits must be an integer"),
        ("camera:gain=2", "unknown parameter 'gain'"),
        ("camera:read_noise_e=-3", "read_noise_e must be >= 0"),
        ("camera:bits=8,bits=10", "bits given twice"),
        ("none:mu=0.1", "unknown parameter 'mu'"),
    ],
)
def test_noise_spec_parse_errors_name_the_bad_part(text, match):
    with pytest.raises(ValueError, match=match):
        NoiseSpec.parse(text)


def test_noise_spec_rejects_parameters_of_another_kind():
    with pytest.raises(ValueError, match="mu does not apply"):
        NoiseSpec("camera", mu=0.01)
    with pytest.raises(ValueError, match="bits does not apply"):
        NoiseSpec("gaussian", mu=0.01, bits=8)
    with pytest.raises(ValueError, match="kind"):
        NoiseSpec("salt")  # type: ignore[arg-type]


def test_noise_spec_apply_matches_the_functions():
    image = np.random.default_rng(0).random((30, 40)).astype(np.float32)
    out = NoiseSpec("gaussian", mu=0.01).apply(image, rng(2))
    np.testing.assert_array_equal(out, gaussian_noise(image, 0.01, rng(2)))
    out = NoiseSpec("camera", bits=10).apply(image, rng(2))
    np.testing.assert_array_equal(out, camera_noise(image, rng(2), bits=10))
    out = NoiseSpec().apply(image, rng(2))
    assert out is not image
    np.testing.assert_array_equal(out, image)
