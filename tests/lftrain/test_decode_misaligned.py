"""A misaligned MLA in lftrain.decode (issue 13 item 3): the shared centre model
(``SubimageGrid`` with ``rotation_deg`` and ``residual_px``), its truth from the optics
(:func:`lfsim.grids.lens_centres_px`), and what refuses a grid it cannot handle."""

import dataclasses
import math

import numpy as np
import pytest

from lfsim.config import load_config
from lfsim.grids import lens_centres_px
from lfsim.optics import Camera
from lftrain.decode import SubimageGrid, decoder_for
from tests.helpers import CONFIGS


def _with_mla(cfg, **kw):
    return dataclasses.replace(cfg, mla=dataclasses.replace(cfg.mla, **kw))


@pytest.fixture(scope="module")
def mis_cfg():
    return load_config(CONFIGS / "tiny-misaligned.toml")


def _grid(**kw):
    base = dict(pitch_px=(18.25, 18.25), centre_px=(100.3, 99.6), lenses=(11, 11),
                pixels=(201, 201), diameter_px=18.18)  # fmt: skip
    return SubimageGrid(**{**base, **kw})


# ---- the centre model -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("config", "rotation_deg", "offset_um"),
    [
        ("tiny.toml", 0.0, (0.0, 0.0)),
        ("tiny.toml", 0.0, (13.0, -7.0)),
        ("tiny-misaligned.toml", 0.7, (13.0, -7.0)),
        ("small.toml", -2.0, (-41.0, 33.0)),
        ("paper.toml", 0.2, (15.0, -22.5)),
    ],
)
def test_grid_from_camera_is_the_true_centres(config, rotation_deg, offset_um):
    """SubimageGrid.from_camera(cam).lens_centres_px() is lfsim's truth at every lens, for
    aligned, shifted and rotated + shifted arrays (the truth is computed independently from the
    config in lfsim.grids)."""
    cfg = _with_mla(load_config(CONFIGS / config), rotation_deg=rotation_deg, offset_um=offset_um)
    g = SubimageGrid.from_camera(Camera.from_config(cfg))
    assert g.rotation_deg == pytest.approx(rotation_deg, abs=1e-12)
    assert g.is_axis_aligned == (rotation_deg == 0.0)
    truth = lens_centres_px(cfg)
    got = g.lens_centres_px()
    assert got.shape == truth.shape == (cfg.mla.lenses[1], cfg.mla.lenses[0], 2)
    np.testing.assert_allclose(got, truth, rtol=0, atol=1e-9)
    # the test can fail: the offset moves the centre lens by offset (s_i + s_mu)/s_i / p_x px
    cam = Camera.from_config(cfg)
    g_px = (cam.image_distance + cam.mla_distance) / cam.image_distance / cam.pixel
    ny, nx = truth.shape[:2]
    np.testing.assert_allclose(
        truth[ny // 2, nx // 2] - np.array(cfg.sensor.pixels, float) / 2 + 0.5,
        np.array(offset_um) * 1e-3 * g_px, atol=1e-9,
    )  # fmt: skip


def test_aligned_grid_from_camera_is_unchanged(tiny_cam, paper_cam):
    """An aligned camera gives the grid it always gave (decoders cached on it, the bytes of
    every decoded view): rotation 0, no residual, per-axis centres, lens_centres_px equal to
    them bit for bit."""
    for cam in (tiny_cam, paper_cam):
        g = SubimageGrid.from_camera(cam)
        assert g.rotation_deg == 0.0 and g.residual_px is None and g.is_axis_aligned
        c = g.lens_centres_px()
        np.testing.assert_array_equal(c[0, :, 0], g.centres_px(0))
        np.testing.assert_array_equal(c[:, 0, 1], g.centres_px(1))
    assert SubimageGrid.from_camera(paper_cam).centre_px == (1500.0, 1500.0)


def test_rotation_turns_x_towards_y():
    """R(t) acts on (x, y) = (col, row): +x towards +y. Lens kx = nx - 1 (the +x end of the
    central row) moves to +row under a positive rotation, by pitch * 5 * sin(t)."""
    g = _grid(rotation_deg=2.0)
    c = g.lens_centres_px()
    t = math.radians(2.0)
    np.testing.assert_allclose(
        c[5, 10], [100.3 + 5 * 18.25 * math.cos(t), 99.6 + 5 * 18.25 * math.sin(t)]
    )
    np.testing.assert_allclose(
        c[10, 5], [100.3 - 5 * 18.25 * math.sin(t), 99.6 + 5 * 18.25 * math.cos(t)]
    )
    np.testing.assert_allclose(g.rotation_matrix() @ [1.0, 0.0], [math.cos(t), math.sin(t)])


def test_residual_adds_per_lens_and_is_read_only():
    res = np.random.default_rng(1).normal(0, 0.3, (11, 11, 2))
    g = _grid(rotation_deg=-0.5, residual_px=res)
    base = _grid(rotation_deg=-0.5)
    np.testing.assert_allclose(g.lens_centres_px() - base.lens_centres_px(), res, atol=1e-12)
    assert not g.is_axis_aligned and not _grid(residual_px=res).is_axis_aligned
    with pytest.raises(ValueError):
        g.residual_px[0, 0, 0] = 1.0  # stored read-only
    res[0, 0, 0] = 99.0  # a copy: the caller's array does not reach into the grid
    assert g.residual_px[0, 0, 0] != 99.0


def test_grid_is_compared_and_hashed_by_value():
    """decoder_for's LRU cache keys on the grid: equal grids (residual equal by value, not
    identity) hash alike; a different residual or rotation is a different grid."""
    res = np.full((11, 11, 2), 0.25)
    a, b = _grid(rotation_deg=0.3, residual_px=res), _grid(rotation_deg=0.3, residual_px=res.copy())
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    res2 = res.copy()
    res2[3, 4, 1] += 1e-9
    assert a != _grid(rotation_deg=0.3, residual_px=res2)
    assert a != _grid(rotation_deg=0.3) and _grid(rotation_deg=0.3) != _grid(rotation_deg=0.31)
    assert _grid() == _grid(rotation_deg=-0.0) and hash(_grid()) == hash(_grid(rotation_deg=-0.0))
    assert _grid() != "a grid"
    assert decoder_for(_grid()) is decoder_for(_grid())
    assert dataclasses.replace(a, rotation_deg=0.0) == _grid(residual_px=res)


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        (dict(residual_px=np.zeros((11, 10, 2))), r"shape \(ny, nx, 2\) = \(11, 11, 2\)"),
        (dict(residual_px=np.zeros((11, 11))), "shape"),
        (dict(residual_px=np.full((11, 11, 2), np.nan)), "residual_px must be finite"),
        (dict(residual_px=[["a"]]), "residual_px must be"),
        (dict(rotation_deg=math.inf), "rotation_deg must be finite"),
        (dict(rotation_deg=60.0), "within"),
        (dict(centre_px=(1.0,)), "centre_px must have two values"),
        (dict(centre_px=5.0), "centre_px must have two values"),
    ],
)
def test_bad_grid_is_refused_naming_the_field(kw, words):
    with pytest.raises(ValueError, match=words):
        _grid(**kw)


