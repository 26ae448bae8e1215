"""How much the particle model matters, measured with the analytic tracer (paper camera).

1. ideal point (d = 0) vs a 10 um particle: relative L1 of the PSF against depth;
2. the tracer's particle model (a square of the disc's area) vs a uniformly bright *disc*, the
   disc built from ~300 tiny squares on a fine grid inside it (a quadrature whose own error is
   the staircase of its rim, ~1/20 of the particle);
at lateral positions on a lens centre, a lens edge, a lens corner and a generic point.
Run: ``.venv/bin/python -m benchmarks.particle_model``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_image, render_psf

ROOT = Path(__file__).resolve().parents[1]
POSITIONS = {
    "lens centre": (0.0, 0.0),
    "lens edge": (0.05, 0.0),
    "lens corner": (0.05, 0.05),
    "generic": (0.2137, -0.1432),
}


def disc_table(x, y, z, d, n=20):
    """A disc of diameter d as the n x n grid squares whose centres lie inside it."""
    h = d / n
    u = (np.arange(n) + 0.5) * h - d / 2
    uu, vv = np.meshgrid(u, u)
    inside = uu**2 + vv**2 <= (d / 2) ** 2
    k = int(inside.sum())
    side_d = h * 2 / math.sqrt(math.pi)  # diameter whose equal-area square has side h
    return np.column_stack(
        [x + uu[inside], y + vv[inside], np.full(k, z), np.full(k, side_d), np.full(k, 1.0 / k)]
    )


def rel_l1(p, q):
    return float(np.abs(p - q).sum() / np.abs(q).sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--depths", default="-3.55,-1.7,-0.5,0,0.5,1.7,3.55,10")
    args = ap.parse_args(argv)
    cam = Camera.from_config(load_config(ROOT / "configs" / "tiny.toml"))
    depths = [float(v) for v in args.depths.split(",")]
    d = 0.010
    print("relative L1 of the PSF (sum |a - b| / sum b), tiny config (paper optics)")
    print(f"{'position':>12} {'z (mm)':>7} {'point vs 10um square':>21} {'square vs disc':>15}")
    worst_pt, worst_sq = 0.0, 0.0
    for name, (x, y) in POSITIONS.items():
        for z in depths:
            sq = render_psf(cam, x, y, z, d).full(cam)
            pt = render_psf(cam, x, y, z, 0.0).full(cam)
            disc, _ = render_image(cam, disc_table(x, y, z, d))
            a, b = rel_l1(pt, sq), rel_l1(sq, disc)
            worst_pt, worst_sq = max(worst_pt, a), max(worst_sq, b)
            print(f"{name:>12} {z:>7.2f} {100 * a:>20.2f}% {100 * b:>14.2f}%")
    print(f"worst: point vs particle {100 * worst_pt:.2f} %, square vs disc {100 * worst_sq:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
