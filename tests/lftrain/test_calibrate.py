"""lfsim.tools.white (exact white images) and lftrain.data.calibrate (the sub-image lattice from a white
image: rotated, shifted MLAs, a real camera's faults, the JSON versions, bad input).

Truths: :func:`lfsim.camera.grids.lens_centres_px` (the camera's sub-image centres, exact). Tolerances:
0.002 px on exact white images (issue 13's aligned target; the template is exact up to the lens
cell's symmetric 0.07 px smear, measured 1e-5 px), 0.05 px on spoiled ones (issue 13's target
at every fully lit lens; measured <= 0.002 px, benchmarks/calibrate.py)."""

import dataclasses
import json
import math

import h5py
import numpy as np
import pytest

from benchmarks.calibrate import (
    CASES,
    barrel_centres,
    case_image,
    faulty_white,
    fully_lit,
    off_nominal,
)
from lfsim.camera.geometry import disc_rect_area
from lfsim.camera.grids import lens_centres_px
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_psf
from lfsim.tools.white import white_image
from lftrain.cli import main as lftrain_main
from lftrain.data.calibrate import (
    DARK,
    USED,
    Calibration,
    CalibrationError,
    calibrate_white,
    check_calibration,
    load_calibration,
)
from lftrain.data.decode import SubimageGrid, volume_crop
from tests.helpers import CONFIGS


@pytest.fixture(scope="module")
def paper_white(paper_cam):
    return white_image(paper_cam)[0]


# ---- the white image ------------------------------------------------------------------------


def test_sharp_white_subimage_is_the_aperture_disc(tiny_cam):
    """lens_cell=False: each pixel is the area of (disc of diameter D s_mu / s_i at the
    sub-image centre) ∩ pixel, as the brief of the white image says."""
    cam = tiny_cam
    img, scale = white_image(cam, lens_cell=False)
    assert scale == 1.0 and img.dtype == np.float32
    rho = cam.subimage_diameter / 2 / cam.pixel
    for kx, ky in ((5, 5), (2, 7), (9, 1)):
        cx = cam.subimage_centre(kx, 0) / cam.pixel + (cam.pixels[0] - 1) / 2
        cy = cam.subimage_centre(ky, 1) / cam.pixel + (cam.pixels[1] - 1) / 2
        # the pixels of lens k's cell that no neighbour's disc reaches (|offset| + 1/2 <= 9.16)
        cols = np.arange(int(cx) - 10, int(cx) + 11)
        rows = np.arange(int(cy) - 10, int(cy) + 11)
        cols = cols[np.abs(cols - cx) + 0.5 <= cam.subimage_pitch / cam.pixel - rho]
        rows = rows[np.abs(rows - cy) + 0.5 <= cam.subimage_pitch / cam.pixel - rho]
        X0, Y0 = np.meshgrid(cols - 0.5 - cx, rows - 0.5 - cy)
        want = disc_rect_area(X0, X0 + 1, Y0, Y0 + 1, rho)
        np.testing.assert_allclose(img[np.ix_(rows, cols)], want, rtol=0, atol=1e-6)


