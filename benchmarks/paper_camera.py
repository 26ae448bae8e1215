"""Issue 22: LF-DNNs on the paper camera's whole 3001^2 sensor, by ring of field radius.

For each fresh field (``lfsim.fields.particles.generate_particles`` of configs/paper.toml, seeds
from ``--seed``, default 20261222: no training or tuning used them; C cycles over ``--c``):

1. the exact raw image (``lfsim.renderers.analytic.render_image``), normalised to [0, 1], and
   with Gaussian noise of each ``--mu`` (``lftrain.data.samples.noisy_image``, the evaluation's);
2. one pass of each contender over the whole sensor (``LFDNNReconstructor``):
   * ``small`` - models/small (trained on the 601^2 small camera, world-grid target) with its
     record's camera swapped for the paper's: the transfer of issue 22's report;
   * ``small+chief`` - the same network's volume resampled from the chief-ray grid
     (``lftrain.data.chiefray.chief_ray_to_world``): what Eq. (1) alone buys, no training;
   * ``paper`` - ``--run`` (default models/paper), trained on windows in the chief-ray grid;
3. scores against the Gaussian sigma-0.75 truth of the same particles: Q (paper Eq. 5) over the
   whole volume, recall within 1 voxel, lateral RMS and the radial bias (perspective's sign:
   ``lftrain.evaluate.positions``, rings 0-2-4-6-8-10 mm of field radius), axial RMS.

Also timed: each contender's seconds per image (decode + network + resampling; fp32 and, with
``--bf16``, bf16 autocast) and the process's peak resident memory.

Run: ``.venv/bin/python -m benchmarks.paper_camera [--fields N] [--mu 0,0.2] [--run DIR]
[--contenders small,small+chief,paper] [--bf16] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RINGS_MM = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)


def _reconstructor(name: str, run: str, cfg, amp: str):
    from lftrain.lfdnn.checkpoint import load_run_checkpoint
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor

    if name.startswith("small"):
        ck = load_run_checkpoint(ROOT / "models" / "small")
        rec = ck["run"]
        ck["run"] = dataclasses.replace(rec, config=cfg)  # the same optics, a wider sensor
        return LFDNNReconstructor(ck, amp=amp)
    return LFDNNReconstructor(load_run_checkpoint(run), amp=amp)


def _score(vol, truth, table, vox, cfg) -> dict:
    from lftrain.evaluate.metrics import detect, quality
    from lftrain.evaluate.positions import localize, match_sample, true_positions

    det, _, _ = detect(vol)
    m = match_sample(localize(vol, det), true_positions(table, cfg.volume.size_mm, vox.voxel), (1.0,))
    return {"q": quality(vol, truth), "match": m}


def main(argv: list[str] | None = None) -> int:
    from lfsim.camera.grids import VoxelGrid
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.common.resources import config_path
    from lfsim.common.sysinfo import machine_name
    from lfsim.data.noise import seed_sequence
    from lfsim.fields.particles import generate_particles
    from lfsim.renderers.analytic import render_image
    from lfsim.renderers.render import normalise
    from lftrain.data.chiefray import chief_ray_to_world
    from lftrain.data.samples import noisy_image
    from lftrain.data.targets import TargetSettings
    from lftrain.evaluate.positions import position_errors

    ap = argparse.ArgumentParser(prog="python -m benchmarks.paper_camera", description=__doc__.split("\n")[0])
    ap.add_argument("--fields", type=int, default=6, help="fields per C (default 6)")
    ap.add_argument("--c", default="0.1,0.5,1.0", help="concentrations, ppm (default 0.1,0.5,1.0)")
    ap.add_argument("--mu", default="0", help="Gaussian noise levels (default 0)")
    ap.add_argument("--seed", type=int, default=20261222)
    ap.add_argument("--run", default=str(ROOT / "models" / "paper"))
    ap.add_argument("--contenders", default="small,small+chief,paper")
    ap.add_argument("--bf16", action="store_true", help="also time bf16 autocast")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    cfg = load_config(config_path("paper"))
    cam = Camera.from_config(cfg)
    vox = VoxelGrid.from_config(cfg)
    truth_model = TargetSettings("gaussian", 0.75)
    names = a.contenders.split(",")
    recs = {n: _reconstructor(n, a.run, cfg, "off") for n in names if n != "small+chief"}
    cs = [float(v) for v in a.c.split(",")]
    mus = [float(v) for v in a.mu.split(",")]
    results: dict = {"machine": machine_name(), "seed": a.seed, "rows": [], "seconds": {}}
    matches: dict = {}
    times: dict = {n: [] for n in recs}
    for ci, c in enumerate(cs):
        for k in range(a.fields):
            table = generate_particles(cfg, c, seed_sequence(a.seed, ci, k))
            raw, _ = normalise(render_image(cam, table)[0])
            truth = truth_model.voxelize(table, vox).volume
            for mu in mus:
                img = noisy_image(raw, mu, a.seed, 1000 * ci + k) if mu > 0 else raw
                vols = {}
                for n, r in recs.items():
                    t0 = time.perf_counter()
                    vols[n] = r(img).volume
                    times[n].append(time.perf_counter() - t0)
                if "small+chief" in names:
                    t0 = time.perf_counter()
                    vols["small+chief"] = chief_ray_to_world(vols["small"], vox, cam.object_distance)
                    times.setdefault("small+chief", []).append(times["small"][-1] + time.perf_counter() - t0)
                for n in names:
                    s = _score(vols[n], truth, table, vox, cfg)
                    matches.setdefault((n, c, mu), []).append(s.pop("match"))
                    results["rows"].append({"contender": n, "c": c, "mu": mu, "field": k, **s})
            print(f"C {c:g} field {k + 1}/{a.fields} done", flush=True)
    print(f"\nmachine: {results['machine']}; fresh analytic fields, seed {a.seed}, {a.fields} per C")
    print("contender     C     mu     Q     recall1  axialRMS  | ring mm: radial bias / lateral RMS (vox)")
    summary = []
    for (n, c, mu), ms in matches.items():
        e = position_errors(ms, vox.voxel, vox.counts[2], 0, RINGS_MM, (vox.counts[1], vox.counts[0]))
        q = float(np.mean([r["q"] for r in results["rows"] if (r["contender"], r["c"], r["mu"]) == (n, c, mu)]))
        rings = [(r["r_lo_mm"], r["r_hi_mm"], r["radial_bias_vox"], r["lateral_rms_vox"], r["true"]) for r in e.by_radius]
        summary.append({"contender": n, "c": c, "mu": mu, "q": q, "recall_1vox": e.recall["1"],
                        "axial_rms_vox": e.axial_rms_vox, "lateral_rms_vox": e.lateral_rms_vox,
                        "rings": rings})  # fmt: skip
        ring_txt = "  ".join(f"{lo:g}-{hi:g}: {b:+.3f}/{rms:.3f}" for lo, hi, b, rms, _ in rings)
        print(f"{n:12s} {c:4.2f} {mu:6.3f} {q:6.3f} {e.recall['1']:7.3f} {e.axial_rms_vox:8.3f}  | {ring_txt}")
    results["summary"] = summary
    for n, ts in times.items():
        results["seconds"][f"{n} fp32"] = float(np.median(ts))
    if a.bf16:
        raw, _ = normalise(render_image(cam, generate_particles(cfg, 0.5, seed_sequence(a.seed, 99)))[0])
        for n in recs:
            r = _reconstructor(n, a.run, cfg, "bf16")
            r(raw)  # warm
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                r(raw)
                ts.append(time.perf_counter() - t0)
            results["seconds"][f"{n} bf16"] = float(np.median(ts))
    results["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    print("\nseconds per whole-sensor image (median; decode + network + resampling):")
    for k, v in results["seconds"].items():
        print(f"  {k:20s} {v:.3f}")
    print(f"peak resident memory of this process: {results['peak_rss_gb']:.2f} GB")
    if a.json:
        a.json.write_text(json.dumps(results | {"rows": results["rows"]}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
