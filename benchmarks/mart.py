"""The weight matrix (paper Eq. 2) and MART / PR-MART: build time, size, seconds per image.

Prints, for one config (default ``small``; ``--config paper`` is the paper-scale target: W built
in <= 10 min and held in <= 16 GB, 5 MART iterations in <= 2 min on the 2-core CPU):

1. the build of W (:func:`lftrain.weights.build_weights`, point basis): seconds, non-zeros,
   bytes as MART holds it, the process's peak resident memory;
2. the operator's setup (view blocks and their transposes uploaded);
3. on an exact C = 0.5 image (``lfsim.analytic``): pre-recognition, and 5 MART iterations,
   median of ``--repeats``; the bytes one iteration streams (the matrix twice: W_B E and
   W_B^T log r per block) over its time, the effective memory bandwidth, beside a STREAM-like
   numpy copy measured in the same run.

Run: ``.venv/bin/python -m benchmarks.mart [--config small|paper] [--repeats 3] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path

import numpy as np

from lfsim.analytic import render_image
from lfsim.config import load_config
from lfsim.optics import Camera
from lfsim.particles import generate_particles
from lfsim.sysinfo import machine_name
from lftrain.mart import MartOperator, MartSettings
from lftrain.weights import build_weights

ROOT = Path(__file__).resolve().parents[1]


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux


def _copy_bandwidth_gbs(n: int = 1 << 27) -> float:
    a = np.ones(n, dtype=np.float32)
    b = np.empty_like(a)
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        np.copyto(b, a)
        ts.append(time.perf_counter() - t0)
    return 2 * a.nbytes / min(ts) / 1e9


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cfg = load_config(ROOT / "configs" / f"{args.config}.toml")
    print(f"benchmarks.mart on {machine_name()}, config {cfg.name}")
    W = build_weights(cfg)
    st = W.stats()
    rss_build = _peak_rss_gb()
    print(f"weight matrix: {st['build_seconds']:.1f} s, {st['voxels']:,} voxels, {st['nnz']:,} "
          f"non-zeros ({st['nnz_per_voxel']:.0f}/voxel), {st['bytes'] / 1e9:.2f} GB; peak RSS "
          f"{rss_build:.1f} GB")  # fmt: skip
    op = MartOperator(W)
    print(f"operator setup: {op.setup_seconds:.1f} s; peak RSS {_peak_rss_gb():.1f} GB")
    cam = Camera.from_config(cfg)
    img, _ = render_image(cam, generate_particles(cfg, 0.5, 7))
    img /= img.max()
    res = {}
    for name, s in (("mart", MartSettings()), ("pr-mart", MartSettings(pre_recognition=True))):
        runs = [op.reconstruct(img, s).seconds for _ in range(args.repeats)]
        res[name] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    it = res["mart"]["iterations"] / MartSettings().iterations
    streamed = 2 * (W.data.nbytes + W.indices.nbytes + W.indptr.nbytes)
    bw = _copy_bandwidth_gbs()
    print(f"MART, 5 iterations: {res['mart']['iterations']:.2f} s ({it:.3f} s per iteration); "
          f"PR-MART: pre-recognition {res['pr-mart']['pre_recognition']:.2f} s + "
          f"{res['pr-mart']['iterations']:.2f} s")  # fmt: skip
    print(
        f"one iteration streams {streamed / 1e9:.2f} GB: {streamed / it / 1e9:.1f} GB/s; "
        f"numpy copy in the same run: {bw:.1f} GB/s (ratio {streamed / it / 1e9 / bw:.2f})"
    )
    out = {"machine": machine_name(), "config": cfg.name, "weights": st,
           "peak_rss_gb": _peak_rss_gb(), "setup_s": op.setup_seconds, "seconds": res,
           "iteration_s": it, "streamed_gb": streamed / 1e9, "copy_gbs": bw}  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