def test_white_subimage_is_the_mean_of_focused_psfs_over_the_lens_cell(tiny_cam):
    """A uniformly lit focal plane is the sum of points; each images onto the MLA point it is
    conjugate to. So the white image of lens k is the mean of lfsim.renderers.analytic's focused PSFs of
    points spread uniformly over the lens cell's conjugate (an independent computation, midpoint
    rule: 24 x 24 points resolve the 0.073 px smear to ~1e-3 of a pixel's value)."""
    cam = tiny_cam
    img, _ = white_image(cam)
    k = 6
    n = 24
    c = cam.lens_centres(0)[k]
    t = (np.arange(n) + 0.5) / n - 0.5
    acc = np.zeros((cam.pixels[1], cam.pixels[0]))
    for ty in t:
        for tx in t:
            x = (c + tx * cam.mla_pitch) * cam.object_distance / cam.image_distance
            y = (c + ty * cam.mla_pitch) * cam.object_distance / cam.image_distance
            acc += render_psf(cam, -x, -y, 0.0, 0.0).full(cam)
    acc /= n * n
    # a PSF of flux 1 spreads it over pi rho^2 pixels; the white image is 1 per fully lit pixel
    rho = cam.subimage_diameter / 2 / cam.pixel
    acc *= math.pi * rho * rho
    # compare where no neighbour's light falls: |pixel centre - centre| + 1/2 <= pitch - rho - h
    centre = cam.subimage_centre(k, 0) / cam.pixel + (cam.pixels[0] - 1) / 2
    reach = cam.subimage_pitch / cam.pixel - rho - 0.1
    idx = np.arange(cam.pixels[0])
    near = idx[np.abs(idx - centre) + 0.5 <= reach]
    box = np.ix_(near, near)
    assert acc[box].max() == pytest.approx(1.0) and acc[box].min() == 0.0
    np.testing.assert_allclose(img[box], acc[box], rtol=0, atol=2e-3)
    sharp, _ = white_image(cam, lens_cell=False)
    # the smear is real: the exact image is closer to the PSF mean than the sharp disc
    assert np.abs(img[box] - acc[box]).max() < 0.5 * np.abs(sharp[box] - acc[box]).max()


def test_white_image_light_is_the_subimage_area_per_lens(tiny_cam):
    """The smear moves light, it does not make any: with every sub-image on the sensor (tiny:
    11 x 18.25 = 200.8 px < 201 px), the image sums to lenses x pi rho^2 exactly."""
    cam = tiny_cam
    img, _ = white_image(cam)
    rho = cam.subimage_diameter / 2 / cam.pixel
    assert float(img.astype(np.float64).sum()) == pytest.approx(121 * math.pi * rho**2, rel=1e-6)
    assert img.max() == 1.0


def test_white_image_cuts_the_edge_lenses_at_the_sensor_border(paper_cam, paper_white):
    """Paper camera: 165 x 18.25 px = 3012 px of sub-images on a 3001 px sensor, so the outer
    lenses lose the part of their disc beyond the sensor's edge. The image's light is the sum
    over lenses of area(disc ∩ sensor) (the smear moves light by < 0.04 px: ~1e-5 of it)."""
    cam = paper_cam
    rho = cam.subimage_diameter / 2 / cam.pixel
    cx = cam.subimage_centre(np.arange(165), 0) / cam.pixel + 1500  # px, same along y
    lo, hi = -0.5 - cx, 3000.5 - cx  # the sensor's edges relative to each centre
    area = disc_rect_area(lo[:, None], hi[:, None], lo[None, :], hi[None, :], rho)
    assert area.min() < 0.9 * math.pi * rho**2  # the corner lenses are cut
    assert float(paper_white.astype(np.float64).sum()) == pytest.approx(area.sum(), rel=1e-5)
    for edge in (paper_white[:, 0], paper_white[:, -1], paper_white[0], paper_white[-1]):
        assert edge.max() > 0.5  # the edge lenses' sub-images reach the border


def test_overlapping_subimages_add_and_are_normalised():
    """Image-side f/2 on f/8 microlenses: sub-images four times too wide overlap; pixels sum
    the lit fractions of the lenses covering them, and the image is divided by its maximum."""
    cam = Camera(100.0, 3.0, -1.0, 0.1, 0.8, 0.8, (5, 5), 0.0055, (91, 91))
    img, scale = white_image(cam, lens_cell=False)
    assert scale > 1.0 and img.max() == 1.0


def _misaligned(cfg, rotation_deg, offset_um):
    mla = dataclasses.replace(cfg.mla, rotation_deg=rotation_deg, offset_um=offset_um)
    return dataclasses.replace(cfg, mla=mla)


def _errors(cal, truth, lit):
    """Distances (px) of the calibration's model centres from the truth at the lit lenses."""
    return np.hypot(*(cal.grid.lens_centres_px() - truth)[lit].T)


def _lit(cfg, truth=None):
    cam = Camera.from_config(cfg)
    truth = lens_centres_px(cfg) if truth is None else truth
    return fully_lit(truth, cam.subimage_diameter / cam.pixel / 2, cam.pixels)


