"""A misaligned MLA (``[mla] rotation_deg``, ``offset_um``; docs/conventions.md "Misaligned
MLA"): config and its printing, the sign conventions measured on white images, the true
sub-image centres (lfsim.camera.grids.lens_centres_px), the analytic tracer's rotated path against its
aligned path and Mitsuba. The independent Monte Carlo check is in test_montecarlo.py."""

import dataclasses
import json
import math
import tomllib

import numpy as np
import pytest

from lfsim.camera.config import ConfigError, to_toml
from lfsim.camera.grids import lens_centres_px
from lfsim.camera.load import parse_config
from lfsim.camera.optics import Camera, trace_rays
from lfsim.cli import main
from lfsim.renderers.analytic import render_image, render_psf
from lfsim.renderers.render import render_ptracer
from lfsim.renderers.scene import load_scene, scene_dict, scene_xml, sensor_of
from lfsim.tools.psf import render_point
from lfsim.tools.white import white_image
from tests.helpers import CONFIGS, check_independent_psf, chi2_score

D10 = 0.010


def _with_mla(cfg, **kw):
    return dataclasses.replace(cfg, mla=dataclasses.replace(cfg.mla, **kw))


# --------------------------------------------------------------------------------------------
# config


def test_aligned_configs_read_and_write_as_before(tiny_cfg):
    assert tiny_cfg.mla.rotation_deg == 0.0 and tiny_cfg.mla.offset_um == (0.0, 0.0)
    assert tiny_cfg.mla.aligned and Camera.from_config(tiny_cfg).mla_aligned
    text = to_toml(tiny_cfg)
    assert "rotation_deg" not in text and "offset_um" not in text  # shards stay byte-identical
    assert "mla_rotation_rad" not in scene_dict(tiny_cfg)["sensor"]
    assert "square_rotation_rad" not in scene_dict(tiny_cfg)["particles"]


def test_misaligned_config_round_trips(mis_cfg):
    assert mis_cfg.mla.rotation_deg == 0.7 and mis_cfg.mla.offset_um == (13.0, -7.0)
    text = to_toml(mis_cfg)
    assert "rotation_deg = 0.7" in text and "offset_um = [13.0, -7.0]" in text
    again = parse_config(tomllib.loads(text), "again")
    assert again == mis_cfg
    cam = Camera.from_config(mis_cfg)
    assert cam.mla_rotation == math.radians(0.7)
    assert cam.mla_offset == pytest.approx((0.013, -0.007), rel=1e-15)


@pytest.mark.parametrize(
    ("key", "value", "field", "words"),
    [
        ("rotation_deg", 5.5, "mla.rotation_deg", "within +-5"),
        ("rotation_deg", -6.0, "mla.rotation_deg", "within +-5"),
        ("rotation_deg", math.nan, "mla.rotation_deg", "finite"),
        ("rotation_deg", "0.2", "mla.rotation_deg", "must be a number"),
        ("offset_um", [101.0, 0.0], "mla.offset_um[0]", "within one lens pitch"),
        ("offset_um", [0.0, -100.5], "mla.offset_um[1]", "within one lens pitch"),
        ("offset_um", [0.0, math.inf], "mla.offset_um[1]", "finite"),
        ("offset_um", [1.0], "mla.offset_um", "2 numbers"),
    ],
)
def test_bad_misalignment_names_the_field(tmp_path, key, value, field, words):
    data = tomllib.loads((CONFIGS / "tiny.toml").read_text())
    data["mla"][key] = value
    with pytest.raises(ConfigError) as info:
        parse_config(data, tmp_path / "bad.toml")
    assert info.value.field == field and words in info.value.message


def test_misaligned_mla_must_still_cover_the_volume():
    data = tomllib.loads((CONFIGS / "tiny.toml").read_text())
    data["mla"].update(rotation_deg=5.0, offset_um=[100.0, 100.0])
    with pytest.raises(ConfigError) as info:
        parse_config(data, "bad.toml")
    assert info.value.field == "mla.rotation_deg" and "covers" in info.value.message


