"""PSF cross-check: metrics, convergence at the hard cases, numerical stability, the sweep CLI."""

import json

import numpy as np
import pytest

from lfsim.camera.optics import trace_rays
from lfsim.cli import main
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image, render_psf
from lfsim.renderers.render import render_mitsuba, render_ptracer
from lfsim.renderers.scene import load_scene, sensor_of
from lfsim.tools.psf import compare, comparison_window, parse_range, ssim
from tests.helpers import CONFIGS, check_independent_psf, chi2_score, config_argv

D10 = 0.010


@pytest.fixture(scope="module")
def paper_scene():
    return load_scene(CONFIGS.parent / "scenes" / "paper.xml")


def test_ssim_properties():
    rng = np.random.default_rng(0)
    ref = np.zeros((40, 40))
    ref[10:30, 12:28] = 1.0
    assert ssim(ref, ref) == pytest.approx(1.0)
    # SSIM is harsh on flat regions: noise of 1 % of the range there already costs ~0.1
    noisy = [ref + s * rng.standard_normal(ref.shape) for s in (0.001, 0.01, 0.1)]
    vals = [ssim(n, ref, data_range=1.0) for n in noisy]
    assert vals[0] > 0.99 and vals[0] > vals[1] > vals[2]
    assert ssim(noisy[1], ref, 1.0) == pytest.approx(ssim(ref, noisy[1], 1.0))  # symmetric


def test_compare_reports_shift_and_flux():
    ref = np.zeros((30, 30))
    ref[10:15, 10:15] = 1.0
    m = compare(np.roll(ref, 2, axis=1) * 1.1, ref)
    assert m["centroid_offset_px"] == pytest.approx(2.0)
    assert m["flux_diff"] == pytest.approx(0.1)
    # 15 overlapping px differ by 0.1, 10 px lose 1, 10 px gain 1.1: 22.5 of a flux of 25
    assert m["rel_l1"] == pytest.approx((15 * 0.1 + 10 * 1 + 10 * 1.1) / 25)


def test_parse_range():
    assert parse_range("-1:1:0.5") == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert parse_range("0,2.5") == [0.0, 2.5]
    with pytest.raises(ValueError):
        parse_range("1:0:1")


HARD = {
    "focus, lens centre": (0.0, 0.0, 0.0),
    "focus, lens edge": (0.05, 0.3, 0.0),
    "focus, lens corner": (0.05, 0.05, 0.0),
    "near focus, lens corner": (0.05, 0.05, 1e-3),
    # |A| R = p / 2: the aperture's rim maps onto the lens edges
    "rim on lens edges": (0.0, 0.0, 0.004 * 200**2 / (200 - 0.004 * 200)),
    "field edge, z = 10": (7.0, 7.0, 10.0),
}


@pytest.mark.parametrize("name", list(HARD))
def test_mitsuba_psf_matches_analytic_at_the_hard_cases(paper_scene, paper_cam, name):
    x, y, z = HARD[name]
    # independent rays: a chi-square test against the exact PSF, all light in the window
    ind, ref, table, window = check_independent_psf(paper_scene, paper_cam, x, y, z, D10)
    # the low-discrepancy sampler is closer at the same ray count
    ld = render_mitsuba(paper_scene, table, 1 << 18, seed=1, sampling="lowdiscrepancy", crop=window)
    assert compare(ld.image, ref)["rel_l1"] < compare(ind.image, ref)["rel_l1"]


def test_rim_case_is_the_rim(paper_cam):
    z = HARD["rim on lens edges"][2]
    assert abs(
        float(paper_cam.axis_map(0.0, z).mla_slope)
    ) * paper_cam.aperture_radius == pytest.approx(0.05)


def test_light_spilling_off_the_sensor(paper_scene, paper_cam):
    # lens 164's sub-image is cut by the sensor's edge (25 % of it falls off)
    x, y, z = -8.2, 0.0, 0.0
    psf = render_psf(paper_cam, x, y, z, D10)
    assert psf.stats.flux_off_sensor > 0.2
    n = 1 << 18
    res = render_mitsuba(
        paper_scene, np.array([[x, y, z, D10, 1.0]]), n, seed=2, sampling="independent"
    )
    full = psf.full(paper_cam)
    assert res.flux_on_sensor == pytest.approx(psf.stats.flux_on_sensor, abs=5 * np.sqrt(0.25 / n))
    r0, c0, h, w = comparison_window(psf, paper_cam)
    assert chi2_score(res.image[r0 : r0 + h, c0 : c0 + w], full[r0 : r0 + h, c0 : c0 + w], n)[0] < 5


@pytest.mark.parametrize("sampling", ["independent", "lowdiscrepancy"])
def test_psf_error_converges_at_the_sampler_rate(paper_scene, paper_cam, sampling):
    x, y, z = 0.2137, -0.1432, 1.7
    psf = render_psf(paper_cam, x, y, z, D10)
    r0, c0, h, w = comparison_window(psf, paper_cam)
    ref = psf.full(paper_cam)[r0 : r0 + h, c0 : c0 + w]
    ns = [1 << 10, 1 << 13, 1 << 16]
    errs = []
    for n in ns:
        e = [
            compare(
                render_mitsuba(
                    paper_scene,
                    np.array([[x, y, z, D10, 1.0]]),
                    n,
                    seed=s,
                    sampling=sampling,
                    crop=(r0, c0, h, w),
                ).image,
                ref,
            )["rel_l1"]
            for s in range(3)
        ]
        errs.append(np.mean(e))
    slope = np.polyfit(np.log(ns), np.log(errs), 1)[0]
    if sampling == "independent":
        assert -0.6 < slope < -0.4, slope  # N^-1/2
    else:
        assert slope < -0.6, slope  # better than N^-1/2


