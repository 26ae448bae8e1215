"""Analytic tracer: full paper-scale images (3001^2) at C = 0.1, 0.5 and 1 ppm.

Prints, per concentration, the median seconds per image over the repeats (after one warm-up),
rectangle integrals ("area evaluations") per second and particles per second.
Run: ``.venv/bin/python -m benchmarks.analytic [--repeats N] [--threads T]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from lfsim.analytic import render_image
from lfsim.config import load_config
from lfsim.optics import Camera
from lfsim.particles import generate_particles
from lfsim.sysinfo import machine_name

ROOT = Path(__file__).resolve().parents[1]


def run(repeats: int = 5, threads: int | None = None, config: str = "paper") -> list[dict]:
    cfg = load_config(ROOT / "configs" / f"{config}.toml")
    cam = Camera.from_config(cfg)
    rows = []
    for c in (0.1, 0.5, 1.0):
        table = generate_particles(cfg, c, seed=1234)
        render_image(cam, table, threads=threads)  # warm-up
        times, evals = [], 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            _, st = render_image(cam, table, threads=threads)
            times.append(time.perf_counter() - t0)
            evals = st.evaluations
        med = statistics.median(times)
        rows.append(
            {
                "config": config,
                "concentration_ppm": c,
                "particles": int(table.shape[0]),
                "median_s": med,
                "min_s": min(times),
                "max_s": max(times),
                "evaluations": evals,
                "evaluations_per_s": evals / med,
                "particles_per_s": table.shape[0] / med,
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="default: all available CPUs")
    ap.add_argument("--config", default="paper", choices=["paper", "small", "tiny"])
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args(argv)
    rows = run(args.repeats, args.threads, args.config)
    print(f"analytic tracer, {args.config} config, {machine_name()}, median of {args.repeats}")
    print(
        f"{'C (ppm)':>8} {'particles':>9} {'s/image':>8} {'[min, max]':>15} {'Meval/s':>8} {'kpart/s':>8}"
    )
    for r in rows:
        print(
            f"{r['concentration_ppm']:>8.1f} {r['particles']:>9d} {r['median_s']:>8.3f} "
            f"[{r['min_s']:.3f}, {r['max_s']:.3f}] {r['evaluations_per_s'] / 1e6:>8.2f} "
            f"{r['particles_per_s'] / 1e3:>8.1f}"
        )
    base = rows[0]["median_s"]
    print("ratio of s/image to C = 0.1: " + ", ".join(f"{r['median_s'] / base:.2f}" for r in rows))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine_name(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