# ---- calibration: exact images -----------------------------------------------------------


@pytest.mark.slow
def test_calibration_of_the_paper_camera_matches_the_geometry(paper_cam, paper_cfg, paper_white):
    """From a nominal grid off by 2 % in pitch and 4 px in offset, the centres of every lens
    (and of the 141 x 141 the decoder uses) match the optics within the aligned target,
    0.002 px; the rotation comes out exactly 0 (snapped: it moves no lens by 5e-4 px)."""
    truth = SubimageGrid.from_camera(paper_cam)
    nominal = off_nominal(truth)
    cal = calibrate_white(paper_white, nominal, source="white")
    g = cal.grid
    assert g.rotation_deg == 0.0 and g.residual_px is None and g.is_axis_aligned
    for axis in (0, 1):
        err = np.abs(g.centres_px(axis) - truth.centres_px(axis))
        assert err.max() <= 0.002, (axis, err.max())
        (start, count) = volume_crop(paper_cfg)[axis]
        assert err[start : start + count].max() <= 0.002
    assert g.diameter_px == pytest.approx(truth.diameter_px, abs=0.01)
    assert g.views_per_axis == 18
    assert cal.residual_max_px < 0.002
    assert cal.lenses_used >= 141 * 141


def test_aligned_exact_small_camera_within_0002_px(small_cfg, small_cam):
    white, _ = white_image(small_cam)
    cal = calibrate_white(white, SubimageGrid.from_camera(small_cam))
    err = _errors(cal, lens_centres_px(small_cfg), _lit(small_cfg))
    assert err.max() <= 0.002, err.max()
    assert cal.grid.is_axis_aligned and cal.residual_field is None
    assert cal.grid.views_per_axis == small_cam.views_per_axis


@pytest.mark.parametrize(
    "rotation_deg, offset_um",
    [(0.7, (13.0, -7.0)), (-2.0, (-45.0, 48.0)), (2.0, (49.0, 49.0)), (1.0, (60.0, -55.0))],
)
def test_rotated_shifted_exact_images_within_0002_px(tiny_cfg, tiny_cam, rotation_deg, offset_um):
    """Exact white images of rotated (up to 2 deg), shifted (up to 0.6 pitch) MLAs, calibrated
    from the aligned nominal grid (the drawings): the rotation, pitch and every fully lit lens's
    centre are found. At 2 deg and (49, 49) um the central lens is 0.507 pitch from the nominal
    centre along the lattice's x, at (60, -55) um 0.6 pitch: the nearest node is the wrong lens,
    and the array's border (visible on the tiny sensor) names them."""
    cfg = _misaligned(tiny_cfg, rotation_deg, offset_um)
    white, _ = white_image(Camera.from_config(cfg))
    cal = calibrate_white(white, SubimageGrid.from_camera(tiny_cam))
    err = _errors(cal, lens_centres_px(cfg), _lit(cfg))
    assert err.max() <= 0.002, err.max()
    assert cal.grid.rotation_deg == pytest.approx(rotation_deg, abs=1e-4)
    if max(abs(v) for v in offset_um) > 48:
        assert cal.coarse["naming"]["decided_by"] == "the array's border"
    for p in cal.grid.pitch_px:
        assert p == pytest.approx(tiny_cam.subimage_pitch / tiny_cam.pixel, rel=1e-5)


def test_nominal_grid_may_carry_the_rotation(tiny_cfg):
    """A config that already says rotation_deg (item 1): its grid starts the calibration."""
    cfg = load_config(CONFIGS / "tiny-misaligned.toml")
    cam = Camera.from_config(cfg)
    white, _ = white_image(cam)
    nominal = SubimageGrid.from_camera(cam)
    assert nominal.rotation_deg == pytest.approx(0.7)
    cal = calibrate_white(white, nominal)
    assert _errors(cal, lens_centres_px(cfg), _lit(cfg)).max() <= 0.002