@pytest.mark.parametrize(
    ("x0", "y0", "z"), [(7.0, 7.0, 0.0), (7.0, 7.0, -50.0), (7.0, 7.0, 50.0), (0.0, 0.0, -50.0)]
)
def test_float32_transfer_is_enough(paper_scene, paper_cam, x0, y0, z):
    import mitsuba as mi

    sensor = sensor_of(paper_scene)
    rng = np.random.default_rng(0)
    n = 100_000
    r = np.sqrt(rng.random(n)) * 12.5
    t = rng.random(n) * 2 * np.pi
    a, b = r * np.cos(t), r * np.sin(t)
    ref = trace_rays(paper_cam, x0, y0, z, a, b)  # float64
    p = mi.Point3f(
        mi.Float(np.full(n, x0, np.float32)),
        mi.Float(np.full(n, y0, np.float32)),
        mi.Float(np.full(n, paper_cam.object_distance + z, np.float32)),
    )
    uv, ok = sensor.transfer(p, mi.Float(a.astype(np.float32)), mi.Float(b.astype(np.float32)))
    col = np.asarray(uv.x) - paper_cam.pixels[0] / 2
    want = ref["sensor"][:, 0] / paper_cam.pixel
    ok = np.asarray(ok) & ref["on_mla"]
    err = np.abs(col - want)[ok]
    same_lens = err < 1.0
    # float32 places a ray within 1e-3 px of where float64 does, but for the rays within a few
    # nm of a lens edge, which may pick the neighbouring lens: at most 1e-3 of them
    assert np.max(err[same_lens]) < 1e-3
    assert (~same_lens).mean() < 1e-3


def test_dense_field_does_not_overflow_or_saturate():
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera

    cfg = load_config(CONFIGS / "small.toml")
    cam = Camera.from_config(cfg)
    table = generate_particles(cfg, 10.0, seed=3)  # C = 10 ppm: 6,250 particles
    exact, st = render_image(cam, table)
    assert np.isfinite(exact).all() and exact.sum() == pytest.approx(st.flux_on_sensor)
    scene = load_scene(cfg)
    n = 1 << 12
    res = render_mitsuba(scene, table, n, seed=4)
    assert np.isfinite(res.image).all()
    assert res.flux_on_sensor == pytest.approx(st.flux_on_sensor, rel=5 / np.sqrt(n * len(table)))
    assert np.corrcoef(res.image.ravel(), exact.ravel())[0, 1] > 0.99
    with pytest.raises(ValueError, match="uint64"):
        render_mitsuba(scene, table, 1 << 40, seed=4)


def test_ptracer_matches_at_a_hard_case(paper_cam):
    tiny = load_scene(CONFIGS.parent / "scenes" / "tiny.xml")
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera

    cam = Camera.from_config(load_config(CONFIGS / "tiny.toml"))
    table = np.array([[0.05, 0.05, 0.0, D10, 1.0], [0.0, 0.0, 3.0, D10, 1.0]])
    exact, _ = render_image(cam, table)
    pt = render_ptracer(tiny, table, 1 << 17, seed=3)
    assert chi2_score(pt.image, exact, pt.rays / 2)[0] < 5


def test_sweep_command_writes_report_and_figures(tmp_path, capsys):
    out = tmp_path / "psf"
    argv = config_argv("psf", "tiny", "--sweep", "--depths=-1:1:1", "--positions", "0,0;0.05,0")
    argv += ["--rays", "256,4096", "--sampling", "independent,lowdiscrepancy"]
    rc = main([*argv, "--image-rays", "256", "--out", str(out)])
    assert rc == 0
    rows = json.loads((out / "report.json").read_text())
    need = {"depth_mm", "x_mm", "y_mm", "renderer", "rays", "sampler", "ssim", "rel_l1", "seconds"}
    assert all(need <= set(r) for r in rows)
    psf_rows = [r for r in rows if r["kind"] == "psf"]
    assert len(psf_rows) == 3 * 2 * (1 + 2 * 2)
    assert {r["renderer"] for r in rows} == {"analytic", "mitsuba"}
    assert (out / "report.csv").read_text().startswith("kind,position,x_mm")
    for name in ("ssim_vs_depth.png", "pareto.png", "psf_thumbnails_(0,_0).png"):
        assert (out / name).stat().st_size > 5000
    assert "worst SSIM" in capsys.readouterr().out


def test_sweep_bad_arguments(tmp_path, capsys):
    base = ["psf", "--config", str(CONFIGS / "tiny.toml"), "--out", str(tmp_path / "o")]
    for extra, words in (
        ([], "either --point"),
        (["--sweep", "--point", "0,0,0"], "either --point"),
        (["--sweep", "--depths", "3:1:1"], "--depths"),
        (["--sweep", "--rays", "0"], "--rays"),
        (["--sweep", "--sampling", "sobol"], "--sampling"),
        (["--sweep", "--positions", "1"], "--positions"),
    ):
        assert main(base + extra) == 2
        assert words in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
