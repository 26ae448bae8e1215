"""lftrain.data.decode: conventions, exactness, disparity, refocusing, white images, torch path."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfsim.camera.grids import lens_grid
from lfsim.camera.optics import Camera, trace_rays
from lfsim.renderers.analytic import render_image
from lfsim.tools.white import white_image
from lftrain.data.decode import (
    Decoder,
    SubimageGrid,
    decoder_for,
    disparity_slope,
    encode_views,
    refocus,
    view_aperture_points,
    view_offsets,
    volume_crop,
)
from lftrain.methods.reference import exact_views
from tests.helpers import ROOT


def paper_decoder(cam, cfg, **kw):
    return decoder_for(SubimageGrid.from_camera(cam), volume_crop(cfg), **kw)


def slope_from_optics(cam, z):
    """The disparity derived in lftrain.data.decode.disparity_slope, written out independently:
    lenses per px of view offset = s_i^2 z p_x / ((s_o + z) s_o s_mu p_m)."""
    si, so, smu = cam.image_distance, cam.object_distance, cam.mla_distance
    return si**2 * z * cam.pixel / ((so + z) * so * smu * cam.mla_pitch)


def inner_views(dec, margin_px):
    """Views whose sample support (a square of half-width margin_px) lies inside the disc."""
    u, v = np.abs(dec.uv[:, 0]), np.abs(dec.uv[:, 1])
    return np.hypot(u + margin_px, v + margin_px) <= dec.grid.radius_px


# ---- conventions ----------------------------------------------------------------------------


def test_view_offsets_are_row_major_x_fastest():
    uv = view_offsets(18)
    assert uv.shape == (324, 2)
    np.testing.assert_array_equal(uv[0], [-8.5, -8.5])
    np.testing.assert_array_equal(uv[1], [-7.5, -8.5])  # x (u) varies fastest
    np.testing.assert_array_equal(uv[18], [-8.5, -7.5])
    np.testing.assert_array_equal(uv[-1], [8.5, 8.5])
    grid = uv.reshape(18, 18, 2)  # [jy, jx]: laid out like the sub-image, rows = y
    assert np.all(np.diff(grid[..., 0], axis=1) == 1) and np.all(np.diff(grid[..., 1], axis=0) == 1)
    np.testing.assert_array_equal(view_offsets(3)[:, 0], [-1, 0, 1] * 3)


def test_grid_from_camera_is_the_optics(paper_cam):
    g = SubimageGrid.from_camera(paper_cam)
    assert g.pitch_px == pytest.approx((100.4 / 5.5,) * 2, rel=1e-12)  # 18.2545 px
    assert g.centre_px == (1500.0, 1500.0)  # the axis crosses pixel (1500, 1500)
    assert g.diameter_px == pytest.approx(100 / 5.5, rel=1e-12)  # 18.18 px
    assert g.views_per_axis == 18
    for axis in (0, 1):
        k = np.arange(165)
        mm = paper_cam.subimage_centre(k, axis)
        np.testing.assert_allclose(g.centres_px(axis), mm / paper_cam.pixel + 1500, atol=1e-9)
    # the phase drifts: the pitch is 1004/55 px, so the sub-pixel phase takes 55 values
    steps = (g.centres_px(0) % 1) * 55
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert len(np.unique(np.round(steps) % 55)) == 55


def test_volume_crop_is_the_lens_grid_centred_on_the_axis(paper_cfg, tiny_cfg):
    assert volume_crop(paper_cfg) == ((12, 141), (12, 141))
    for cfg in (paper_cfg, tiny_cfg):
        (x0, nx), (y0, ny) = volume_crop(cfg)
        assert (nx, ny) == lens_grid(cfg)
        centre = (cfg.mla.lenses[0] - 1) // 2
        assert x0 + (nx - 1) // 2 == centre and y0 + (ny - 1) // 2 == centre


def test_view_sees_the_aperture_point_with_the_derived_sign(paper_cam):
    """Trace rays (paper Eq. 1 matrices) through aperture point a: the ray lands in the sub-image
    at offset u = -a s_mu / s_i (+ a term below 0.04 px), and view_aperture_points inverts that."""
    cam = paper_cam
    k = 97  # 15 lenses off axis
    c = cam.lens_centres(0)[k]
    centre = float(cam.subimage_centre(k, 0))
    a = np.linspace(-12.0, 12.0, 25)
    # a focused point imaged onto the lens centre: every ray crosses the MLA at c_k exactly
    x0 = -c * cam.object_distance / cam.image_distance
    rays = trace_rays(cam, x0, 0.0, 0.0, a, 0.0)
    assert np.all(rays["lens"][:, 0] == k)
    u_px = (rays["sensor"][:, 0] - centre) / cam.pixel
    np.testing.assert_allclose(
        u_px, -a * cam.mla_distance / cam.image_distance / cam.pixel, atol=1e-9
    )
    back = view_aperture_points(cam, np.column_stack([u_px, np.zeros_like(u_px)]))[:, 0]
    np.testing.assert_allclose(back, a, atol=1e-9)
    # a defocused point: rays cross lens k off its centre; the offset term stays below 0.04 px
    rays = trace_rays(cam, x0 + 0.003, 0.0, 2.0, a, 0.0)
    on_k = rays["lens"][:, 0] == k
    assert on_k.sum() >= 2
    u_px = (rays["sensor"][on_k, 0] - centre) / cam.pixel
    bound = 0.5 * cam.mla_pitch * cam.mla_distance / cam.image_distance / cam.pixel  # 0.036 px
    assert np.all(
        np.abs(u_px + a[on_k] * cam.mla_distance / cam.image_distance / cam.pixel) <= bound
    )
    # one pixel of view offset is 1.375 mm of aperture, 18 views span D = 25 mm
    assert abs(view_aperture_points(cam, [[1.0, 0.0]])[0, 0]) == pytest.approx(1.375, rel=1e-12)


def test_pixel_aligned_grid_reads_pixels_exactly():
    """Sample points on pixel centres: bilinear weights vanish and views are raw pixels."""
    g = SubimageGrid(
        pitch_px=(17.0, 17.0),
        centre_px=(60.0, 61.0),
        lenses=(7, 7),
        pixels=(121, 123),
        diameter_px=17.2,
    )
    assert g.views_per_axis == 17
    raw = np.random.default_rng(3).random((123, 121)).astype(np.float32)
    dec = Decoder(g)
    views = dec(raw)
    for v in (0, 100, 288):
        u, w = dec.uv[v]
        for r, c in ((0, 0), (3, 5), (6, 6)):
            col = int(60 + 17 * (dec.lens_x[c] - 3) + u)
            row = int(61 + 17 * (dec.lens_y[r] - 3) + w)
            assert views[v, r, c] == raw[row, col]


def test_object_orientation_flips_both_lens_axes(paper_cam, paper_cfg):
    raw = np.random.default_rng(0).random((3001, 3001)).astype(np.float32)
    s = paper_decoder(paper_cam, paper_cfg)(raw)
    o = paper_decoder(paper_cam, paper_cfg, orientation="object")(raw)
    np.testing.assert_array_equal(o, s[:, ::-1, ::-1])


def test_aperture_views_are_the_ones_inside_the_disc(paper_cam, paper_cfg):
    dec = paper_decoder(paper_cam, paper_cfg, views="aperture")
    r = 100 / 5.5 / 2
    want = [(u, v) for u, v in view_offsets(18) if u * u + v * v <= r * r]
    assert dec.uv.tolist() == [list(p) for p in want]
    full = paper_decoder(paper_cam, paper_cfg)
    raw = np.random.default_rng(1).random((3001, 3001)).astype(np.float32)
    sel = dec.view_index[:, 1] * 18 + dec.view_index[:, 0]
    np.testing.assert_array_equal(dec(raw), full(raw)[sel])


def test_decoder_is_cached_per_camera(paper_cam, paper_cfg):
    a = paper_decoder(paper_cam, paper_cfg)
    b = decoder_for(SubimageGrid.from_camera(Camera.from_config(paper_cfg)), volume_crop(paper_cfg))
    assert a is b
    assert paper_decoder(paper_cam, paper_cfg, orientation="object") is not a


def test_bad_input_is_refused(paper_cam, paper_cfg):
    dec = paper_decoder(paper_cam, paper_cfg)
    with pytest.raises(ValueError, match="3000 x 3001"):
        dec(np.zeros((3000, 3001), np.float32))
    with pytest.raises(ValueError, match="2-D"):
        dec(np.zeros((2, 3001, 3001), np.float32))
    with pytest.raises(ValueError, match="views must be one of"):
        Decoder(dec.grid, views="inside")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="does not fit"):
        Decoder(dec.grid, crop=((100, 141), (12, 141)))


# ---- exactness ------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pitch=st.floats(15.3, 21.7),
    phase=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    lenses=st.tuples(st.integers(3, 6), st.integers(3, 6)),
    fill=st.floats(0.85, 1.0),
    orientation=st.sampled_from(["sensor", "object"]),
    seed=st.integers(0, 2**31),
)
def test_encode_then_decode_is_the_identity(pitch, phase, lenses, fill, orientation, seed):
    """A light field bilinear in (u, v) per lens, written into a raw image and decoded back,
    comes out the same at every view whose taps lie in the lens's own cell: bilinear
    interpolation reproduces bilinear functions (float32 rounding only)."""
    nx, ny = 2 * lenses[0] + 1, 2 * lenses[1] + 1
    cols = int(math.ceil(nx * pitch)) + 8
    rows = int(math.ceil(ny * pitch)) + 6
    g = SubimageGrid(
        pitch_px=(pitch, pitch),
        centre_px=((cols - 1) / 2 + phase[0], (rows - 1) / 2 + phase[1]),
        lenses=(nx, ny),
        pixels=(cols, rows),
        diameter_px=fill * pitch,
    )
    dec = Decoder(g, orientation=orientation)
    rng = np.random.default_rng(seed)
    coef = rng.uniform(-1, 1, (4, ny, nx)) + np.array([3.0, 0, 0, 0])[:, None, None]
    u, v = dec.uv[:, 0, None, None], dec.uv[:, 1, None, None]
    s = 0.1
    lf = coef[0] + s * coef[1] * u + s * coef[2] * v + s * s * coef[3] * u * v
    back = dec(encode_views(lf, dec))
    safe = (np.abs(dec.uv) + 1 < 0.5 * pitch).all(axis=1)
    assert safe.sum() >= (g.views_per_axis - 2) ** 2
    scale = float(np.abs(lf).max())
    np.testing.assert_allclose(back[safe], lf[safe], rtol=0, atol=4e-7 * scale)


def test_decoded_analytic_image_equals_the_exact_views_on_a_pixel_aligned_camera():
    """A camera whose sub-images sit on an 18-px grid with the sample points on pixel centres:
    decoding the exact raw image (lfsim.renderers.analytic) must give the exact sub-aperture values
    (lftrain.methods.reference, an independent interval computation) at every depth."""
    pitch_mm = 0.1 * (200.0 + 0.8) / 200.0  # sub-image pitch 100.4 um
    cam = Camera(
        focal_length=100.0,
        f_number=4.0,
        magnification=-1.0,
        mla_pitch=0.1,
        mla_focal_length=0.8,
        mla_distance=0.8,
        lenses=(15, 15),
        pixel=pitch_mm / 18,  # 18 px per sub-image, n_p = floor(17.93) = 17
        pixels=(271, 271),
    )
    g = SubimageGrid.from_camera(cam)
    assert g.pitch_px == pytest.approx((18.0, 18.0), rel=1e-12) and g.views_per_axis == 17
    dec = Decoder(g, crop=((3, 9), (3, 9)))
    rng = np.random.default_rng(5)
    n = 40
    pts = np.column_stack(
        [rng.uniform(-0.35, 0.35, (n, 2)), rng.uniform(-3.55, 3.55, n), np.zeros(n), np.ones(n)]
    )
    img, _ = render_image(cam, pts)
    np.testing.assert_allclose(
        dec(img.astype(np.float32)), exact_views(cam, pts, dec), rtol=0, atol=2e-7 * img.max()
    )


# ---- disparity ------------------------------------------------------------------------------


@pytest.mark.parametrize("z", [-3.55, -2.0, -0.7, 0.0, 0.7, 2.0, 3.55])
def test_a_point_shifts_across_views_by_the_predicted_disparity(paper_cam, paper_cfg, z):
    """Ideal points at depth z: in each view the centroid (over lenses) moves linearly with the
    view offset, with the slope s_i^2 z p_x / ((s_o + z) s_o s_mu p_m) lenses per px.

    A view samples lenses, so a single point's centroid is quantised; 20 points whose MLA
    positions take 20 equally spaced sub-lens phases average that to within 0.5/20 lens per view
    (Hermite's identity). A least-squares slope over offsets u_j moves by at most
    delta * sum|u - mean| / sum (u - mean)^2 for per-view errors bounded by delta: the tolerance."""
    cam, n_ph = paper_cam, 20
    dec = paper_decoder(cam, paper_cfg)  # sensor orientation
    si, so = cam.image_distance, cam.object_distance
    L = so + z
    p = cam.mla_pitch
    phases = (np.arange(n_ph) + 0.5) / n_ph - 0.5
    lens = [(-48 + 24 * (i % 5), -36 + 24 * (i // 5)) for i in range(n_ph)]  # 24 lenses apart
    m0 = np.array(
        [
            [(kx + phases[i]) * p, (ky + phases[(7 * i) % n_ph]) * p]
            for i, (kx, ky) in enumerate(lens)
        ]
    )
    pts = np.column_stack([-m0 * L / si, np.full(n_ph, z), np.zeros(n_ph), np.ones(n_ph)])
    img, _ = render_image(cam, pts)
    views = dec(img.astype(np.float32))
    inner = inner_views(dec, 1.5)  # the view's support (pixel box + bilinear tent) is lit
    uv = dec.uv[inner]
    kx = dec.lens_x - (cam.lenses[0] - 1) / 2  # lens positions in lens units, MLA axes
    ky = dec.lens_y - (cam.lenses[1] - 1) / 2
    err = np.zeros((n_ph, inner.sum(), 2))
    for i, (lx, ly) in enumerate(lens):
        cx, cy = np.searchsorted(kx, lx), np.searchsorted(ky, ly)
        win = views[inner][:, cy - 9 : cy + 10, cx - 9 : cx + 10].astype(np.float64)
        tot = win.sum(axis=(1, 2))
        assert np.all(tot > 0)
        gx = (win.sum(axis=1) * kx[cx - 9 : cx + 10]).sum(axis=1) / tot
        gy = (win.sum(axis=2) * ky[cy - 9 : cy + 10]).sum(axis=1) / tot
        err[i, :, 0] = gx - m0[i, 0] / p
        err[i, :, 1] = gy - m0[i, 1] / p
    mean = err.mean(axis=0)  # (views, 2): the phase-averaged displacement in each view
    want = slope_from_optics(cam, z)
    assert float(disparity_slope(cam, z)) == pytest.approx(want, rel=1e-12, abs=1e-15)
    delta = 0.5 / n_ph
    for axis in (0, 1):
        t = uv[:, axis]
        design = np.column_stack([np.ones_like(t), t, uv[:, 1 - axis]])
        (icpt, slope, cross), *_ = np.linalg.lstsq(design, mean[:, axis], rcond=None)
        d = t - t.mean()
        tol = delta * np.abs(d).sum() / (d * d).sum()
        assert slope == pytest.approx(want, abs=tol), (axis, slope, want, tol)
        assert abs(cross) <= tol  # no shift across the other axis
        assert abs(icpt) <= delta  # the centre view sees the point where it crosses the MLA
    if z != 0:
        assert np.sign(want) == np.sign(z)  # beyond the focal plane: moves with +u


# ---- refocusing -----------------------------------------------------------------------------


def _rms_width(img, cy, cx, half=10):
    w = img[cy - half : cy + half + 1, cx - half : cx + half + 1]
    ys, xs = np.mgrid[-half : half + 1, -half : half + 1]
    tot = w.sum()
    mx, my = (w * xs).sum() / tot, (w * ys).sum() / tot
    return math.sqrt((w * (xs - mx) ** 2).sum() / tot), math.sqrt((w * (ys - my) ** 2).sum() / tot)


def test_shift_and_add_refocusing_sharpens_at_its_depth_and_blurs_elsewhere(paper_cam, paper_cfg):
    """Two points, at z = +3.55 and -3.55 mm. Refocused at a point's own depth, each view's image
    of it is moved back onto one place: per view it covers at most 2 lenses per axis (variance
    <= 1/4, centroid within 1/2 lens), the linear-interpolation shift adds at most 1/4, so the rms
    width is <= sqrt(1/2 + 1/4) lens per axis. Refocused at the other depth the views' images
    stay spread by the slope difference d: rms width >= d * std(u) - 1/2 (Minkowski)."""
    cam = paper_cam
    dec = paper_decoder(cam, paper_cfg)
    depths = (3.55, -3.55)
    lens = ((-20, 5), (20, -5))
    pts = []
    for z, (kx, ky) in zip(depths, lens, strict=True):
        L = cam.object_distance + z
        m0 = np.array([kx + 0.31, ky - 0.17]) * cam.mla_pitch
        pts.append([*(-m0 * L / cam.image_distance), z, 0.0, 1.0])
    img, _ = render_image(cam, np.array(pts))
    views = dec(img.astype(np.float32))
    inner = inner_views(dec, 1.5)  # equally lit views: the bounds assume equal weights
    uv = dec.uv[inner]
    std_u = float(np.sqrt(((uv - uv.mean(axis=0)) ** 2).mean(axis=0)).min())
    sharp = math.sqrt(0.5 + 0.25)
    centre = (cam.lenses[0] - 1) // 2 - dec.crop[0][0]
    for i, z in enumerate(depths):
        ref = refocus(views[inner], uv, float(disparity_slope(cam, z)))
        for j, (kx, ky) in enumerate(lens):
            wx, wy = _rms_width(ref, centre + ky, centre + kx)
            if i == j:
                assert max(wx, wy) <= sharp, (z, j, wx, wy)
            else:
                d = abs(float(disparity_slope(cam, depths[j]) - disparity_slope(cam, z)))
                blur = d * std_u - 0.5
                assert blur > sharp  # the bounds separate
                assert min(wx, wy) >= blur, (z, j, wx, wy, blur)


# ---- white images ---------------------------------------------------------------------------


def test_views_of_a_white_image_are_flat_inside_the_aperture(small):
    """A view reads 4 pixels whose centres lie within 1 px of its sample point; each is wholly
    lit (= 1) when its box, grown by the lens cell's smear, lies inside the disc. Such views are
    1 at every lens; views whose 4 pixels lie wholly outside the disc are 0."""
    cfg, cam = small
    dec = paper_decoder(cam, cfg)  # the small camera: the paper's optics on 33 x 33 lenses
    views = dec(white_image(cam)[0])
    r = dec.grid.radius_px
    h = cam.mla_pitch * cam.mla_distance / cam.image_distance / cam.pixel  # smear, 0.073 px
    u, v = np.abs(dec.uv[:, 0]), np.abs(dec.uv[:, 1])
    e = 1.5 + h / 2  # half-side of the support of a view's 4 pixels, smear included
    flat = np.hypot(u + e, v + e) <= r
    dark = np.ones_like(flat)
    pitch = dec.grid.pitch_px[0]
    for cx in (-pitch, 0.0, pitch):  # nor any neighbour's disc
        for cy in (-pitch, 0.0, pitch):
            dx = np.maximum(np.abs(dec.uv[:, 0] - cx) - e, 0)
            dy = np.maximum(np.abs(dec.uv[:, 1] - cy) - e, 0)
            dark &= np.hypot(dx, dy) >= r
    assert flat.sum() >= 120 and dark.sum() >= 4
    np.testing.assert_allclose(views[flat], 1.0, rtol=0, atol=2e-7)
    assert np.all(views[dark] == 0)
    assert np.all((views >= 0) & (views <= 1 + 2e-7))


@pytest.fixture(scope="module")
def small():
    from lfsim.camera.load import load_config
    from tests.helpers import CONFIGS

    cfg = load_config(CONFIGS / "small.toml")
    return cfg, Camera.from_config(cfg)


# ---- torch ----------------------------------------------------------------------------------


def test_torch_path_matches_numpy(paper_cam, paper_cfg):
    raw = np.random.default_rng(2).random((3001, 3001)).astype(np.float32)
    for kw in ({}, {"views": "aperture", "orientation": "object"}, {"interpolation": "nearest"}):
        dec = paper_decoder(paper_cam, paper_cfg, **kw)
        want = dec(raw)
        got = dec.torch(torch.from_numpy(raw))
        assert got.dtype == torch.float32 and tuple(got.shape) == want.shape
        np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=2e-7)
    # batches and float64, differentiable
    dec = paper_decoder(paper_cam, paper_cfg)
    batch = torch.from_numpy(np.stack([raw, raw[::-1].copy()])).double().requires_grad_(True)
    out = dec.torch(batch)
    assert tuple(out.shape) == (2, *dec.shape) and out.dtype == torch.float64
    np.testing.assert_allclose(out[1].detach().numpy(), dec(raw[::-1].copy()), rtol=0, atol=2e-7)
    out[0, 5, 3, 4].backward()
    g = batch.grad[0]
    assert float(g.sum()) == pytest.approx(1.0) and int((g != 0).sum()) <= 4  # bilinear: 4 taps


@pytest.mark.gpu
def test_torch_path_on_cuda(paper_cam, paper_cfg):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    raw = np.random.default_rng(4).random((3001, 3001)).astype(np.float32)
    dec = paper_decoder(paper_cam, paper_cfg)
    got = dec.torch(torch.from_numpy(raw).cuda())
    assert got.device.type == "cuda"
    np.testing.assert_allclose(got.cpu().numpy(), dec(raw), rtol=0, atol=2e-7)


# ---- packaging ------------------------------------------------------------------------------


def test_lftrain_never_imports_mitsuba_or_drjit():
    code = (
        "import sys\n"
        "import lftrain, lftrain.cli, lftrain.data.decode, lftrain.data.calibrate, lftrain.data.targets, "
        "lftrain.data.dataset, lftrain.data.shards, lftrain.methods.reference, lftrain.common.plots\n"
        "from lftrain.cli import build_parser; build_parser()\n"
        "bad = [m for m in ('mitsuba', 'drjit') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)