def test_calibration_recovers_a_grid_that_differs_from_the_nominal_one(small_cam):
    """A camera whose MLA pitch is 100.5 um instead of the nominal 100 um (0.5 %: 1.5 px at the
    outermost lens of the small camera): the calibration finds the real grid, not the nominal."""
    real = dataclasses.replace(small_cam, mla_pitch=0.1005)
    white, _ = white_image(real)
    truth = SubimageGrid.from_camera(real)
    nominal = SubimageGrid.from_camera(small_cam)
    assert np.abs(truth.centres_px(0) - nominal.centres_px(0)).max() > 1.0
    cal = calibrate_white(white, nominal)
    for axis in (0, 1):
        assert np.abs(cal.grid.centres_px(axis) - truth.centres_px(axis)).max() <= 0.002


# ---- calibration: a real camera's faults, one at a time (tiny camera) --------------------


FAULTS = {
    "50 % fall-off": {"falloff": 0.5},
    "2 % Gaussian noise": {"noise": 0.02},
    "shot noise, 500 e-": {"photons": 500},
    "8-bit": {"bits": 8},
    "16-bit, black level": {"bits": 16, "black_level": 0.02},
    "0.1 % hot + 0.1 % dead pixels": {"hot": 1e-3, "dead": 1e-3},
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_each_fault_on_a_rotated_shifted_camera_within_005_px(tiny_cfg, tiny_cam, name):
    """-1.5 deg and (30, -40) um of MLA offset (5.5, -7.3 px), plus one fault; every fully lit
    lens within 0.05 px (issue 13's target)."""
    cfg = _misaligned(tiny_cfg, -1.5, (30.0, -40.0))
    cam = Camera.from_config(cfg)
    raw, _ = white_image(cam)
    img, _ = faulty_white(raw, seed=3, **FAULTS[name])
    cal = calibrate_white(img, SubimageGrid.from_camera(tiny_cam))
    err = _errors(cal, lens_centres_px(cfg), _lit(cfg))
    assert err.max() <= 0.05, (name, err.max())


def test_dark_lenses_are_found_and_left_out(small_cfg, small_cam):
    """Five lenses dimmed to 2 %: exactly those are marked dark, the others are used."""
    cfg = _misaligned(small_cfg, 0.3, (10.0, 5.0))
    cam = Camera.from_config(cfg)
    truth = lens_centres_px(cfg)
    raw, _ = white_image(cam)
    rho = cam.subimage_diameter / cam.pixel / 2
    img, dark = faulty_white(raw, centres_px=truth, radius_px=rho, dark_lenses=5, seed=4)
    cal = calibrate_white(img, SubimageGrid.from_camera(small_cam))
    assert sorted(map(tuple, np.argwhere(cal.status == DARK)[:, ::-1])) == sorted(dark)
    lit = _lit(cfg)
    for kx, ky in dark:
        lit[ky, kx] = False
    assert np.all(cal.status[lit] == USED)
    assert _errors(cal, truth, lit).max() <= 0.002  # the image is otherwise exact
    assert cal.excluded()["dark"] == 5


@pytest.mark.slow
def test_the_worst_benchmark_case_on_the_small_camera(small_cfg, small_cam):
    """benchmarks/calibrate.py's worst case: +2 deg, offsets of 0.45 pitch, 50 % fall-off,
    2 % noise plus shot noise, 8-bit, hot and dead pixels, 5 dark lenses; the old (version 1)
    method was 28 px off here."""
    case = next(c for c in CASES if c[0].startswith("+2 deg"))
    img, truth, lit, _ = case_image(small_cfg, case)
    cal = calibrate_white(img, SubimageGrid.from_camera(small_cam))
    assert _errors(cal, truth, lit).max() <= 0.05
    assert cal.excluded()["dark"] == 5
    assert cal.grid.rotation_deg == pytest.approx(2.0, abs=0.01)


def test_every_fault_at_once_on_the_tiny_camera(tiny_cfg, tiny_cam):
    """The worst case, small enough for every run: -2 deg, (-0.45, +0.45) pitch, 50 % fall-off,
    2 % noise and shot noise, 8-bit, hot and dead pixels, 2 dark lenses."""
    case = (
        "tiny worst",
        -2.0,
        ("pitch", -0.45, 0.45),
        {
            "falloff": 0.5,
            "noise": 0.02,
            "photons": 2000,
            "bits": 8,
            "hot": 1e-3,
            "dead": 1e-3,
            "dark_lenses": 2,
        },
    )
    img, truth, lit, _ = case_image(tiny_cfg, case, seed=5)
    cal = calibrate_white(img, SubimageGrid.from_camera(tiny_cam))
    assert _errors(cal, truth, lit).max() <= 0.05
    assert cal.excluded()["dark"] == 2


@pytest.mark.parametrize("blur_px", [1.0, 2.0])
def test_blurred_rims_use_the_blurred_template(tiny_cfg, tiny_cam, blur_px):
    """Sub-images blurred by a Gaussian (a soft rim, outside issue 13's list of faults) plus 1 %
    noise at 12 bits: the sharp template misses them, the blurred one (neighbours' tails
    modelled) is chosen, its blur found within 10 %, every fully lit lens within 0.05 px."""
    cfg = _misaligned(tiny_cfg, -1.5, (30.0, -40.0))
    raw, _ = white_image(Camera.from_config(cfg))
    img, _ = faulty_white(raw, blur_px=blur_px, noise=0.01, bits=12, seed=2)
    cal = calibrate_white(img, SubimageGrid.from_camera(tiny_cam))
    assert cal.coarse["template"] == "blurred disc"
    # blur_px is the Gaussian sigma (the template adds the pixel box, variance 1/12, itself)
    assert cal.coarse["blur_px"] == pytest.approx(blur_px, rel=0.1)
    assert _errors(cal, lens_centres_px(cfg), _lit(cfg)).max() <= 0.05


def test_sharp_images_keep_the_sharp_template(small_cfg, small_cam):
    """On a noisy sharp image the blurred template is tried and refused: the sharp one is exact."""
    case = next(c for c in CASES if c[0].startswith("-0.5 deg"))
    img, truth, lit, _ = case_image(small_cfg, case)
    cal = calibrate_white(img, SubimageGrid.from_camera(small_cam))
    assert cal.coarse["template"] == "sharp disc" and "template_trial" in cal.coarse
    assert _errors(cal, truth, lit).max() <= 0.002


# ---- the residual field ------------------------------------------------------------------


@pytest.mark.slow
def test_residual_field_follows_a_distorted_lattice_and_stays_off_without(small_cfg, small_cam):
    """A synthetic barrel distortion (0.5 px at the outermost fully lit lens) rendered exactly:
    the rotated lattice alone misses it by ~0.25 px, the residual field (auto) is kept and the
    centres come within 0.002 px. On the undistorted image the field is not kept."""
    truth = lens_centres_px(small_cfg)
    rho = small_cam.subimage_diameter / small_cam.pixel / 2
    bent = barrel_centres(truth, 0.5, rho, small_cam.pixels)
    white, _ = white_image(small_cam, centres_px=bent)
    nominal = SubimageGrid.from_camera(small_cam)
    lit = _lit(small_cfg, bent)
    auto = calibrate_white(white, nominal)
    off = calibrate_white(white, nominal, residual_field="off")
    assert auto.residual_field is not None and auto.field_test["kept"]
    assert _errors(auto, bent, lit).max() <= 0.002
    assert _errors(off, bent, lit).max() > 0.1
    plain, _ = white_image(small_cam)
    cal = calibrate_white(plain, nominal)
    assert cal.residual_field is None and not cal.field_test["kept"]


# ---- the calibration file ----------------------------------------------------------------


def test_calibration_file_round_trip_v2(tmp_path, tiny_cfg):
    cfg = load_config(CONFIGS / "tiny-misaligned.toml")
    cam = Camera.from_config(cfg)
    white, _ = white_image(cam)
    cal = calibrate_white(white, SubimageGrid.from_camera(cam), source="w.h5")
    assert isinstance(cal, Calibration)
    path = tmp_path / "cal.json"
    cal.save(path)
    data = json.loads(path.read_text())
    assert data["version"] == 2 and data["rotation_deg"] == pytest.approx(0.7, abs=1e-4)
    assert data["fit"]["lenses_used"] == cal.lenses_used
    assert set(data["fit"]["lenses_excluded"]) == {"off_sensor", "dark", "failed", "outlier"}
    grid = load_calibration(path)
    assert grid == cal.grid
    np.testing.assert_allclose(grid.lens_centres_px(), lens_centres_px(cfg), atol=0.002)


def test_calibration_file_round_trip_with_a_residual_field(tmp_path, tiny_cam):
    white, _ = white_image(tiny_cam)
    cal = calibrate_white(white, SubimageGrid.from_camera(tiny_cam), residual_field="on")
    assert cal.residual_field is not None
    path = tmp_path / "cal.json"
    cal.save(path)
    grid = load_calibration(path)
    assert grid.residual_px is not None and grid == cal.grid


def test_version_1_files_are_still_read(tmp_path):
    """A version-1 file (axis-aligned grid, as saved before issue 13) loads with rotation 0."""
    v1 = {
        "format": "lftrain-calibration",
        "version": 1,
        "pixels": [201, 201],
        "lenses": [11, 11],
        "pitch_px": [18.254545, 18.254545],
        "centre_px": [100.0, 100.0],
        "subimage_diameter_px": 18.18,
        "views_per_axis": 18,
        "rotation_px_per_lens": [1e-7, -1e-7],
        "residual_rms_px": 0.02,
    }
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(v1))
    g = load_calibration(path)
    assert g.rotation_deg == 0.0 and g.residual_px is None
    assert g.pitch_px == (18.254545, 18.254545) and g.centre_px == (100.0, 100.0)
    np.testing.assert_allclose(g.centres_px(0), 100 + 18.254545 * (np.arange(11) - 5))


