"""Optional microlens diffraction (lfsim.renderers.diffraction)."""

import numpy as np
import pytest

from lfsim.renderers.analytic import render_psf
from lfsim.renderers.diffraction import airy, airy_radius, apply, blur, pixel_kernel


def test_airy_pattern_and_radius(paper_cam):
    # 1.22 lambda N with N = f_m / p_m = 8 at 532 nm: 5.19 um
    r = airy_radius(paper_cam, 532)
    assert r == pytest.approx(1.22 * 532e-6 * 8)
    assert airy(np.array(0.0), r) == pytest.approx(1.0)
    assert airy(np.array(r), r) == pytest.approx(0.0, abs=1e-6)  # first dark ring
    # Rayleigh's encircled energy 1 - J0(v)^2 - J1(v)^2 (v = 3.8317 r / r0): 83.8 % inside the
    # first dark ring; on a grid out to 4 r0 the share of that disc is EE(v0) / EE(4 v0)
    t = np.linspace(0, np.pi, 2001)

    def ee(v):
        j0 = np.trapezoid(np.cos(v * np.sin(t)), t) / np.pi
        j1 = np.trapezoid(np.cos(t - v * np.sin(t)), t) / np.pi
        return 1 - j0**2 - j1**2

    v0 = 3.831705970207512
    assert ee(v0) == pytest.approx(0.838, abs=1e-3)
    x = np.linspace(-4 * r, 4 * r, 321)
    xx, yy = np.meshgrid(x, x)
    rr = np.hypot(xx, yy)
    e = airy(rr, r)
    assert e[rr <= r].sum() / e[rr <= 4 * r].sum() == pytest.approx(ee(v0) / ee(4 * v0), rel=5e-3)


def test_pixel_kernel_is_normalised_and_symmetric(paper_cam):
    k = pixel_kernel(paper_cam.pixel, airy_radius(paper_cam, 532))
    assert k.shape == (7, 7) and k.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(k, k.T, atol=1e-15)
    np.testing.assert_allclose(k, k[::-1, ::-1], atol=1e-15)
    assert k[3, 3] == k.max()


def test_blur_conserves_flux_and_spreads_a_point():
    img = np.zeros((21, 21))
    img[10, 10] = 1.0
    k = pixel_kernel(0.0055, 0.0052)
    out = blur(img, k)
    assert out.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(out[7:14, 7:14], k, atol=1e-15)


def test_apply_zero_is_identity_and_blurs_the_sub_image(paper_cam):
    psf = render_psf(paper_cam, 0.0, 0.0, 0.0, 0.01)
    img = np.pad(psf.image, 5)
    assert apply(paper_cam, img, 0.0) is img
    out = apply(paper_cam, img, 532)
    assert out.sum() == pytest.approx(img.sum())
    # a flat disc keeps its centre and loses its sharp rim: more pixels lit, lower edge pixels
    assert (out > 1e-6).sum() > (img > 1e-6).sum()
    assert out[img.shape[0] // 2, img.shape[1] // 2] == pytest.approx(img.max(), rel=1e-3)
