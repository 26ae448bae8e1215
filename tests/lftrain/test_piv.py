"""lftrain.piv: the 3-D correlator on known truths, and ``lftrain piv`` (files, bad input).

Tolerances come from benchmarks/piv.py (docs/piv.md): with 16³ windows, sigma = 1 voxel and 10
particles per window, 3 passes give an RMS error of 0.01-0.02 voxel per component on uniform
shifts (edge windows included); the tests allow three times that. A single pass without
deformation has a bias of ~0.1 voxel at such shifts, so a broken deformation fails them.
"""

from __future__ import annotations

import base64
import re
import struct

import h5py
import numpy as np
import pytest

import lftrain.cli.piv as cli_piv
import lftrain.piv.field as field_mod
from lftrain.cli import main
from lftrain.lfdnn.reconstruct import Reconstruction, write_volume
from lftrain.piv.core import (
    FLAG_NO_PEAK,
    FLAG_OUTLIER,
    PIVSettings,
    correlate_volumes,
    correlate_windows,
    find_peaks,
    normalised_median_test,
    replace_outliers,
    subvoxel_offset,
    window_grid,
)
from lftrain.piv.field import read_field
from lftrain.piv.synthetic import abc_flow, synthetic_pair, uniform
from tests.helpers import run_cli

SPACING_MM = 0.1


def _errors(result, truth_xyz):
    """(bias, rms) per component (u, v, w) of a uniform shift."""
    d = result.disp_zyx[::-1]  # (u, v, w)
    e = d - np.asarray(truth_xyz)[:, None, None, None]
    return np.nanmean(e, axis=(1, 2, 3)), np.sqrt(np.nanmean(e**2, axis=(1, 2, 3)))


# ---- the pieces ------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.7, 1.4, 3.0])
def test_gaussian_peak_fit_is_exact_on_a_sampled_gaussian(sigma):
    x0 = np.linspace(-0.49, 0.49, 23)
    c = [np.exp(-((k - x0) ** 2) / (2 * sigma**2)) for k in (-1, 0, 1)]
    np.testing.assert_allclose(subvoxel_offset(*c), x0, atol=1e-12)


def test_peak_fit_falls_back_to_the_parabola_where_a_neighbour_is_not_positive():
    x0 = np.array([0.05, 0.2, 0.4])
    a = (1 + x0) ** 2  # a parabola A - (k - x0)^2 that is 0 at k = -1
    cm, c0, cp = (a - (k - x0) ** 2 for k in (-1, 0, 1))
    assert np.all(cm <= 1e-12)
    np.testing.assert_allclose(subvoxel_offset(cm, c0, cp), x0, atol=1e-12)
    # flat: no curvature, no offset (and no NaN)
    assert subvoxel_offset(np.ones(1), np.ones(1), np.ones(1))[0] == 0.0


def test_circular_correlation_finds_an_integer_shift_exactly():
    rng = np.random.default_rng(0)
    a = rng.random((2, 16, 16, 16)).astype(np.float32)
    shift = (2, -3, 5)  # (z, y, x)
    b = np.roll(a, shift, axis=(1, 2, 3))
    b[1] = 0.5  # a flat window: no correlation
    r, ok = correlate_windows(a, b, workers=1)
    disp, peak, ratio = find_peaks(r, ok)
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(disp[0], shift, atol=1e-9)
    assert peak[0] == pytest.approx(1.0, abs=1e-5)  # normalised: the same pattern peaks at 1
    assert ratio[0] > 2
    assert np.all(np.isnan(disp[1])) and np.isnan(peak[1])


