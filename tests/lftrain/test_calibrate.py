"""lfsim.white (exact white images) and lftrain.calibrate (sub-image grid from a white image)."""

import dataclasses
import json
import math

import numpy as np
import pytest

from lfsim.analytic import render_psf
from lfsim.geometry import disc_rect_area
from lfsim.optics import Camera
from lfsim.white import white_image
from lftrain.calibrate import (
    Calibration,
    CalibrationError,
    calibrate_white,
    load_calibration,
)
from lftrain.decode import SubimageGrid, volume_crop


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
    conjugate to. So the white image of lens k is the mean of lfsim.analytic's focused PSFs of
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


# ---- calibration ----------------------------------------------------------------------------


def test_calibration_of_the_paper_camera_matches_the_geometry(paper_cam, paper_cfg, paper_white):
    """From a nominal grid off by 2 % in pitch and 4 px in offset, the measured centres of every
    lens (and of the 141 x 141 the decoder uses) match the optics to within 0.05 px."""
    truth = SubimageGrid.from_camera(paper_cam)
    nominal = dataclasses.replace(
        truth,
        pitch_px=(truth.pitch_px[0] * 1.02, truth.pitch_px[1] * 0.985),
        centre_px=(truth.centre_px[0] + 4.0, truth.centre_px[1] - 3.0),
        diameter_px=18.0,
        views_per_axis=0,
    )
    cal = calibrate_white(paper_white, nominal, source="white")
    g = cal.grid
    for axis in (0, 1):
        err = np.abs(g.centres_px(axis) - truth.centres_px(axis))
        assert err.max() <= 0.05, (axis, err.max())
        (start, count), _ = volume_crop(paper_cfg)[axis], None
        assert err[start : start + count].max() <= 0.05
    assert g.diameter_px == pytest.approx(truth.diameter_px, abs=0.01)
    assert g.views_per_axis == 18
    assert max(abs(r) for r in cal.rotation_px_per_lens) < 1e-6
    # the per-lens centroids scatter by pixel locking (symmetric, so the fit is unbiased)
    assert cal.residual_max_px < 0.05
    assert cal.lenses_used >= 141 * 141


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
        assert np.abs(cal.grid.centres_px(axis) - truth.centres_px(axis)).max() <= 0.05


def test_calibration_file_round_trip_and_errors(tmp_path, tiny_cam):
    white, _ = white_image(tiny_cam)
    cal = calibrate_white(white, SubimageGrid.from_camera(tiny_cam), source="w.h5")
    assert isinstance(cal, Calibration)
    path = tmp_path / "cal.json"
    cal.save(path)
    assert load_calibration(path) == cal.grid
    data = json.loads(path.read_text())
    for key, value, field in (
        ("pitch_px", [18.2], "pitch_px"),
        ("lenses", [11.0, 11], "lenses"),
        ("format", "other", "format"),
        ("subimage_diameter_px", "18", "subimage_diameter_px"),
    ):
        bad = dict(data, **{key: value})
        p = tmp_path / f"bad-{key}.json"
        p.write_text(json.dumps(bad))
        with pytest.raises(CalibrationError, match=rf"bad-{key}.json: {field}:"):
            load_calibration(p)
    (tmp_path / "junk.json").write_text("{")
    with pytest.raises(CalibrationError, match="invalid JSON"):
        load_calibration(tmp_path / "junk.json")
    with pytest.raises(CalibrationError, match="white image is 200 x 201"):
        calibrate_white(white[:200], SubimageGrid.from_camera(tiny_cam), source="w.h5")
    # one lit column: refused by the lit-pixel test before any sub-image is measured
    with pytest.raises(CalibrationError, match="not a white image: 0.5 % of the pixels are lit"):
        calibrate_white(
            np.zeros_like(white) + 1e-3 * (np.arange(201) == 100),
            SubimageGrid.from_camera(tiny_cam),
        )


@pytest.fixture(scope="module")
def small_cam():
    from lfsim.config import load_config
    from tests.helpers import CONFIGS

    return Camera.from_config(load_config(CONFIGS / "small.toml"))
