"""The weight matrix (paper Eq. 2) and MART / PR-MART: build time, size, seconds per image.

Prints, for one config (default ``small``; ``--config paper`` is the paper-scale target: W built
in <= 10 min and held in <= 16 GB, 5 MART iterations in <= 2 min on the 2-core CPU):

1. the build of W (:func:`lftrain.methods.weights.build_weights`, point basis): seconds, non-zeros,
   bytes as MART holds it, the process's peak resident memory;
2. the operator's setup (view blocks and their transposes uploaded);
3. on an exact C = 0.5 image (``lfsim.renderers.analytic``): pre-recognition, and 5 MART iterations,
   median of ``--repeats``; the bytes one iteration streams (the matrix twice: W_B E and
   W_B^T log r per block) over its time, the effective memory bandwidth, beside a STREAM-like
   numpy copy measured in the same run.

4. with ``--sweep``: MART's quality (Q, recall, ghost rate, against the trilinear target) over a
   grid of relaxation, dark-pixel floor, PR dilation and basis, on exact images at C = 0.1, 0.5,
   1 (3 seeds each): the measurement behind the defaults (``docs/mart.md``); and the block
   update of :mod:`lftrain.methods.mart` against a plain pixel-by-pixel loop of Elsinga's update (one
   seed per C).

Run: ``.venv/bin/python -m benchmarks.mart [--config small|paper] [--repeats 3] [--sweep]
[--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path

import numpy as np

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.common.sysinfo import machine_name
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image
from lftrain.methods.mart import MartOperator, MartSettings
from lftrain.methods.weights import build_weights

ROOT = Path(__file__).resolve().parents[1]


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux


def _rss_gb() -> float:
    """Current resident size (GB), from /proc (0 where there is none)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1e6
    except OSError:  # pragma: no cover
        pass
    return 0.0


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
    ap.add_argument("--sweep", action="store_true", help="also the settings sweep (item 4)")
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
    rss_setup = _rss_gb()
    print(f"operator setup: {op.setup_seconds:.1f} s; peak RSS {_peak_rss_gb():.1f} GB, "
          f"now {rss_setup:.1f} GB")  # fmt: skip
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
           "peak_rss_gb": _peak_rss_gb(), "rss_after_setup_gb": rss_setup, "setup_s": op.setup_seconds, "seconds": res,
           "iteration_s": it, "streamed_gb": streamed / 1e9, "copy_gbs": bw}  # fmt: skip
    print("the ground truth's own reprojection residual through W (how far from the image the "
          "best point-basis volume can be):")  # fmt: skip
    out["truth_residual"] = {}
    from lfsim.camera.grids import VoxelGrid
    from lftrain.data.targets import voxelize
    from lftrain.methods.mart import reprojection_residual

    grid = VoxelGrid.from_config(cfg)
    for c in (0.1, 0.5, 1.0):
        parts = generate_particles(cfg, c, 7)
        im, _ = render_image(cam, parts)
        rr = {sp: reprojection_residual(W, voxelize(parts, grid, spread=sp).volume, im)
              for sp in ("trilinear", "box")}  # fmt: skip
        out["truth_residual"][str(c)] = rr
        print(f"  C = {c:g}: trilinear target {rr['trilinear']:.3f}, box target {rr['box']:.3f}")
    if args.sweep:
        out["truth_residual_supersample_2"] = truth_residual_fine(cfg, cam)
        out["sweep"] = sweep(cfg, W, op)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def truth_residual_fine(cfg, cam) -> dict:
    """The truth's residual through W built on the grid refined twice per axis (the target on
    that grid too): how much of the mismatch the 0.1 mm grid causes."""
    from lfsim.camera.grids import VoxelGrid
    from lftrain.data.targets import voxelize
    from lftrain.methods.mart import reprojection_residual

    W2 = build_weights(cfg, supersample=2)
    g = VoxelGrid.from_config(cfg)
    fine = VoxelGrid(g.size, g.voxel / 2)
    res = {}
    print("the truth's residual with W on the grid refined twice (--supersample 2):")
    for c in (0.1, 0.5, 1.0):
        parts = generate_particles(cfg, c, 7)
        im, _ = render_image(cam, parts)
        res[str(c)] = reprojection_residual(W2, voxelize(parts, fine).volume, im)
        print(f"  C = {c:g}: {res[str(c)]:.3f}")
    return res


