"""Optional microlens diffraction: a pixel-level Airy blur of a rendered image.

The geometric model leaves diffraction out. Its largest part, the microlens's (each lens of pitch
p_m and focal length f_m images the main aperture onto the sensor), blurs every sub-image by an
Airy pattern of first-zero radius 1.22 lambda f_m / p_m (5.2 um = 0.94 px at 532 nm, f/8);
docs/psf.md measures that it changes PSFs by up to 19 % relative L1 within the volume. With
``--diffraction-nm LAMBDA`` the renderers convolve their image with that pattern integrated over
the pixels (computed on a 5x finer grid). Convolving the binned image instead of the fine one is
an approximation; ``benchmarks.left_out`` measures its error against the fine-grid convolution.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from lfsim.camera.optics import Camera


def airy_radius(cam: Camera, wavelength_nm: float) -> float:
    """First-zero radius of the microlens's Airy pattern on the sensor (mm)."""
    return 1.22 * wavelength_nm * 1e-6 * cam.mla_focal_length / cam.mla_pitch


def _j1(v: np.ndarray) -> np.ndarray:
    """Bessel J1 by its integral (1/pi) int_0^pi cos(t - v sin t) dt (200 nodes: < 1e-6 here)."""
    t = np.linspace(0.0, math.pi, 201)
    return np.trapezoid(np.cos(t - v[..., None] * np.sin(t)), t, axis=-1) / math.pi


def airy(r_mm: np.ndarray, radius_mm: float) -> np.ndarray:
    """Airy intensity (peak 1) at distance ``r_mm`` for first-zero radius ``radius_mm``."""
    v = 3.831705970207512 * np.asarray(r_mm, dtype=np.float64) / radius_mm
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(v > 1e-12, (2.0 * _j1(v) / np.where(v > 1e-12, v, 1.0)) ** 2, 1.0)


@lru_cache(maxsize=8)
def pixel_kernel(
    pixel_mm: float, radius_mm: float, rings: int = 3, supersample: int = 5
) -> np.ndarray:
    """The Airy pattern integrated over pixels: (2h + 1, 2h + 1), sums to 1, h covering ``rings``
    first-zero radii. Each pixel's value is the mean over ``supersample``^2 points in it."""
    h = int(math.ceil(rings * radius_mm / pixel_mm))
    s = supersample
    sub = (np.arange(s) + 0.5) / s - 0.5
    c = np.arange(-h, h + 1)
    x = (c[:, None] + sub[None, :]).ravel() * pixel_mm
    fine = airy(np.hypot(*np.meshgrid(x, x)), radius_mm)
    k = fine.reshape(2 * h + 1, s, 2 * h + 1, s).mean(axis=(1, 3))
    return k / k.sum()


def blur(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``image`` convolved with a small odd ``kernel`` (zero outside the image; flux that the
    blur carries past the sensor's edge is lost, as on a real sensor)."""
    h = kernel.shape[0] // 2
    pad = np.pad(np.asarray(image, dtype=np.float64), h)
    out = np.zeros(image.shape, dtype=np.float64)
    rows, cols = image.shape
    for i in range(kernel.shape[0]):
        for j in range(kernel.shape[1]):
            w = kernel[i, j]
            if w > 0:
                # kernel symmetric: correlation == convolution
                out += w * pad[i : i + rows, j : j + cols]
    return out


def apply(cam: Camera, image: np.ndarray, wavelength_nm: float) -> np.ndarray:
    """The image with microlens diffraction at ``wavelength_nm`` (0: unchanged)."""
    if wavelength_nm <= 0:
        return image
    return blur(image, pixel_kernel(cam.pixel, airy_radius(cam, wavelength_nm)))