def test_bad_calibration_files_name_the_field(tmp_path, tiny_cam):
    white, _ = white_image(tiny_cam)
    cal = calibrate_white(white, SubimageGrid.from_camera(tiny_cam), source="w.h5")
    path = tmp_path / "cal.json"
    cal.save(path)
    assert load_calibration(path) == cal.grid
    data = json.loads(path.read_text())
    for key, value, field in (
        ("pitch_px", [18.2], "pitch_px"),
        ("lenses", [11.0, 11], "lenses"),
        ("format", "other", "format"),
        ("version", 3, "version"),
        ("subimage_diameter_px", "18", "subimage_diameter_px"),
        ("rotation_deg", None, "rotation_deg"),
        (
            "residual_field",
            {"basis": "legendre", "terms": [[2]], "coefficients_px": []},
            "residual_field.terms",
        ),
        (
            "residual_field",
            {"basis": "legendre", "terms": [[2, 0]], "coefficients_px": [[1]]},
            "residual_field.coefficients_px",
        ),
        ("centre_px", [5000.0, 100.0], "centre_px"),
    ):
        bad = dict(data, **{key: value})
        p = tmp_path / f"bad-{key}.json"
        p.write_text(json.dumps(bad))
        with pytest.raises(CalibrationError, match=rf"bad-{key}.json: {field}:"):
            load_calibration(p)
    (tmp_path / "junk.json").write_text("{")
    with pytest.raises(CalibrationError, match="invalid JSON"):
        load_calibration(tmp_path / "junk.json")