SWEEP = [
    ("point", dict(relax=1.0, floor=0.01)),
    ("point", dict(relax=0.1, floor=0.03)),
    ("point", dict(relax=1.0, floor=0.03)),
    ("point", dict(relax=0.5, floor=0.03)),
    ("point", dict(relax=0.25, floor=0.03)),
    ("point", dict(relax=0.25, floor=0.01)),
    ("point", dict(relax=0.25, floor=0.1)),
    ("point", dict(relax=0.25, floor=0.03, iterations=1)),
    ("point", dict(relax=0.25, floor=0.03, iterations=10)),
    ("point", dict(relax=0.25, floor=0.03, pre_recognition=True, pr_dilate_px=0)),
    ("point", dict(relax=0.25, floor=0.03, pre_recognition=True, pr_dilate_px=3)),
    ("point", dict(relax=0.25, floor=0.03, pre_recognition=True, pr_dilate_px=6)),
    ("point", dict(relax=0.25, floor=0.03, pre_recognition=True, pr_dilate_px=10)),
    ("box", dict(relax=0.25, floor=0.03)),
    ("box", dict(relax=1.0, floor=0.01)),
]


def sweep(cfg, W, op) -> list[dict]:
    """Mean Q / recall / ghost rate of each setting of :data:`SWEEP` (item 4)."""
    from lfsim.camera.grids import VoxelGrid
    from lftrain.data.targets import voxelize
    from lftrain.evaluate.metrics import score

    cam = Camera.from_config(cfg)
    grid = VoxelGrid.from_config(cfg)
    cases = []
    for c in (0.1, 0.5, 1.0):
        for seed in (11, 12, 13):
            parts = generate_particles(cfg, c, seed)
            img, _ = render_image(cam, parts)
            cases.append((c, parts, img / img.max(), voxelize(parts, grid).volume))
    ops = {"point": op}
    rows = []
    print("\nsettings sweep (exact images, 3 seeds x C = 0.1, 0.5, 1; mean over all 9):")
    print(f"{'basis':6} {'settings':62} {'Q':>6} {'recall':>7} {'ghost':>6}")
    for basis, kw in SWEEP:
        if basis not in ops:
            ops[basis] = MartOperator(build_weights(cfg, basis=basis))
        s = MartSettings(**kw)
        sc = [score(ops[basis].reconstruct(img, s).volume, t, p, grid.size, grid.voxel)
              for _, p, img, t in cases]  # fmt: skip
        row = {"basis": basis, **s.to_dict(), "q": float(np.mean([x.q for x in sc])),
               "recall": float(np.mean([x.recall for x in sc])),
               "ghost_rate": float(np.mean([x.ghost_rate for x in sc]))}  # fmt: skip
        rows.append(row)
        desc = ", ".join(f"{k}={v}" for k, v in kw.items())
        print(f"{basis:6} {desc:62} {row['q']:6.3f} {row['recall']:7.2f} {row['ghost_rate']:6.2f}")
    print("\nblock update against Elsinga's pixel-by-pixel loop (defaults, seed 11):")
    s = MartSettings()
    for c, p, img, t in cases[::3]:
        t0 = time.perf_counter()
        ref = sequential_mart(W, img, s)
        t_ref = time.perf_counter() - t0
        a = score(ref, t, p, grid.size, grid.voxel)
        b = score(op.reconstruct(img, s).volume, t, p, grid.size, grid.voxel)
        rows.append({"reference_c": c, "q_loop": a.q, "q_block": b.q, "loop_s": t_ref})
        print(
            f"  C = {c:g}: Q loop {a.q:.3f} ({t_ref:.1f} s), block {b.q:.3f}; recall "
            f"{a.recall:.2f} / {b.recall:.2f}; ghost rate {a.ghost_rate:.2f} / {b.ghost_rate:.2f}"
        )
    return rows


def sequential_mart(W, image, s: MartSettings) -> np.ndarray:
    """Elsinga's MART as a plain loop over the pixels (the reference for the block update):
    E_j <- E_j (max(I_i, f) / max(sum_k w_ik E_k, f))^(mu w_ij / max_k w_ik), uniform start."""
    A = W.csr()
    img = W.rows_of(image).astype(np.float64)
    fl = s.floor * img.max()
    E = np.ones(W.n_voxels)
    E *= img.sum() / float(np.asarray(A.sum(axis=0)).ravel() @ E)
    ip, ind, dat = A.indptr, A.indices, A.data.astype(np.float64)
    for _ in range(s.iterations):
        for i in range(A.shape[0]):
            a, b = ip[i], ip[i + 1]
            if a == b:
                continue
            j, w = ind[a:b], dat[a:b]
            r = max(img[i], fl) / max(float(w @ E[j]), fl)
            E[j] *= r ** (s.relax * w / w.max())
    return E.reshape(W.grid_shape).astype(np.float32)


if __name__ == "__main__":
    raise SystemExit(main())