def test_per_axis_centres_refuse_a_rotated_grid():
    """centres_px(axis) would be wrong for a rotated grid (or one with a residual): refused."""
    with pytest.raises(ValueError, match="lens_centres_px"):
        _grid(rotation_deg=0.2).centres_px(0)
    with pytest.raises(ValueError, match="lens_centres_px"):
        _grid(residual_px=np.zeros((11, 11, 2))).centres_px(1)
    np.testing.assert_allclose(_grid().centres_px(0)[5], 100.3)


def test_off_sensor_uses_the_2d_centres():
    """A rotation that carries the corner lenses' centres off the sensor is caught; the crop
    of the inner lenses is still fine."""
    kw = dict(centre_px=(95.0, 95.0), pixels=(190, 190))
    assert _grid(**kw).off_sensor() is None  # aligned: centres 3.75 ... 186.25 px
    g = _grid(**kw, rotation_deg=3.0)  # the corners turn out to -0.9 px
    assert g.off_sensor() is not None and "rotation_deg 3" in g.off_sensor()
    assert g.off_sensor(((2, 7), (2, 7))) is None
    assert _grid(rotation_deg=0.5).off_sensor() is None


# ---- callers that build SubimageGrid.from_camera --------------------------------------------


def test_pixel_views_of_a_rotated_mla_follow_the_rotated_axes(mis_cfg):
    """lftrain.weights.pixel_views (MART's row blocks) on a rotated MLA: the pixel nearest each
    lens's true sub-image centre is in the central view, and the pixel nearest
    ``centre + R(t) (3, -2)`` is in view (ox, oy) = (3, -2). With the aligned formula (per-axis
    centres, no rotation) the corner lenses' pixels would be misassigned by the rotation's
    ~1.1 px at the corner."""
    from lftrain.weights import pixel_views

    cam = Camera.from_config(mis_cfg)
    views = pixel_views(cam)
    g = SubimageGrid.from_camera(cam)
    half = int(math.ceil(max(g.pitch_px) / 2))
    c = lens_centres_px(mis_cfg)[1:-1, 1:-1].reshape(-1, 2)  # lenses whose cells are on the sensor
    R = g.rotation_matrix()
    for ox, oy in ((0, 0), (3, -2), (-4, 4)):
        col, row = np.rint(c + (R @ [ox, oy])[None, :]).astype(int).T
        # the rounded pixel's own offset from its lens's centre along the lattice axes
        want_o = np.rint((np.column_stack([col, row]) - c) @ R).astype(int)  # R(-t) (p - c)
        want = (want_o[:, 1] + half) * (2 * half + 1) + (want_o[:, 0] + half)
        np.testing.assert_array_equal(views[row, col], want)
        assert np.mean(want == (oy + half) * (2 * half + 1) + (ox + half)) > 0.5


def test_exact_views_refuse_a_rotated_mla(mis_cfg):
    from lftrain.reference import exact_views

    cam = Camera.from_config(mis_cfg)
    dec = decoder_for(
        SubimageGrid.from_camera(Camera.from_config(_with_mla(mis_cfg, rotation_deg=0.0)))
    )
    with pytest.raises(ValueError, match="mla.rotation_deg"):
        exact_views(cam, np.array([[0.0, 0.0, 0.0, 0.0, 1.0]]), dec)