def test_check_calibration_refuses_another_camera(tiny_cam, tiny_cfg, small_cfg):
    white, _ = white_image(tiny_cam)
    grid = calibrate_white(white, SubimageGrid.from_camera(tiny_cam)).grid
    check_calibration(grid, tiny_cfg, "cal.json")  # its own camera: fine
    check_calibration(grid, tiny_cam, "cal.json")
    with pytest.raises(CalibrationError, match=r"cal.json: pixels: \[201, 201\], but"):
        check_calibration(grid, small_cfg, "cal.json")
    other = dataclasses.replace(grid, lenses=(9, 11))
    with pytest.raises(CalibrationError, match="cal.json: lenses:"):
        check_calibration(other, tiny_cfg, "cal.json")
    other = dataclasses.replace(grid, pitch_px=(16.0, 16.0), views_per_axis=16)
    with pytest.raises(CalibrationError, match="cal.json: pitch_px:"):
        check_calibration(other, tiny_cfg, "cal.json")
    other = dataclasses.replace(grid, diameter_px=12.0, views_per_axis=12)
    with pytest.raises(CalibrationError, match="cal.json: subimage_diameter_px:"):
        check_calibration(other, tiny_cfg, "cal.json")


# ---- bad white images --------------------------------------------------------------------


def test_bad_white_images_are_refused(tiny_cam):
    white, _ = white_image(tiny_cam)
    nominal = SubimageGrid.from_camera(tiny_cam)
    with pytest.raises(CalibrationError, match="w.h5: raw: white image is 200 x 201"):
        calibrate_white(white[:200], nominal, source="w.h5")
    # one lit column: refused by the lit-pixel test before any sub-image is measured
    with pytest.raises(CalibrationError, match="not a white image: 0.5 % of the pixels are lit"):
        calibrate_white(np.zeros_like(white) + 1e-3 * (np.arange(201) == 100), nominal)
    # lit everywhere, but no lattice: noise
    noise = np.random.default_rng(0).uniform(0.5, 1.0, white.shape)
    with pytest.raises(CalibrationError, match="n.h5: raw: no sub-image grid found"):
        calibrate_white(noise, nominal, source="n.h5")
    # the white image of another MLA pitch (15 % off): no peak in the searched ring
    other = dataclasses.replace(tiny_cam, mla_pitch=0.085)
    with pytest.raises(CalibrationError, match="no sub-image grid found"):
        calibrate_white(white_image(other)[0], nominal)


