"""A misaligned MLA in lftrain.data.decode (issue 13 item 3): the shared centre model
(``SubimageGrid`` with ``rotation_deg`` and ``residual_px``), its truth from the optics
(:func:`lfsim.camera.grids.lens_centres_px`), and what refuses a grid it cannot handle."""

import dataclasses
import math
import pickle

import numpy as np
import pytest

from lfsim.camera.grids import lens_centres_px, sensor_shape
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_image
from lftrain.data.decode import (
    Decoder,
    MlaFrame,
    SubimageGrid,
    decoder_for,
    disparity_slope,
    volume_crop,
)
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
    config in lfsim.camera.grids)."""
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
    h = pickle.loads(pickle.dumps(g))  # as DataLoader workers get it
    assert h == g and hash(h) == hash(g) and not h.residual_px.flags.writeable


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
    """lftrain.methods.weights.pixel_views (MART's row blocks) on a rotated MLA: the pixel nearest each
    lens's true sub-image centre is in the central view, and the pixel nearest
    ``centre + R(t) (3, -2)`` is in view (ox, oy) = (3, -2). With the aligned formula (per-axis
    centres, no rotation) the corner lenses' pixels would be misassigned by the rotation's
    ~1.1 px at the corner."""
    from lftrain.methods.weights import pixel_views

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
    from lftrain.methods.reference import exact_views

    cam = Camera.from_config(mis_cfg)
    dec = decoder_for(
        SubimageGrid.from_camera(Camera.from_config(_with_mla(mis_cfg, rotation_deg=0.0)))
    )
    with pytest.raises(ValueError, match="mla.rotation_deg"):
        exact_views(cam, np.array([[0.0, 0.0, 0.0, 0.0, 1.0]]), dec)


# ---- the 2-D gather (a rotated grid, or one with a residual) --------------------------------


def _bilinear_reference(raw, pts, nearest=False):
    """Slow reference sampler: each point (col, row) px read bilinearly from the four pixels
    around it (the nearest pixel for nearest), pixels off the sensor read 0."""
    rows, cols = raw.shape
    out = np.zeros(len(pts))
    for s, (x, y) in enumerate(pts):
        if nearest:
            taps = [(math.floor(y + 0.5), math.floor(x + 0.5), 1.0)]
        else:
            c0, r0 = math.floor(x), math.floor(y)
            fx, fy = x - c0, y - r0
            taps = [(r0, c0, (1 - fy) * (1 - fx)), (r0, c0 + 1, (1 - fy) * fx),
                    (r0 + 1, c0, fy * (1 - fx)), (r0 + 1, c0 + 1, fy * fx)]  # fmt: skip
        for r, c, w in taps:
            if 0 <= r < rows and 0 <= c < cols:
                out[s] += w * raw[r, c]
    return out


@pytest.mark.parametrize(
    "kw",
    [{}, {"views": "aperture"}, {"interpolation": "nearest"}, {"orientation": "object"}],
)
def test_general_path_equals_the_separable_path_on_an_aligned_grid(small_cfg, kw):
    """(a) A grid with rotation 0 and a zero residual decodes by the 2-D gather; it gives the
    separable path's views to float32 rounding (2 ulp of the values, < 1, here 2.4e-7), on the
    volume's crop and on the whole lens grid, whose outer views read off the sensor."""
    g = SubimageGrid.from_camera(Camera.from_config(small_cfg))
    g0 = dataclasses.replace(g, residual_px=np.zeros((*g.lenses[::-1], 2)))
    raw = np.random.default_rng(0).random(sensor_shape(g.pixels)).astype(np.float32)
    for crop in (volume_crop(small_cfg), None):
        a, b = Decoder(g, crop, **kw), Decoder(g0, crop, **kw)
        assert a.separable and not b.separable
        assert a.footprint == b.footprint
        np.testing.assert_allclose(b(raw), a(raw), rtol=0, atol=5e-7)


def test_rotated_grid_samples_the_rotated_view_offsets(tiny_cfg):
    """On a rotated grid with a residual, view (u, v) of lens k is the raw image read at
    c(k) + R(t) (u, v) (bilinear; 0 off the sensor), against a slow per-sample reference; the
    grid's corner sub-images reach off the sensor, so taps there are dropped."""
    g0 = SubimageGrid.from_camera(Camera.from_config(tiny_cfg))
    res = np.random.default_rng(5).uniform(-0.4, 0.4, (11, 11, 2))
    raw = np.random.default_rng(6).random(sensor_shape(g0.pixels))
    for interp in ("bilinear", "nearest"):
        for orientation in ("sensor", "object"):
            g = dataclasses.replace(g0, rotation_deg=-1.5, residual_px=res, centre_px=(100.8, 99.3))
            dec = Decoder(g, orientation=orientation, interpolation=interp, views="aperture")
            c = g.lens_centres_px()[np.ix_(dec.lens_y, dec.lens_x)]
            pts = c[None] + (dec.uv @ g.rotation_matrix().T)[:, None, None, :]
            want = _bilinear_reference(raw, pts.reshape(-1, 2), interp == "nearest")
            assert np.any((pts < -0.5) | (pts > 200.5))  # some samples fall off the sensor
            got = dec(raw.astype(np.float32)).reshape(-1)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_rotated_torch_path_equals_numpy_and_is_differentiable(mis_cfg):
    """(c) Decoder.torch on a rotated grid equals __call__ to float32 rounding, batched, in
    every view selection and interpolation; it is linear in the raw image, so its gradient
    must satisfy the adjoint identity <D raw, G> = <raw, dD^T G>."""
    import torch

    g = SubimageGrid.from_camera(Camera.from_config(mis_cfg))
    assert not g.is_axis_aligned
    raw = np.random.default_rng(2).random((2, *sensor_shape(g.pixels))).astype(np.float32)
    for kw in ({}, {"views": "aperture", "orientation": "object"}, {"interpolation": "nearest"}):
        dec = decoder_for(g, **kw)
        want = np.stack([dec(r) for r in raw])
        got = dec.torch(torch.from_numpy(raw)).numpy()
        assert got.shape == (2, *dec.shape)
        np.testing.assert_allclose(got, want, rtol=0, atol=5e-7)
    dec = decoder_for(g)
    t = torch.from_numpy(raw[0]).double().requires_grad_(True)
    G = torch.from_numpy(np.random.default_rng(3).random(dec.shape))
    (dec.torch(t) * G).sum().backward()
    lhs = float((torch.from_numpy(dec(raw[0]).astype(np.float64)) * G).sum())
    rhs = float((t.detach() * t.grad).sum())
    assert rhs == pytest.approx(lhs, rel=1e-6)


def test_rotated_decoder_refuses_nan_where_it_reads(mis_cfg):
    g = SubimageGrid.from_camera(Camera.from_config(mis_cfg))
    dec = decoder_for(g, volume_crop(mis_cfg))
    raw = np.zeros(sensor_shape(g.pixels), dtype=np.float32)
    rows, cols = dec.footprint
    raw[0, 0] = np.nan  # outside what the crop reads: ignored
    assert rows.start > 0 and np.isfinite(dec(raw)).all()
    raw[(rows.start + rows.stop) // 2, (cols.start + cols.stop) // 2] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        dec(raw)


# ---- the test: disparity of a rotated, shifted camera -------------------------------


def _views_centroids(cfg, x0, y0, z, grid=None):
    """Exact raw image (lfsim.renderers.analytic) of one particle whose image on the MLA is a square of
    exactly one lens pitch, decoded on the whole grid but its outer ring (sensor orientation):
    the particle's intensity centroid in each inner view, in lens units of the MLA's lattice
    (k - (n - 1)/2). Returns (uv (V, 2) px, centroids (V, 2) lenses, camera, grid).

    Why it measures position without bias: the light of view u in lens k is
    phi_k(a) (the part of the particle's MLA image in lens k's cell) averaged over the view's
    aperture kernel; for a square of side one pitch, sum_k k phi_k(a) is exactly the square's
    centre (the cell-integrated centroid of a box of whole-cell width is exact), so the
    centroid is the MLA crossing at the kernel's mean aperture point. Views whose kernel (the
    pixel box plus the bilinear support, 1.5 px) is cut by the aperture rim are left out."""
    cam = Camera.from_config(cfg)
    side = cam.mla_pitch * (cam.object_distance + z) / cam.image_distance  # one pitch on the MLA
    img, _ = render_image(cam, np.array([[x0, y0, z, side * 2 / math.sqrt(math.pi), 1.0]]))
    g = grid or SubimageGrid.from_camera(cam)
    nx, ny = g.lenses
    dec = Decoder(g, crop=((1, nx - 2), (1, ny - 2)))
    inner = np.hypot(np.abs(dec.uv[:, 0]) + 1.5, np.abs(dec.uv[:, 1]) + 1.5) <= g.radius_px
    V = dec(img.astype(np.float32)).astype(np.float64)[inner]
    tot = V.sum(axis=(1, 2))
    cx = (V.sum(axis=1) * (dec.lens_x - (nx - 1) / 2)).sum(axis=1) / tot
    cy = (V.sum(axis=2) * (dec.lens_y - (ny - 1) / 2)).sum(axis=1) / tot
    return dec.uv[inner], np.column_stack([cx, cy]), cam, g


def _fit(uv, cen):
    """Least squares ``cen[:, i] = b_i + s_iu u + s_iv v``: (2, 3) rows (b, s_u, s_v) per axis."""
    A = np.column_stack([np.ones(len(uv)), uv])
    return np.linalg.lstsq(A, cen, rcond=None)[0].T


#: field positions (mm): the centre and near the four corners of small's 2.5 mm volume (each
#: 9.4 lenses off the axis on the MLA; the 0.95 mm keeps the +-1.2 lens disparity inside the grid)
FIELD = [(0.0, 0.0), (0.95, 0.95), (-0.95, 0.95), (0.95, -0.95), (-0.95, -0.95)]


@pytest.fixture(scope="module")
def small_cfg():
    return load_config(CONFIGS / "small.toml")


@pytest.fixture(scope="module")
def aligned_fits(small_cfg):
    return {
        (p, z): _fit(*_views_centroids(small_cfg, *p, z)[:2]) for p in FIELD for z in (2.0, -2.0)
    }


@pytest.mark.parametrize(("rotation_deg", "offset_um"), [(0.5, (13.0, -7.0)), (2.0, (-30.0, 41.0))])
@pytest.mark.parametrize("z", [2.0, -2.0])
def test_rotated_shifted_camera_shows_the_aligned_disparity(
    small_cfg, aligned_fits, rotation_deg, offset_um, z
):
    """(b) Issue 13's test. A point at z = +-2 mm, at the centre and near the corners of the
    field, seen by a small camera whose MLA is rotated and shifted, decoded at the true centres
    (SubimageGrid.from_camera) with the view offsets along the rotated axes: in each view it
    sits where the aligned camera's views put it, in the MLA's frame,

        k(u, v) = R(-t) (m0 - offset) / p_m + disparity_slope(z) (u, v),   m0 = -(x0, y0) s_i / L,

    i.e. the same disparity (slope along u and v, no cross-talk) as the aligned camera's.

    Tolerances, from the aligned camera measured the same way (fixture aligned_fits): its
    slopes come within 5.2e-4 lenses/px of disparity_slope (0.136 at z = 2 mm: 0.4 %), its
    intercepts within 1.1e-3 lenses and its views within 0.019 lenses of the line (the
    bilinear interpolation's error); the rotated cameras measure within 5e-4, 1.9e-3 and
    0.019 (issue-13 development run). Bounds: 1.5e-3 lenses/px on every slope (a decoder that
    kept the offsets along the sensor axes has the cross-slope -+s sin t = 4.7e-3 at 2 deg,
    checked below), 4e-3 lenses on the intercept (the un-calibrated aligned grid is off by
    0.42 lens at these corners at 2 deg), 0.03 lenses per view.
    """
    cfg = _with_mla(small_cfg, rotation_deg=rotation_deg, offset_um=offset_um)
    t = math.radians(rotation_deg)
    for x0, y0 in FIELD:
        uv, cen, cam, g = _views_centroids(cfg, x0, y0, z)
        s = float(disparity_slope(cam, z))
        m0 = -np.array([x0, y0]) * cam.image_distance / (cam.object_distance + z)
        k0 = g.rotation_matrix().T @ (m0 - np.array(cam.mla_offset)) / cam.mla_pitch
        # the same point through the MLA's frame: the aligned camera's crossing of p' = to_mla(p)
        p_mla = MlaFrame.from_camera(cam).to_mla(np.array([x0, y0, z]))
        np.testing.assert_allclose(
            k0,
            -p_mla[:2] * cam.image_distance / (cam.object_distance + z) / cam.mla_pitch,
            atol=1e-12,
        )
        fit = _fit(uv, cen)
        np.testing.assert_allclose(fit[:, 0], k0, atol=4e-3, err_msg=f"intercept at {(x0, y0)}")
        np.testing.assert_allclose(
            fit[:, 1:], [[s, 0.0], [0.0, s]], atol=1.5e-3, err_msg=f"{(x0, y0)}"
        )
        np.testing.assert_allclose(fit[:, 1:], aligned_fits[(x0, y0), z][:, 1:], atol=1.5e-3)
        line = k0[None, :] + s * uv
        assert np.abs(cen - line).max() <= 0.03, (x0, y0)
    if rotation_deg == 2.0:
        # the control: the true centres, but view offsets along the sensor's axes (rotation 0,
        # the rotation put into the residual) give the cross-slope s sin t the test rules out
        truth = g.lens_centres_px()
        flat = dataclasses.replace(g, rotation_deg=0.0)
        ctrl = dataclasses.replace(flat, residual_px=truth - flat.lens_centres_px())
        np.testing.assert_allclose(ctrl.lens_centres_px(), truth, atol=1e-9)
        uv, cen, _, _ = _views_centroids(cfg, 0.95, 0.95, z, grid=ctrl)
        fit = _fit(uv, cen)
        np.testing.assert_allclose(fit[0, 2], s * math.sin(t), rtol=0.2)  # d k_x / dv
        assert abs(fit[0, 2]) > 3 * 1.5e-3


# ---- the MLA's frame ------------------------------------------------------------------------


def test_mla_frame_of_a_grid_is_the_cameras(small_cfg):
    """MlaFrame.from_grid reads the rotation and the centre lens's MLA position off a grid (e.g.
    a calibration) with the nominal optics; on the true grid it is the camera's own frame."""
    from lftrain.data.decode import MlaFrame

    mis = _with_mla(small_cfg, rotation_deg=-1.3, offset_um=(41.0, -27.5))
    cam, nominal = Camera.from_config(mis), Camera.from_config(small_cfg)
    a = MlaFrame.from_grid(SubimageGrid.from_camera(cam), nominal)
    b = MlaFrame.from_camera(cam)
    assert a.rotation_deg == pytest.approx(b.rotation_deg, abs=1e-12)
    np.testing.assert_allclose(a.offset_mm, (0.041, -0.0275), atol=1e-12)
    np.testing.assert_allclose(b.offset_mm, (0.041, -0.0275), atol=1e-15)
    assert MlaFrame.from_camera(nominal).is_identity and not b.is_identity
    assert MlaFrame.from_grid(SubimageGrid.from_camera(nominal), nominal).is_identity


def test_mla_frame_round_trips_and_has_the_derived_signs():
    """to_world(to_mla(p)) = p; the centre lens's chief-ray point p0(z) = -offset (s_o + z)/s_i
    maps to the MLA frame's axis; a positive rotation turns world +x towards -y' in the MLA
    frame (the frame is turned by +t, so points in it by -t)."""
    from lftrain.data.decode import MlaFrame

    f = MlaFrame(2.0, (0.03, -0.02), 200.0, 200.0)
    p = np.random.default_rng(4).uniform(-1.5, 1.5, (50, 3))
    np.testing.assert_allclose(f.to_world(f.to_mla(p)), p, atol=1e-14)
    np.testing.assert_allclose(f.to_mla(f.to_world(p)), p, atol=1e-14)
    for z in (-3.0, 0.0, 2.5):
        p0 = [-0.03 * (200 + z) / 200, 0.02 * (200 + z) / 200, z]
        np.testing.assert_allclose(f.to_mla(np.array(p0)), [0.0, 0.0, z], atol=1e-15)
    g = MlaFrame(2.0, (0.0, 0.0), 200.0, 200.0)
    t = math.radians(2.0)
    np.testing.assert_allclose(
        g.to_mla(np.array([1.0, 0.0, 0.7])), [math.cos(t), -math.sin(t), 0.7]
    )
    table = np.array([[0.5, -0.2, 1.0, 0.01, 0.7]])
    np.testing.assert_allclose(f.particles_to_mla(table)[0, 3:], [0.01, 0.7])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        f.to_mla(np.zeros((4, 2)))
