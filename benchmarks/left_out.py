"""What the camera model leaves out, measured on the PSF (paper camera): SSIM and relative L1 of
the analytic PSF against the same PSF with each effect added.

* particle size: an ideal point against the 10 um particle (the model keeps the particle);
* diffraction at the microlens (Airy radius 1.22 lambda f_m / p_m = 5.2 um at 532 nm, f/8): the
  PSF rendered on a 5x finer sensor, convolved with the Airy pattern, binned back to pixels;
* diffraction at the main lens (the same Airy radius on the MLA, image side f/8): it blurs the
  particle's image on the MLA, which softens the lens cuts like a larger particle: approximated
  by a particle whose image is wider by the Airy disc's diameter added in quadrature;
* cos^4 fall-off: every ray weighted by cos^4 of its angle to the axis (a plain-numpy trace with
  the same rays with and without the weight, so the Monte Carlo noise cancels).

Run: ``.venv/bin/python -m benchmarks.left_out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_psf
from lfsim.renderers.diffraction import airy_radius, apply, pixel_kernel
from lfsim.tools.psf import POSITIONS, compare

ROOT = Path(__file__).resolve().parents[1]
LAMBDA_MM = 532e-6


def conv2(img: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Full 2-D convolution by FFT (same size as img, kernel centred)."""
    s = (img.shape[0] + k.shape[0] - 1, img.shape[1] + k.shape[1] - 1)
    out = np.fft.irfft2(np.fft.rfft2(img, s) * np.fft.rfft2(k, s), s)
    r0, c0 = k.shape[0] // 2, k.shape[1] // 2
    return out[r0 : r0 + img.shape[0], c0 : c0 + img.shape[1]]


def with_microlens_diffraction(cam: Camera, x, y, z, d) -> tuple[np.ndarray, np.ndarray]:
    """(PSF, PSF with microlens diffraction), both on the same coarse window."""
    f = 5
    fine = dataclasses.replace(
        cam, pixel=cam.pixel / f, pixels=(cam.pixels[0] * f, cam.pixels[1] * f)
    )
    p = render_psf(fine, x, y, z, d)
    pad = 4 * f
    img = np.pad(p.image, pad)
    r0, c0 = p.row0 - pad, p.col0 - pad
    # align the window to whole coarse pixels
    a, b = (-r0) % f, (-c0) % f
    img = np.pad(
        img, ((a, (f - (img.shape[0] + a) % f) % f), (b, (f - (img.shape[1] + b) % f) % f))
    )
    radius = airy_radius(cam, LAMBDA_MM * 1e6)
    blurred = conv2(img, pixel_kernel(fine.pixel, radius, supersample=1))

    def binned(m):
        return m.reshape(m.shape[0] // f, f, m.shape[1] // f, f).sum(axis=(1, 3))

    return binned(img), binned(blurred)


def with_cos4(cam: Camera, x, y, z, d, n=4_000_000, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """(PSF, PSF with cos^4 weights) from the same numpy rays, on the PSF's window."""
    from lfsim.camera.optics import trace_rays

    rng = np.random.default_rng(seed)
    r = np.sqrt(rng.random(n)) * cam.aperture_radius
    t = rng.random(n) * 2 * np.pi
    a, b = r * np.cos(t), r * np.sin(t)
    side = d * math.sqrt(math.pi) / 2
    x0 = x + (rng.random(n) - 0.5) * side
    y0 = y + (rng.random(n) - 0.5) * side
    tr = trace_rays(cam, x0, y0, z, a, b)
    L = cam.object_distance + z
    cos2 = L**2 / (L**2 + (a - x0) ** 2 + (b - y0) ** 2)
    p = render_psf(cam, x, y, z, d)
    h, w = p.image.shape
    col = tr["pixel"][:, 0] - p.col0
    row = tr["pixel"][:, 1] - p.row0
    ok = tr["on_mla"] & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    idx = row[ok] * w + col[ok]
    plain = np.bincount(idx, minlength=h * w).reshape(h, w) / n
    weighted = np.bincount(idx, weights=cos2[ok] ** 2, minlength=h * w).reshape(h, w) / n
    return plain, weighted


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--depths", default="-10,-3.55,-1.7,0,1.7,3.55,10")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cam = Camera.from_config(load_config(ROOT / "configs" / "paper.toml"))
    depths = [float(v) for v in args.depths.split(",")]
    d = 0.010
    airy = 1.22 * LAMBDA_MM * cam.image_f_number
    d_wide = math.sqrt((d * math.sqrt(math.pi) / 2) ** 2 + (2 * airy) ** 2) * 2 / math.sqrt(math.pi)
    rows = []
    print("SSIM (rel L1) of the model's PSF against the PSF with the effect, paper camera")
    print(
        f"{'position':>12} {'z':>6} {'particle size':>16} {'microlens diffr.':>17} "
        f"{'main-lens diffr.':>17} {'cos^4':>16}"
    )
    for name, (x, y) in POSITIONS.items():
        if name == "field edge":
            x, y = 7.05, 7.05  # the volume's corner: the largest field angle
        for z in depths:
            model = render_psf(cam, x, y, z, d)
            full = model.full(cam)
            r0, c0 = model.row0, model.col0
            h, w = model.image.shape
            point = render_psf(cam, x, y, z, 0.0).full(cam)[r0 : r0 + h, c0 : c0 + w]
            ps = compare(point, model.image)
            plain, blurred = with_microlens_diffraction(cam, x, y, z, d)
            md = compare(blurred, plain)
            # the --diffraction-nm option (pixel-level kernel on the binned PSF) vs the fine grid
            opt = compare(apply(cam, plain, LAMBDA_MM * 1e6), blurred)
            wide = render_psf(cam, x, y, z, d_wide).full(cam)[r0 : r0 + h, c0 : c0 + w]
            mm = compare(wide, full[r0 : r0 + h, c0 : c0 + w])
            c_plain, c_w = with_cos4(cam, x, y, z, d)
            c4 = compare(c_w, c_plain)
            rows.append(
                {
                    "position": name,
                    "x_mm": x,
                    "y_mm": y,
                    "depth_mm": z,
                    "particle_size": ps,
                    "microlens_diffraction": md,
                    "main_lens_diffraction": mm,
                    "cos4": c4,
                    "diffraction_option_error": opt,
                }
            )
            print(
                f"{name:>12} {z:>6.2f} {ps['ssim']:>8.4f} ({ps['rel_l1']:5.3f}) "
                f"{md['ssim']:>8.4f} ({md['rel_l1']:5.3f}) {mm['ssim']:>8.4f} ({mm['rel_l1']:5.3f}) "
                f"{c4['ssim']:>8.4f} ({c4['rel_l1']:5.3f})"
            )
    for key in (
        "particle_size",
        "microlens_diffraction",
        "main_lens_diffraction",
        "cos4",
        "diffraction_option_error",
    ):
        worst = min(rows, key=lambda r: r[key]["ssim"])
        print(
            f"worst {key}: SSIM {worst[key]['ssim']:.4f}, rel L1 {worst[key]['rel_l1']:.4f} "
            f"({worst['position']}, z = {worst['depth_mm']})"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