def _run(argv):
    try:
        return lftrain_main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


def _write_raw(path, raw):
    with h5py.File(path, "w") as f:
        f["raw"] = raw


def test_cli_prints_rotation_offset_and_writes_version_2(tmp_path, capsys):
    cfg = CONFIGS / "tiny-misaligned.toml"
    cam = Camera.from_config(load_config(cfg))
    w = tmp_path / "w.h5"
    _write_raw(w, white_image(cam)[0])
    out = tmp_path / "cal.json"
    assert _run(["calibrate", "--input", w, "--config", CONFIGS / "tiny.toml", "--out", out]) == 0
    text = capsys.readouterr()
    assert "rotation +0.7000 deg" in text.out and "offset (" in text.out
    assert "differ from the geometry by up to" in text.out
    assert "warning" not in text.err
    data = json.loads(out.read_text())
    assert data["version"] == 2 and data["rotation_deg"] == pytest.approx(0.7, abs=1e-4)
    # the MLA offset of the config (13, -7) um, measured
    assert data["mla_offset_um"] == pytest.approx([13.0, -7.0], abs=0.01)
    assert data["max_distance_from_geometry_px"] > 2.0


@pytest.mark.parametrize(
    "image, config, message",
    [
        (
            "small",
            "tiny.toml",
            "raw: white image is 601 x 601 but the config's sensor is 201 x 201",
        ),
        ("noise", "tiny.toml", "raw: no sub-image grid found"),
        ("dots", "tiny.toml", "raw: not a white image"),
    ],
)
def test_cli_bad_white_image_exits_2_naming_file_and_field(
    tmp_path, capsys, image, config, message
):
    w = tmp_path / "w.h5"
    if image == "small":
        raw = white_image(Camera.from_config(load_config(CONFIGS / "small.toml")))[0]
    elif image == "noise":
        raw = np.random.default_rng(1).uniform(0.5, 1.0, (201, 201)).astype(np.float32)
    else:
        raw = np.zeros((201, 201), np.float32)
        raw[::20, ::20] = 1.0
    _write_raw(w, raw)
    out = tmp_path / "cal.json"
    assert _run(["calibrate", "--input", w, "--config", CONFIGS / config, "--out", out]) == 2
    err = capsys.readouterr().err
    assert str(w) in err and message in err
    assert not out.exists() and list(tmp_path.iterdir()) == [w]