def test_masked_correlation_is_the_zero_mean_one_over_the_mask_and_leaves_its_inputs():
    """With a mask, R is the correlation of the windows made zero-mean over the masked voxels
    and zero outside (computed here directly, in float64); the same with a thread pool; the
    inputs are not changed unless ``overwrite``."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(1)
    a = (rng.random((3, 8, 8, 8)) + 2.0).astype(np.float32)  # a large mean: the DC term matters
    b = np.roll(a, (1, 0, -2), axis=(1, 2, 3)) + 0.1 * rng.random(a.shape).astype(np.float32)
    mask = np.ones(a.shape, dtype=bool)
    mask[1, :2] = False  # window 1 is cut along z
    a0, b0 = a.copy(), b.copy()
    r, ok = correlate_windows(a, b, mask, workers=1)
    assert np.array_equal(a, a0) and np.array_equal(b, b0)
    for k in range(3):
        m = mask[k].astype(np.float64)
        x = (a[k] - (a[k] * m).sum() / m.sum()) * m
        y = (b[k] - (b[k] * m).sum() / m.sum()) * m
        want = np.real(np.fft.ifftn(np.conj(np.fft.fftn(x)) * np.fft.fftn(y)))
        want /= np.sqrt((x**2).sum() * (y**2).sum())
        np.testing.assert_allclose(r[k], want, atol=1e-5)
    with ThreadPoolExecutor(2) as pool:
        r2, ok2 = correlate_windows(a.copy(), b.copy(), mask, 1, overwrite=True, pool=pool)
    np.testing.assert_allclose(r2, r, atol=1e-6)
    assert ok.tolist() == ok2.tolist() == [True, True, True]


def test_window_grid_of_the_paper_volume():
    # DESIGN.md §8: 141 x 141 x 71 voxels, 16^3 at 50 %: 16 x 16 x 7 vectors
    g = window_grid((71, 141, 141), (16, 16, 16), 0.5)
    assert g.shape == (7, 16, 16) and g.step_zyx == (8, 8, 8)
    # centred: 141 - (15 * 8 + 16) = 5 voxels left over, 2 before and 3 after
    assert g.starts[2][0] == 2 and g.starts[2][-1] + 16 == 141 - 3
    assert g.centres(2)[0] == 2 + 7.5
    aniso = window_grid((71, 141, 141), (16, 16, 32), 0.5)  # longer along z
    assert aniso.win_zyx == (32, 16, 16) and aniso.shape == (3, 16, 16)


def test_median_test_flags_and_replaces_an_outlier_and_keeps_a_smooth_field():
    gz, gy, gx = 5, 6, 7
    z, y, x = np.meshgrid(np.arange(gz), np.arange(gy), np.arange(gx), indexing="ij")
    # a linear field: the faces too (extrapolated neighbours) must pass
    field = np.stack([0.3 * x + 1.0, -0.2 * y + 0.5 * z, 0.1 * x * 0 + 2.0]).astype(float)
    assert not normalised_median_test(field).any()
    bad = field.copy()
    bad[:, 2, 3, 4] = (9.0, -4.0, 0.0)
    bad[:, 0, 0, 0] += (0.0, 3.0, 0.0)  # on a corner
    flags = normalised_median_test(bad)
    assert set(zip(*np.nonzero(flags), strict=True)) == {(2, 3, 4), (0, 0, 0)}
    fixed = replace_outliers(bad, flags)
    np.testing.assert_allclose(fixed[:, 2, 3, 4], field[:, 2, 3, 4], atol=1e-12)  # symmetric
    assert np.all(np.isfinite(fixed))
    np.testing.assert_array_equal(fixed[:, ~flags], bad[:, ~flags])  # the rest untouched


def test_settings_refuse_what_cannot_work():
    from lfsim.common.settings import ConfigError

    for kw, field in (
        ({"overlap": 1.0}, "overlap"),
        ({"overlap": float("nan")}, "overlap"),
        ({"window": (16, 16, 2)}, "window"),
        ({"window": (16, 16.5, 16)}, "window"),
        ({"passes": 0}, "passes"),
        ({"median_eps_vox": -1}, "median_eps_vox"),
        ({"interpolation": "sinc"}, "interpolation"),
    ):
        with pytest.raises(ConfigError) as exc:
            PIVSettings(**kw)
        assert exc.value.field == field
    with pytest.raises(ConfigError, match="larger than the volume") as exc:
        PIVSettings(window=(16, 16, 32)).schedule((24, 64, 64))
    assert exc.value.field == "window"
    # the first window doubles where it fits, and stays where it does not
    assert PIVSettings().schedule((24, 64, 64)) == [(32, 32, 16), (16, 16, 16), (16, 16, 16)]


# ---- known truths ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "shift",
    [(1.3, -0.6, 0.45), (0.5, -0.5, 0.25), (-2.2, 3.5, -1.8)],
    ids=["small", "half", "large"],
)
def test_uniform_shift_recovered(shift):
    pair = synthetic_pair((48, 48, 48), uniform(shift), sigma_vox=1.0, per_window=10, seed=11)
    result = correlate_volumes(pair.a, pair.b, PIVSettings(), workers=1)[-1]
    bias, rms = _errors(result, shift)
    assert np.all(np.abs(bias) < 0.03), bias
    assert np.all(rms < 0.06), rms
    assert not (result.flags & FLAG_OUTLIER).any()
    # the same pair in one pass, no deformation: the bias the passes remove is there
    single = correlate_volumes(pair.a, pair.b, PIVSettings(passes=1), workers=1)[-1]
    assert np.max(np.abs(_errors(single, shift)[0])) > 2 * np.max(np.abs(bias))


def test_a_displacement_of_six_voxels_needs_the_large_first_window():
    shift = (6.0, -5.5, 0.0)
    pair = synthetic_pair((64, 64, 40), uniform(shift), sigma_vox=1.0, per_window=10, seed=5)
    result = correlate_volumes(pair.a, pair.b, PIVSettings(), workers=1)
    assert [r.window_xyz for r in result] == [(32, 32, 32), (16, 16, 16), (16, 16, 16)]
    bias, rms = _errors(result[-1], shift)
    assert np.all(rms < 0.06), rms


def test_anisotropic_windows_and_a_varying_field():
    # ABC of wavelength 96 voxels, at most 1 voxel: the windows (16, 16, 24) smooth it by
    # sinc(L / lambda) >= 0.93, so the error stays well inside 0.15 voxel RMS
    f = abc_flow(96.0, 0.5)
    pair = synthetic_pair((48, 64, 64), f, sigma_vox=1.0, per_window=12, seed=2)
    result = correlate_volumes(pair.a, pair.b, PIVSettings(window=(16, 16, 24)), workers=1)[-1]
    g = result.grid
    assert g.win_zyx == (24, 16, 16)
    zc, yc, xc = np.meshgrid(*(g.centres(a) for a in range(3)), indexing="ij")
    truth = f(np.stack([xc.ravel(), yc.ravel(), zc.ravel()], 1)).T.reshape(3, *g.shape)
    err = result.disp_zyx[::-1] - truth
    rms = np.sqrt(np.mean(err**2, axis=(1, 2, 3)))
    assert np.all(rms < 0.15), rms


def test_an_empty_region_has_no_peak_and_is_replaced():
    pair = synthetic_pair((32, 48, 48), uniform((1.0, 0.5, 0.0)), sigma_vox=1.0, seed=1)
    a, b = pair.a.copy(), pair.b.copy()
    a[:, :, :20] = 0.0  # no particles in the first windows along x (0-15, deformed by < 1)
    b[:, :, :20] = 0.0
    result = correlate_volumes(a, b, PIVSettings(), workers=1)[-1]
    no_peak = (result.flags & FLAG_NO_PEAK) != 0
    assert no_peak[:, :, 0].all() and not no_peak[:, :, 2:].any()
    assert np.all(np.isfinite(result.disp_zyx))  # replaced from the neighbours
    # ... which are the windows of the next column only (a median of theirs)
    first, nxt = result.disp_zyx[:, :, :, 0], result.disp_zyx[:, :, :, 1]
    lo, hi = nxt.min(axis=(1, 2)), nxt.max(axis=(1, 2))
    assert np.all((first >= lo[:, None, None]) & (first <= hi[:, None, None]))


# ---- the command line ------------------------------------------------------------------------


def _write(path, vol, origin=(-2.35, -2.35, -1.55), spacing=(SPACING_MM,) * 3):
    write_volume(path, Reconstruction(vol, origin, spacing, 0.0), {"input": "synthetic"})


@pytest.fixture(scope="module")
def volumes(tmp_path_factory):
    d = tmp_path_factory.mktemp("piv")
    shift = (1.25, -0.75, 0.5)
    pair = synthetic_pair((32, 48, 48), uniform(shift), sigma_vox=1.0, seed=7)
    _write(d / "a.h5", pair.a)
    _write(d / "b.h5", pair.b)
    return d, shift, pair


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".part"))


def test_cli_writes_the_field_vti_and_png(volumes, tmp_path, capsys):
    d, shift, _ = volumes
    out, vti, png = (
        tmp_path / "f" / "field.h5",
        tmp_path / "f" / "field.vti",
        tmp_path / "f" / "s.png",
    )
    argv = ["piv", "--a", str(d / "a.h5"), "--b", str(d / "b.h5"), "--out", str(out),
            "--vti", str(vti), "--png", str(png), "--dt", "0.002"]  # fmt: skip
    assert run_cli(main, argv) == 0
    assert "5 x 5 x 3 vectors" in capsys.readouterr().out
    f = read_field(out)
    assert f["attrs"]["format"] == "lftrain-piv-field"
    assert list(f["attrs"]["window"]) == [16, 16, 16] and f["attrs"]["overlap"] == 0.5
    assert f["attrs"]["source_a"] == str(d / "a.h5")
    assert f["u_vox"].shape == (3, 5, 5) and f["x_mm"].shape == (5,) and f["z_mm"].shape == (3,)
    # the window centres in mm: voxel i at origin + i * spacing, the first window from voxel 0
    assert f["x_mm"][0] == pytest.approx(-2.35 + 7.5 * SPACING_MM)
    for c, name in enumerate("uvw"):
        np.testing.assert_allclose(f[f"{name}_vox"], shift[c], atol=0.08)
        np.testing.assert_allclose(
            f[f"{name}_mm_s"], f[f"{name}_vox"] * SPACING_MM / 0.002, rtol=1e-5
        )
    assert f["flags"].dtype == np.uint8 and f["peak_ratio"].shape == (3, 5, 5)
    text = vti.read_text()
    assert 'Vectors="velocity_mm_s"' in text and 'WholeExtent="0 4 0 4 0 2"' in text
    assert re.findall(r'Name="(\w+)" NumberOfComponents="(\d)"', text) == [
        ("velocity_mm_s", "3"), ("displacement_vox", "3"), ("sigma_vox", "3"),
        ("particles_per_window", "1"), ("peak_ratio", "1"), ("flags", "1")
    ]  # fmt: skip
    # the vectors read back: point order x fastest, the 3 components interleaved
    blob = re.search(
        r'Name="displacement_vox" NumberOfComponents="3" format="binary">([^<]+)<', text
    )
    raw = base64.b64decode(blob.group(1))
    (n,) = struct.unpack("<I", raw[:4])
    vec = np.frombuffer(raw[4 : 4 + n], dtype="<f4").reshape(3, 5, 5, 3)  # [iz, iy, ix, comp]
    for c, name in enumerate("uvw"):
        np.testing.assert_array_equal(vec[..., c], f[f"{name}_vox"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _leftovers(out.parent) == []


def _bad_volume(d, name, vol, **kw):
    p = d / name
    _write(p, vol, **kw)
    return p


@pytest.mark.parametrize(
    "case, expect",
    [
        ("shape", "--b .*48 x 48 x 24 voxels"),
        ("spacing", "--b .*spacing_mm"),
        ("nan", r"--b .*: 1 of \d+ voxels are NaN or infinite"),
        ("missing", "--b .*no such file"),
        ("not_volume", "--b .*no 'volume' dataset"),
        ("window", "--window 64,64,64 is larger than the volume"),
        ("overlap", "--overlap: must be in"),
        ("dt", "--dt -1.0: must be > 0"),
        ("png_below_file", "--png .* is a file, not a folder"),
        ("out_is_input", "--out .* own input"),
    ],
)
def test_cli_bad_input_exits_2_naming_it_and_writes_nothing(
    volumes, tmp_path, capsys, case, expect
):
    d, _, pair = volumes
    a, b = d / "a.h5", d / "b.h5"
    out = tmp_path / "field.h5"
    extra: list[str] = []
    if case == "shape":
        b = _bad_volume(tmp_path, "b.h5", pair.b[:24])
    elif case == "spacing":
        b = _bad_volume(tmp_path, "b.h5", pair.b, spacing=(0.1, 0.1, 0.2))
    elif case == "nan":
        vol = pair.b.copy()
        vol[3, 4, 5] = np.nan
        b = _bad_volume(tmp_path, "b.h5", vol)
    elif case == "missing":
        b = tmp_path / "nothing.h5"
    elif case == "not_volume":
        b = tmp_path / "other.h5"
        with h5py.File(b, "w") as f:
            f["raw"] = np.zeros((4, 4))
    elif case == "window":
        extra = ["--window", "64"]
    elif case == "overlap":
        extra = ["--overlap", "1"]
    elif case == "dt":
        extra = ["--dt", "-1"]
    elif case == "png_below_file":
        (tmp_path / "afile").write_text("x")
        extra = ["--png", str(tmp_path / "afile" / "s.png")]
    elif case == "out_is_input":
        out = a
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = ["piv", "--a", str(a), "--b", str(b), "--out", str(out), *extra]
    assert run_cli(main, argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("lftrain piv: error: ") and re.search(expect, err), err
    assert "Traceback" not in err
    if case != "out_is_input":
        assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written
    assert _leftovers(tmp_path) == [] and _leftovers(d) == []


def test_cli_full_disk_leaves_nothing_half_written(volumes, tmp_path, monkeypatch, capsys):
    """A write that fails (as a full disk does) exits 1 naming the file; the VTI written first
    is not renamed into place and no temporary file stays."""
    d, _, _ = volumes

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    # the function, and the command's name for it where it imports it at its top
    monkeypatch.setattr(field_mod, "write_field", broken)
    monkeypatch.setattr(cli_piv, "write_field", broken, raising=False)
    out, vti = tmp_path / "field.h5", tmp_path / "field.vti"
    argv = [
        "piv",
        "--a",
        str(d / "a.h5"),
        "--b",
        str(d / "b.h5"),
        "--out",
        str(out),
        "--vti",
        str(vti),
    ]
    assert run_cli(main, argv) == 1
    assert "No space left" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# ---- image pairs (lfsim render --flow): --input PAIRS --pair ID --method ... ---------------------


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """One pair of the small camera (25 x 25 x 71 voxels of 0.1 mm), 1 ppm (~58 particles per
    16^3 window), moving (50, -25, 100) mm/s for 2 ms: (1, -0.5, 2) voxels."""
    from lfsim.cli import main as lfsim_main

    out = tmp_path_factory.mktemp("pairs")
    argv = ["render", "--config", "small", "--count", "1", "--renderer", "analytic", "--quiet",
            "--flow", "uniform:u_mm_s=50,v_mm_s=-25,w_mm_s=100", "--dt", "0.002",
            "--concentration", "1.0", "--out", str(out)]  # fmt: skip
    assert run_cli(lfsim_main, argv) == 0
    return out


def test_cli_pair_through_the_truth_volumes(pairs, tmp_path):
    out = tmp_path / "field.h5"
    argv = ["piv", "--input", str(pairs), "--pair", "0", "--method", "truth", "--out", str(out)]
    assert run_cli(main, argv) == 0
    f = read_field(out)
    assert f["attrs"]["dt_s"] == 0.002 and f["attrs"]["method"] == "truth"
    assert f["attrs"]["flow"].startswith("uniform:") and f["attrs"]["pair_id"] == "0"
    assert f["u_vox"].shape == (7, 2, 2)  # 25 x 25 x 71 voxels, 16^3 at 50 %
    # the particles move exactly (1, -0.5, 2) voxels; 28 vectors, edge windows included:
    # the median within 0.05 voxel (2.5 mm/s)
    for name, truth in (("u", 50.0), ("v", -25.0), ("w", 100.0)):
        assert abs(float(np.median(f[f"{name}_mm_s"])) - truth) < 2.5, name


def test_cli_pair_bad_input(pairs, tmp_path, capsys):
    out = tmp_path / "field.h5"
    base = ["piv", "--input", str(pairs), "--out", str(out)]
    for extra, expect in (
        (["--pair", "3", "--method", "truth"], r"--pair 3: .*no pair 3"),
        (["--pair", "0", "--method", "lf-dnn"], r"--method lf-dnn needs --run"),
        (["--pair", "0", "--method", "truth", "--window", "32"], r"--window 32,32,32 is larger"),
        (["--pair", "0", "--dt", "0.1"], r"--dt: an image pair brings its own dt"),
        (["--method", "truth"], r"--out .*field.h5: a series writes one field per pair"),
        (["--pair", "0", "--method", "truth", "--torch-threads", "0"], r"--torch-threads 0: must"),
    ):
        assert run_cli(main, base + extra) == 2, extra
        err = capsys.readouterr().err
        assert re.search(expect, err), err
    assert sorted(tmp_path.iterdir()) == []


@pytest.mark.slow  # 36 s of CPU (the tiny camera's weight matrix and four MART volumes)
def test_cli_pair_through_mart_and_pr_mart_saves_and_reuses_the_weights(tmp_path, capsys):
    """MART and PR-MART on a pair of the tiny camera (5 x 5 x 71 voxels: windows 4,4,16): the
    path runs, the weight matrix is built once, saved, and loaded by the second call."""
    from lfsim.cli import main as lfsim_main

    pairs = tmp_path / "pairs"
    argv = ["render", "--config", "tiny", "--count", "1", "--renderer", "analytic", "--quiet",
            "--flow", "uniform:w_mm_s=100", "--dt", "0.002", "--out", str(pairs)]  # fmt: skip
    assert run_cli(lfsim_main, argv) == 0
    w = tmp_path / "w.npz"
    for method in ("mart", "pr-mart"):
        out = tmp_path / f"{method}.h5"
        argv = ["piv", "--input", str(pairs), "--pair", "0", "--method", method, "--weights",
                str(w), "--window", "4,4,16", "--device", "cpu", "--out", str(out)]  # fmt: skip
        assert run_cli(main, argv) == 0, capsys.readouterr().err
        printed = capsys.readouterr().out
        assert ("building the weight matrix" in printed) == (method == "mart")
        f = read_field(out)
        assert f["attrs"]["method"] == method and f["w_mm_s"].shape == (7, 1, 1)
        assert np.all(np.isfinite(f["w_mm_s"]))
    assert w.exists()


# ---- uncertainty (Wieneke 2015), ensemble correlation, particles per window --------------------


def test_sigma_is_the_peak_fit_of_an_asymmetry_of_one_sigma():
    """sigma_from_statistics is the 3-point Gaussian fit's offset when the neighbours are
    moved apart by s about their mean (Wieneke's propagation), and 0 for s = 0."""
    from lftrain.piv.uncertainty import sigma_from_statistics

    r0, rm, rp, s = 1.0, 0.6, 0.5, 0.04
    c1, c2 = 0.5 * (rm + rp) + 0.5 * s, 0.5 * (rm + rp) - 0.5 * s
    expect = abs(float(subvoxel_offset(np.array([c1]), np.array([r0]), np.array([c2]))[0]))
    assert float(sigma_from_statistics(r0, rm, rp, s**2)) == pytest.approx(expect, rel=1e-12)
    assert float(sigma_from_statistics(r0, rm, rp, 0.0)) == 0.0
    assert np.isnan(sigma_from_statistics(0.5, 0.6, 0.6, 0.01))  # not a peak


def test_identical_windows_have_no_asymmetry_and_a_shifted_pattern_has_one():
    """dC(x) = a(x) b(x + e) - a(x + e) b(x) vanishes voxel by voxel when b = a (the
    deformation's goal), at every lag box; a noisy b gives a positive variance."""
    from lftrain.piv.uncertainty import asymmetry_variance, zero_mean_windows

    rng = np.random.default_rng(0)
    a, _ = zero_mean_windows(rng.random((3, 8, 8, 8)))
    zero = np.zeros((3, 3), dtype=np.int64)
    for lags in (0, 1, 2):
        np.testing.assert_allclose(asymmetry_variance(a, a.copy(), zero, lags), 0.0, atol=1e-9)
    b, _ = zero_mean_windows(a + 0.1 * rng.standard_normal(a.shape))
    assert np.all(asymmetry_variance(a, b, zero) > 0)


def test_filtering_bias_is_the_top_hat_term_of_a_quadratic_field():
    """A top-hat window of W voxels measures u + (W^2 / 24) u'' per axis: on a field quadratic
    along z (u'' = 2 / voxel^2, grid step 8) the estimate is exact at every vector, the faces'
    one-sided differences included; a linear field has none, and kappa scales it."""
    from lftrain.piv.uncertainty import filtering_bias

    z, y, x = np.meshgrid(*(8.0 * np.arange(n) for n in (5, 4, 6)), indexing="ij")
    disp = np.stack([z**2 / 64.0, 0.3 * y - 0.1 * x, np.full_like(x, 2.0)])
    b = filtering_bias(disp, (8, 8, 8), (16, 12, 16), kappa=1.0)
    np.testing.assert_allclose(b[0], 16**2 / 24 * 2 / 64.0, rtol=1e-12)
    np.testing.assert_allclose(b[1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(filtering_bias(disp, (8, 8, 8), (16, 12, 16), kappa=0.5), b / 2)
    # fewer than 3 vectors along an axis: no curvature is estimated there
    np.testing.assert_allclose(
        filtering_bias(disp[:, :2], (8, 8, 8), (16, 16, 16), 1.0), 0.0, atol=1e-12
    )


def _coverage(fn, mu, seeds, shape=(48, 48, 48), settings=None):
    """(covered share per component, vectors with a sigma) of |error| <= sigma."""
    hits, n = np.zeros(3), 0
    for sd in seeds:
        pair = synthetic_pair(shape, fn, per_window=10, seed=sd, noise_mu=mu)
        res = correlate_volumes(pair.a, pair.b, settings or PIVSettings())[-1]
        g = res.grid
        zc, yc, xc = np.meshgrid(*(g.centres(a) for a in range(3)), indexing="ij")
        pts = np.stack([xc.ravel(), yc.ravel(), zc.ravel()], axis=1)
        truth = np.asarray(fn(pts)).T.reshape(3, *g.shape)
        sig = res.sigma_zyx[::-1]
        # replaced vectors have no sigma (NaN), every other vector a finite one
        assert np.array_equal(np.isnan(sig).any(axis=0), res.flags != 0)
        keep = res.flags == 0
        e = (res.disp_zyx[::-1] - truth)[:, keep]
        hits += (np.abs(e) <= sig[:, keep]).sum(axis=1)
        n += int(keep.sum())
    return hits / n, n


@pytest.mark.parametrize("predictor_filter", [None, "121"])
def test_uncertainty_covers_the_random_error_of_noisy_uniform_pairs(predictor_filter):
    """Noise mu = 0.05 on the volumes (the error is random there: no curvature, bias < 0.03
    voxel): the share of |error| <= sigma is near 68 %, also with the predictor filtered (its
    own growth factor K). Tolerance: the band asked for (60-75 %) widened by 3 binomial
    standard errors of n_eff = 3 components x vectors / 8 (50 % overlap: neighbouring windows
    share half their voxels along each axis, so about 1 in 2^3 vectors is independent); seeds
    3000-3002, neither the calibration's nor the report's."""
    settings = PIVSettings(predictor_filter=predictor_filter)
    cover, n = _coverage(uniform((2.3, -1.7, 0.6)), 0.05, (3000, 3001, 3002), settings=settings)
    n_eff = 3 * n / 8
    se = np.sqrt(0.68 * 0.32 / n_eff)
    assert 0.60 - 3 * se <= cover.mean() <= 0.75 + 3 * se, (cover, n, se)
    # each component on its own, with the standard error of a third of the vectors
    assert np.all((0.60 - 3 * np.sqrt(3) * se <= cover) & (cover <= 0.75 + 3 * np.sqrt(3) * se))


def test_ensemble_of_one_pair_is_that_pair_and_many_pairs_beat_one():
    from lftrain.piv.core import correlate_ensemble

    shape, win = (71, 25, 25), (8, 8, 16)
    settings = PIVSettings(window=win)
    shift = (2.0, -1.0, 1.0)
    per = 1.44  # 0.1 ppm on the small camera's grid
    pairs = [synthetic_pair(shape, uniform(shift), sigma_vox=0.75, per_window=per,
                            window_voxels=1024, seed=40 + i) for i in range(8)]  # fmt: skip
    one = correlate_volumes(pairs[0].a, pairs[0].b, settings)[-1]
    ens1 = correlate_ensemble([(pairs[0].a, pairs[0].b)], settings)[-1]
    np.testing.assert_allclose(ens1.disp_zyx, one.disp_zyx, atol=1e-6)
    np.testing.assert_array_equal(ens1.flags, one.flags)
    ens = correlate_ensemble([(p.a, p.b) for p in pairs], settings)
    assert ens[-1].pairs == 8 and len(ens) == 3
    rms_ens = _errors(ens[-1], shift)[1]
    rms_pairs = np.mean(
        [_errors(correlate_volumes(p.a, p.b, settings)[-1], shift)[1] for p in pairs], axis=0
    )
    # 8 pairs: sqrt(8) = 2.8 for independent random errors, more where single pairs have
    # outliers; benchmarks.piv --only ensemble measures 2.8-12 with 20 pairs
    assert np.all(rms_ens * 1.5 <= rms_pairs), (rms_ens, rms_pairs)
    with pytest.raises(ValueError, match="pair 1: the volumes differ in shape"):
        correlate_ensemble([(pairs[0].a, pairs[0].b), (pairs[1].a, pairs[1].b[:-1])], settings)


def test_particles_per_window_estimate_and_the_density_warning():
    from lftrain.piv.field import Volume, density_warning, piv

    grid = window_grid((48, 48, 48), (16, 16, 16), 0.5)
    dense = synthetic_pair((48, 48, 48), uniform((1.0, 0.5, -0.5)), per_window=10, seed=5)
    est = field_mod.particles_per_window(dense.a, grid)
    # 10 seeded per window on average (Poisson): blobs of sigma 1 closer than ~2 voxels merge,
    # a 10-20 % undercount at this density
    assert 7.0 <= est.mean() <= 10.5, est.mean()

    def field(pair):
        va, vb = (Volume(v, (0.0, 0.0, 0.0), (SPACING_MM,) * 3, "x") for v in (pair.a, pair.b))
        return piv(va, vb)

    assert density_warning(field(dense)) is None
    sparse = synthetic_pair((48, 48, 48), uniform((1.0, 0.5, -0.5)), per_window=1.5, seed=5)
    vf = field(sparse)
    w = density_warning(vf)
    assert w is not None and w.startswith("warning:") and "\n" not in w
    assert "--window" in w and "--ensemble" in w and "C" in w
    vf.pairs = 8  # an ensemble of 8 such pairs sees 8 times the particles
    assert density_warning(vf) is None


def test_field_file_carries_sigma_and_particles(tmp_path):
    from lftrain.piv.field import Volume, field_vti_bytes, piv, write_field

    pair = synthetic_pair((32, 32, 32), uniform((1.0, 0.5, -0.5)), per_window=10, seed=2)
    va, vb = (Volume(v, (0.0, 0.0, 0.0), (SPACING_MM,) * 3, "x") for v in (pair.a, pair.b))
    vf = piv(va, vb, PIVSettings(window=(8, 8, 8)))
    write_field(tmp_path / "f.h5", vf)
    f = read_field(tmp_path / "f.h5")
    for k, c in enumerate("uvw"):
        np.testing.assert_array_equal(f[f"{c}_sigma_vox"], vf.sigma_vox[k].astype(np.float32))
        assert f[f"{c}_sigma_vox"].shape == f[f"{c}_vox"].shape
    assert np.isfinite(f["u_sigma_vox"][f["flags"] == 0]).all()
    assert f["attrs"]["uncertainty"] == "wieneke-2015" and f["attrs"]["pairs"] == 1
    assert f["attrs"]["particles_per_window"] == pytest.approx(float(f["particles_per_window"].mean()))
    assert b'Name="sigma_vox" NumberOfComponents="3"' in field_vti_bytes(vf)


def test_the_predictor_spline_is_scipys_not_a_knot_cubic():
    """interpolation_matrix builds the not-a-knot cubic spline itself (importing
    scipy.interpolate cost 0.3 s of every lftrain piv command): the same weights as
    scipy.interpolate.CubicSpline to 1e-9 relative, for 1-24 centres, even and uneven spacing,
    points inside and extrapolated beyond both ends; the spline reproduces cubics exactly."""
    from scipy.interpolate import CubicSpline

    from lftrain.piv.core import interpolation_matrix

    rng = np.random.default_rng(5)
    for n in range(1, 25):
        for even in (True, False):
            x = 7.5 + 8.0 * np.arange(n) if even else np.cumsum(rng.uniform(2, 12, n))
            p = rng.uniform(x[0] - 16, x[-1] + 16, 40)
            got = interpolation_matrix(x, p)
            want = (np.ones((40, 1)) if n == 1 else
                    CubicSpline(x, np.eye(n), axis=0, bc_type="not-a-knot")(p))  # fmt: skip
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
            if n >= 4:
                cubic = lambda v: 0.3 * v**3 - v**2 + 2 * v - 5  # noqa: E731
                np.testing.assert_allclose(got @ cubic(x), cubic(p), rtol=1e-9, atol=1e-6)


def test_the_predictor_filter_stops_the_random_error_growing_with_the_passes():
    """Noisy uniform pairs (mu = 0.05): without the filter the RMS error grows from 3 to 5
    passes (measured 0.079 -> 0.110 voxel on seeds 2000-2007); with [1, 2, 1] / 4 it stays
    (0.059 -> 0.062). Asserted with margins on two other seeds: filtered 5 passes at most 1.15 x
    filtered 3, and below 0.8 x unfiltered 5."""

    def rms(passes, kind):
        err = []
        for sd in (3100, 3101):
            pair = synthetic_pair((48, 48, 48), uniform((2.3, -1.7, 0.6)), per_window=10,
                                  seed=sd, noise_mu=0.05)  # fmt: skip
            res = correlate_volumes(
                pair.a, pair.b, PIVSettings(passes=passes, predictor_filter=kind)
            )[-1]
            err.append(_errors(res, (2.3, -1.7, 0.6))[1])
        return float(np.mean(err))

    plain5, filt3, filt5 = rms(5, None), rms(3, "121"), rms(5, "121")
    assert filt5 <= 1.15 * filt3 and filt5 < 0.8 * plain5, (plain5, filt3, filt5)


def test_the_filtered_growth_factor_is_the_dense_matrix_sum():
    """repeat_gain with a predictor filter F: K = diag(M R M^T), M = sum_{k<m} ((I - B) F)^k,
    with B, F, R Kronecker products of per-axis matrices (z, y, x; vectors z-major), computed
    here densely from random per-axis matrices."""
    from lftrain.piv.uncertainty import repeat_gain

    rng = np.random.default_rng(0)
    g = (3, 4, 5)
    mean = [rng.uniform(0, 0.4, (n, n)) for n in g]
    filt = [rng.uniform(0, 0.5, (n, n)) for n in g]
    corr = [np.eye(n) + 0.3 * np.eye(n, k=1) + 0.3 * np.eye(n, k=-1) for n in g]

    def kron(ms):
        return np.kron(ms[0], np.kron(ms[1], ms[2]))

    B, F, R = kron(mean), kron(filt), kron(corr)
    eye = np.eye(B.shape[0])
    for m in (1, 2, 3, 4):
        step = (eye - B) @ F
        M = sum(np.linalg.matrix_power(step, k) for k in range(m))
        want = np.maximum(np.diag(M @ R @ M.T).reshape(g), 1.0)
        np.testing.assert_allclose(repeat_gain(mean, corr, m, filt), want, rtol=1e-10)


def test_cli_predictor_filter_is_recorded_and_changes_the_field(volumes, tmp_path, capsys):
    d, shift, _ = volumes
    base = ["piv", "--a", str(d / "a.h5"), "--b", str(d / "b.h5")]
    assert run_cli(main, [*base, "--out", str(tmp_path / "plain.h5")]) == 0
    assert run_cli(main, [*base, "--out", str(tmp_path / "f.h5"), "--predictor-filter", "121"]) == 0
    plain, filt = read_field(tmp_path / "plain.h5"), read_field(tmp_path / "f.h5")
    assert plain["attrs"]["predictor_filter"] == "none" and filt["attrs"]["predictor_filter"] == "121"
    assert not np.array_equal(plain["u_vox"], filt["u_vox"])
    for c, name in enumerate("uvw"):
        np.testing.assert_allclose(filt[f"{name}_vox"], shift[c], atol=0.08)
    capsys.readouterr()
    assert run_cli(main, [*base, "--out", str(tmp_path / "g.h5"), "--predictor-filter", "box"]) == 2
    assert "--predictor-filter" in capsys.readouterr().err and not (tmp_path / "g.h5").exists()