def test_config_command_prints_the_shifts_in_pixels(capsys):
    assert main(["config", "--config", str(CONFIGS / "tiny-misaligned.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    d = out["derived"]
    g = 200.8 / 200.0  # (s_i + s_mu) / s_i
    assert d["mla_rotation_deg"] == pytest.approx(0.7)
    ox, oy = d["mla_offset_px (sub-image shift of the centre lens, x y)"]
    assert (ox, oy) == pytest.approx((13e-3 * g / 5.5e-3, -7e-3 * g / 5.5e-3))
    q = 0.5 * g / 5.5e-3  # the corner lens, 5 lenses off the axis, in px
    c, s = math.cos(math.radians(0.7)), math.sin(math.radians(0.7))
    corner = d["mla_corner_shift_px (lens +x +y corner, x y)"]
    assert corner == pytest.approx([ox + q * (c - 1) - q * s, oy + q * s + q * (c - 1)])
    assert "rotation_deg = 0.7" in out["config_toml"]
    assert main(["config", "--config", str(CONFIGS / "tiny.toml")]) == 0
    assert "mla_rotation" not in capsys.readouterr().out  # an aligned camera prints as before


# --------------------------------------------------------------------------------------------
# the conventions, measured on white images


def _centroid(img, centre, radius):
    """Intensity centroid (col, row) of the pixels within ``radius`` of ``centre`` (col, row)."""
    rows, cols = np.indices(img.shape)
    w = img * (np.hypot(cols - centre[0], rows - centre[1]) <= radius)
    return np.array([(w * cols).sum(), (w * rows).sum()]) / w.sum()


def _f8(cam):
    """The camera stopped down to f/8: sub-images 9.09 px across on the 18.25 px pitch, so each
    lies alone in its cell and an intensity centroid over a window of 7 px measures its centre
    without the neighbours' light (at f/4 they touch, 0.07 px apart)."""
    return dataclasses.replace(cam, f_number=8.0)


R_WINDOW = 7.0


def test_offset_and_rotation_signs_on_white_images(tiny_cfg):
    """docs/conventions.md: the offset moves the centre lens's sub-image by offset (s_i + s_mu)
    / s_i in +x (columns) and +y (rows); a positive rotation turns the lattice from +x towards
    +y, so the lens near the (+x, +y) corner moves towards -x and +y. Measured by the intensity
    centroid of rendered white images, against shifts computed here from those two rules."""
    g = 200.8 / 200.0
    px = 5.5e-3
    base = lens_centres_px(tiny_cfg)
    assert base[5, 5] == pytest.approx([100.0, 100.0])  # the axis: pixel (100, 100)

    shifted = _with_mla(tiny_cfg, offset_um=(13.0, -7.0))
    white, _ = white_image(_f8(Camera.from_config(shifted)))
    want = np.array([13e-3 * g / px, -7e-3 * g / px])  # (+2.37, -1.28) px
    got = _centroid(white, base[5, 5] + np.round(want), R_WINDOW) - base[5, 5]
    assert got == pytest.approx(want, abs=0.01)

    theta = math.radians(3.0)
    turned = _with_mla(tiny_cfg, rotation_deg=3.0)
    white, _ = white_image(_f8(Camera.from_config(turned)))
    q = np.array([0.4, 0.4]) * g / px  # lens (9, 9), 4 lenses off the axis along x and y
    want = (
        np.array(
            [
                q[0] * math.cos(theta) - q[1] * math.sin(theta),
                q[0] * math.sin(theta) + q[1] * math.cos(theta),
            ]
        )
        - q
    )
    assert want[0] < -3.5 and want[1] > 3.5  # (-3.92, +3.72) px: towards -x and +y
    got = _centroid(white, base[9, 9] + np.round(want), R_WINDOW) - base[9, 9]
    assert got == pytest.approx(want, abs=0.01)


def test_true_centres_match_the_white_image_of_a_misaligned_camera(mis_cfg, mis_cam):
    centres = lens_centres_px(mis_cfg)
    assert centres.shape == (11, 11, 2)
    white, scale = white_image(_f8(mis_cam))
    assert scale == 1.0
    errs = []
    for ky in range(11):
        for kx in range(11):
            c = centres[ky, kx]
            if np.all(c > R_WINDOW) and np.all(c < 200 - R_WINDOW):  # whole on the sensor
                errs.append(np.abs(_centroid(white, np.round(c), R_WINDOW) - c).max())
    assert len(errs) >= 100 and max(errs) < 0.01, max(errs)
    # the full-aperture white image is the same sub-images grown to touch: its lens centres are
    # no different (its centroids are biased by the neighbours' light, so only the peak test)
    full, _ = white_image(mis_cam)
    assert full[tuple(np.round(centres[5, 5, ::-1]).astype(int))] == pytest.approx(1.0)


def test_true_centres_of_an_aligned_camera_are_the_per_axis_ones(paper_cfg, paper_cam):
    c = lens_centres_px(paper_cfg)
    k = np.arange(165)
    want = paper_cam.subimage_centre(k, 0) / paper_cam.pixel + 1500
    assert np.allclose(c[0, :, 0], want, rtol=0, atol=1e-9)
    assert np.allclose(c[:, 0, 1], want, rtol=0, atol=1e-9)


def test_true_centres_are_the_cameras(mis_cfg, mis_cam):
    kx, ky = np.meshgrid(np.arange(11), np.arange(11))
    sx, sy = mis_cam.subimage_centre_xy(kx, ky)
    c = lens_centres_px(mis_cfg)
    assert np.allclose(c[..., 0], sx / mis_cam.pixel + 100, rtol=0, atol=1e-9)
    assert np.allclose(c[..., 1], sy / mis_cam.pixel + 100, rtol=0, atol=1e-9)


def test_per_axis_geometry_refuses_a_rotated_mla(mis_cam):
    with pytest.raises(ValueError, match="rotated MLA"):
        mis_cam.subimage_centre(3, 0)


# --------------------------------------------------------------------------------------------
# the analytic tracer


@pytest.mark.parametrize(
    ("x", "y", "z", "d"),
    [
        (0.01, 0.02, -1.7, D10),
        (0.0, 0.0, 0.0, 0.0),
        (0.05, 0.0, 0.0, D10),
        (0.1, -0.07, 2.5, 0.0),
        (0.03, 0.04, -3.55, D10),
        (0.05, -0.05, 1e-3, 0.0),
    ],
)
def test_rotated_path_tends_to_the_aligned_path(tiny_cam, x, y, z, d):
    """The rotated path (disc ∩ polygon by Green's theorem) against the separable aligned path
    at a rotation of 1e-10 rad: a pixel changes by a few 1e-10 of the flux there (2.8e-9 at
    the lens corner 1 um from focus, where four lenses share the light and a corner's move of
    5e-11 mm matters most), so 1e-8 leaves room; the flux stays 1 to 1e-13."""
    aligned = render_psf(tiny_cam, x, y, z, d).full(tiny_cam)
    turned = render_psf(dataclasses.replace(tiny_cam, mla_rotation=1e-10), x, y, z, d)
    assert np.abs(turned.full(tiny_cam) - aligned).max() < 1e-8
    assert turned.image.sum() == pytest.approx(1.0, abs=1e-13)


def test_focused_subimage_is_centred_on_the_true_centre(mis_cfg, mis_cam):
    """A focal-plane point imaged onto the centre of a (rotated, shifted) lens lights that
    lens's sub-image, a disc centred on lens_centres_px."""
    centres = lens_centres_px(mis_cfg)
    for kx, ky in ((5, 5), (8, 2), (1, 9)):
        cx, cy = mis_cam.lens_centre_xy(kx, ky)
        x, y = (
            -cx * mis_cam.object_distance / mis_cam.image_distance,
            -cy * mis_cam.object_distance / mis_cam.image_distance,
        )
        psf = render_psf(mis_cam, float(x), float(y), 0.0, 0.0)
        assert psf.image.sum() == pytest.approx(1.0, abs=1e-13)
        rows, cols = np.indices(psf.image.shape)
        got = np.array(
            [(psf.image * (cols + psf.col0)).sum(), (psf.image * (rows + psf.row0)).sum()]
        )
        assert got == pytest.approx(centres[ky, kx], abs=2e-3)
        # and trace_rays picks that lens for every ray
        t = trace_rays(mis_cam, x, y, 0.0, np.array([0.0, 5.0, -7.0]), np.array([0.0, 3.0, 8.0]))
        assert (t["lens"] == [kx, ky]).all()


# --------------------------------------------------------------------------------------------
# Mitsuba (the plugin's rotated, shifted lens lookup) against the analytic tracer

HARD = {
    "focus, lens centre": ("lat", 0.1, -0.2, 0.0),
    "focus, lens edge": ("lat", 0.05, 0.3, 0.0),
    "focus, lens corner": ("lat", 0.05, 0.05, 0.0),
    "near focus, lens corner": ("lat", 0.05, -0.15, 1e-3),
    "z = 1.7": ("obj", 0.2137, -0.1432, 1.7),
    "z = -3.55": ("obj", 0.1, 0.2, -3.55),
}


def _position(cam, kind, a, b, z):
    if kind == "obj":
        return a, b
    c, s = math.cos(cam.mla_rotation), math.sin(cam.mla_rotation)
    mx = cam.mla_offset[0] + c * a - s * b
    my = cam.mla_offset[1] + s * a + c * b
    L = cam.object_distance + z
    return -mx * L / cam.image_distance, -my * L / cam.image_distance


@pytest.fixture(scope="module")
def mis_scene(mis_cfg):
    return load_scene(mis_cfg)


@pytest.mark.parametrize("name", list(HARD))
def test_mitsuba_psf_matches_analytic_on_a_misaligned_camera(mis_scene, mis_cam, tiny_cam, name):
    """The same test and bounds as test_psf's hard cases (chi-square score < 5 against the
    exact PSF with 2^18 independent rays, all light in the window), on the misaligned camera;
    and the aligned camera's exact PSF is rejected (where the misalignment shows)."""
    kind, a, b, z = HARD[name]
    x, y = _position(mis_cam, kind, a, b, z)
    ind, _, _, (r0, c0, h, w) = check_independent_psf(mis_scene, mis_cam, x, y, z, D10)
    n = 1 << 18
    wrong = render_psf(tiny_cam, x, y, z, D10).full(tiny_cam)[r0 : r0 + h, c0 : c0 + w]
    assert chi2_score(ind.image, wrong, n)[0] > 50


def test_ptracer_and_render_point_on_a_misaligned_camera(mis_scene, mis_cfg, mis_cam):
    table = np.array([[0.05, 0.05, 0.0, D10, 1.0], [0.0, 0.0, 3.0, D10, 1.0]])
    exact, _ = render_image(mis_cam, table)
    pt = render_ptracer(mis_scene, table, 1 << 17, seed=3)
    assert chi2_score(pt.image, exact, pt.rays / 2)[0] < 5
    # lfsim psf's path: the config in memory is the camera both renderers use
    ex, _ = render_point(mis_cfg, 0.1, -0.05, 1.0, D10)
    mi_psf, rays = render_point(mis_cfg, 0.1, -0.05, 1.0, D10, renderer="mitsuba", rays=1 << 16)
    assert chi2_score(mi_psf.full(mis_cam), ex.full(mis_cam), rays)[0] < 5


def test_misaligned_scene_xml_is_the_config_camera(tmp_path, mis_cfg, mis_cam):
    path = tmp_path / "mis.xml"
    path.write_text(scene_xml(mis_cfg, "configs/tiny-misaligned.toml"))
    text = path.read_text()
    assert 'name="mla_rotation_rad"' in text and 'name="square_rotation_rad"' in text
    scene = load_scene(path)
    assert sensor_of(scene).camera == mis_cam  # exact: repr() floats round-trip
    assert sensor_of(load_scene(mis_cfg)).camera == mis_cam
