"""The camera model and the conventions of docs/conventions.md."""

import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera, propagation, thin_lens, trace_rays
from tests.helpers import CONFIGS


def test_first_order_quantities(paper_cam):
    cam = paper_cam
    assert cam.object_distance == pytest.approx(200.0)
    assert cam.image_distance == pytest.approx(200.0)
    assert 1 / cam.object_distance + 1 / cam.image_distance == pytest.approx(1 / cam.focal_length)
    assert cam.image_distance / cam.object_distance == pytest.approx(-cam.magnification)
    assert cam.aperture_diameter == pytest.approx(25.0)
    assert cam.mla_distance == pytest.approx(0.8)  # sensor one microlens focal length behind
    # f-numbers match: the sub-image just fills its lens (100 um = 18.18 px)
    assert cam.image_f_number == pytest.approx(8.0)
    assert cam.mla_f_number == pytest.approx(8.0)
    assert cam.subimage_diameter == pytest.approx(cam.mla_pitch)
    assert cam.subimage_diameter / cam.pixel == pytest.approx(18.1818, abs=1e-4)
    assert cam.subimage_pitch == pytest.approx(0.1004)  # 100 um (200.8 / 200)
    assert cam.views_per_axis == 18


@pytest.mark.parametrize("m", [-0.5, -1.0, -2.0])
def test_thin_lens_equation_for_other_magnifications(m):
    cam = Camera(100.0, 4.0, m, 0.1, 0.8, 0.8, (11, 11), 0.0055, (201, 201))
    assert 1 / cam.object_distance + 1 / cam.image_distance == pytest.approx(1 / 100.0)
    assert cam.image_distance / cam.object_distance == pytest.approx(-m)
    # the closed-form MLA slope vanishes exactly on the focal plane, whatever M is
    assert cam.axis_map(0.3, 0.0).mla_slope == 0.0


def test_ray_transfer_matrices_match_the_closed_form_maps(paper_cam):
    cam = paper_cam
    rng = np.random.default_rng(1)
    n = 2000
    x0, y0 = rng.uniform(-7, 7, (2, n))
    z = rng.uniform(-10, 10, n)
    a, b = rng.uniform(-12.5, 12.5, (2, n))
    tr = trace_rays(cam, x0, y0, z, a, b)
    for axis, (u0, ap) in enumerate(((x0, a), (y0, b))):
        m = cam.axis_map(u0, z)
        np.testing.assert_allclose(tr["mla"][:, axis], m.mla_slope * ap + m.mla_offset, atol=1e-12)
        c = (tr["lens"][:, axis] - (cam.lenses[axis] - 1) / 2) * cam.mla_pitch
        sensor = m.sensor_slope * ap + m.sensor_offset + m.sensor_per_lens * c
        np.testing.assert_allclose(tr["sensor"][:, axis], sensor, atol=1e-12)


def test_matrices_compose_like_eq1():
    # thin lens then propagation: a ray parallel to the axis crosses it one focal length later
    ray = propagation(100.0) @ thin_lens(100.0) @ np.array([3.0, 0.0, 1.0])
    assert ray[0] == pytest.approx(0.0)
    # a decentred lens focuses a parallel ray onto its own centre's height
    ray = propagation(0.8) @ thin_lens(0.8, centre=0.25) @ np.array([0.3, 0.0, 1.0])
    assert ray[0] == pytest.approx(0.25)


def test_focal_plane_point_images_to_one_mla_point(paper_cam):
    cam = paper_cam
    a, b = np.meshgrid(np.linspace(-12, 12, 9), np.linspace(-12, 12, 9))
    tr = trace_rays(cam, 1.234, -0.5, 0.0, a, b)
    np.testing.assert_allclose(tr["mla"][..., 0], -1.234, atol=1e-12)  # M = -1: inverted
    np.testing.assert_allclose(tr["mla"][..., 1], 0.5, atol=1e-12)


def test_defocus_blur_matches_the_traced_rim_rays(paper_cam):
    cam = paper_cam
    for z in (-3.55, -1.0, 2.0, 10.0):
        tr = trace_rays(cam, 0.0, 0.0, z, np.array([-12.5, 12.5]), 0.0)
        width = abs(tr["mla"][1, 0] - tr["mla"][0, 0])
        assert width == pytest.approx(float(cam.blur_diameter(z)), rel=1e-12)
    # z > 0 (away from the camera) focuses in front of the MLA
    assert cam.defocus_image_distance(1.0) < cam.image_distance < cam.defocus_image_distance(-1.0)


def test_chief_ray_lands_on_the_subimage_centre(paper_cam):
    cam = paper_cam
    for k in (0, 40, 82, 100, 164):
        c = cam.lens_centres(0)[k]
        x0 = -c * cam.object_distance / cam.image_distance  # conjugate of the lens centre
        tr = trace_rays(cam, x0, 0.0, 0.0, 0.0, 0.0)
        assert tr["lens"][0] == k
        assert tr["sensor"][0] == pytest.approx(
            c * (cam.image_distance + cam.mla_distance) / cam.image_distance, abs=1e-12
        )
        assert cam.subimage_centre(k, 0) == pytest.approx(tr["sensor"][0], abs=1e-12)


def test_pixel_and_lens_grid_conventions(paper_cam):
    cam = paper_cam
    # 3001 pixels: the axis passes through the centre of pixel 1500; 165 lenses: lens 82
    assert cam.pixel_centre(1500, 0) == 0.0 and cam.pixel_centre(1500, 1) == 0.0
    assert cam.pixel_index(0.0, 0) == 1500
    assert cam.pixel_index(0.4999 * cam.pixel, 0) == 1500
    assert cam.pixel_index(0.5001 * cam.pixel, 0) == 1501
    assert cam.pixel_index(-0.5001 * cam.pixel, 1) == 1499
    assert cam.lens_centres(0)[82] == 0.0
    assert cam.lens_index(0.0, 0) == 82
    assert cam.lens_index(0.0501, 0) == 83
    # pixel i spans [(i - n/2) p, (i + 1 - n/2) p)
    assert cam.pixel_index((0 - 3001 / 2) * cam.pixel, 0) == 0
    assert cam.pixel_index((3001 - 3001 / 2) * cam.pixel - 1e-12, 0) == 3000


def test_image_is_inverted_col_with_x_row_with_y(paper_cam):
    cam = paper_cam
    tr = trace_rays(cam, 2.0, 1.0, 0.0, 0.0, 0.0)  # object at +x, +y on the focal plane
    col, row = tr["pixel"]
    assert col < 1500 and row < 1500  # lands at -x, -y: smaller column and row
    assert col == cam.pixel_index(-2.0 * (1 + cam.mla_distance / cam.image_distance), 0)


def test_the_camera_of_a_config_is_built_once():
    """Issue 23: every stage asking for the camera of one config shares one object; an equal
    config read again gives an equal camera, another config another one."""
    tiny = load_config(CONFIGS / "tiny.toml")
    assert Camera.from_config(tiny) is Camera.from_config(tiny)
    assert Camera.from_config(load_config(CONFIGS / "tiny.toml")) == Camera.from_config(tiny)
    assert Camera.from_config(load_config(CONFIGS / "small.toml")) != Camera.from_config(tiny)
