"""Analytic tracer: full paper-scale images (3001^2) at C = 0.1, 0.5 and 1 ppm, today's tracer
against the one before issue 15 (``lfsim/analytic.py`` at commit 3573a47, loaded from git
history), timed in the same run.

Per repeat, every case is rendered by both, in alternating order (old first on even repeats,
new first on odd ones), after one warm-up of each that also checks that they agree (largest
pixel difference over the largest pixel). The cases: the three concentrations, and the rotated
MLA's exact path (200 particles of the C = 0.1 field, [mla] rotation_deg = 0.7,
offset_um = [13, -7]). Prints, per case, the median wall seconds per image of each, their
ratio, the median of the per-repeat ratios (the robust figure on a shared machine: both sides
of a ratio ran within seconds of each other), the ratio of the fastest runs (the least
disturbed), the ratio of the CPU times (the process's and its worker processes'), images per
second,
area evaluations per second and the projected wall time of 20,000 images
(``lfsim render --count 20000 --renderer analytic`` or ``lftrain fit`` on fields rendered on
the fly), with the CPU model and the load average before and after. The load average says how
far the wall times are the machine's speed: on a shared machine they are not, ratios are.

Run: ``.venv/bin/python -m benchmarks.analytic [--repeats N] [--threads T] [--config NAME]
[--json FILE]``; ``--threads 1`` is how ``lftrain.data.synthetic`` renders. ``--profile`` prints
instead where today's tracer spends its CPU time on one C = 0.5 image, by stage. Without git
or without the baseline commit it times today's tracer alone and says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import statistics
import time
import types
from pathlib import Path

import numpy as np

from benchmarks.baseline import module_at
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.common.io import write_bytes
from lfsim.common.sysinfo import default_threads, machine_name
from lfsim.fields.particles import generate_particles
from lfsim.renderers import analytic

ROOT = Path(__file__).resolve().parents[1]

#: the last commit with the tracer as issue 15 measured it (0.78 s per image at C = 0.5)
BASELINE_COMMIT = "3573a47"
CONCENTRATIONS_PPM = (0.1, 0.5, 1.0)
#: the dataset size the projection is for (``lfsim render --count 20000``)
PROJECTED_IMAGES = 20_000


def load_baseline(commit: str = BASELINE_COMMIT) -> types.ModuleType | str:
    """``lfsim/analytic.py`` as of ``commit`` (:func:`benchmarks.baseline.module_at`: it
    imports today's ``lfsim.camera.optics``, ``lfsim.camera.geometry`` ..., whose helpers it uses are
    unchanged), or a sentence saying why not."""
    return module_at(commit, "lfsim/analytic.py")


def _cpu() -> float:
    """CPU seconds of this process (all its threads) and of its kept worker processes
    (:func:`lfsim.renderers.forkpool.cpu_seconds`, which the process clock does not count)."""
    from lfsim.renderers import forkpool

    return time.process_time() + forkpool.cpu_seconds()


def _timed(module, cam, table, threads):
    """(wall s, CPU s of this process and its workers), image, stats."""
    t0, c0 = time.perf_counter(), _cpu()
    image, stats = module.render_image(cam, table, threads=threads)
    return (time.perf_counter() - t0, _cpu() - c0), image, stats


#: the rotated path (Green's theorem, docs/analytic.md "A rotated MLA"), timed on a few
#: particles of the same camera with ``[mla] rotation_deg = 0.7``, ``offset_um = [13, -7]``
ROTATED_PARTICLES = 200


def _rotated_camera(cfg):
    mla = dataclasses.replace(cfg.mla, rotation_deg=0.7, offset_um=(13.0, -7.0))
    return Camera.from_config(dataclasses.replace(cfg, mla=mla))


def run(repeats: int = 5, threads: int | None = None, config: str = "paper") -> dict:
    cfg = load_config(ROOT / "configs" / f"{config}.toml")
    cam = Camera.from_config(cfg)
    baseline = load_baseline()
    impls = {"new": analytic}
    note = None
    if isinstance(baseline, str):
        note = f"baseline {BASELINE_COMMIT} not loaded ({baseline}): today's tracer alone"
    else:
        impls["old"] = baseline
    tables = {c: generate_particles(cfg, c, seed=1234) for c in CONCENTRATIONS_PPM}
    cams = {c: cam for c in CONCENTRATIONS_PPM}
    # the rotated path: the first particles of the C = 0.1 field
    tables["rotated"] = tables[CONCENTRATIONS_PPM[0]][:ROTATED_PARTICLES]
    cams["rotated"] = _rotated_camera(cfg)
    times = {(c, k): [] for c in tables for k in impls}
    cpu = {(c, k): [] for c in tables for k in impls}
    evals, agreement = {}, {}
    for c, table in tables.items():  # warm-up, and the two must agree
        _, img_new, st = _timed(analytic, cams[c], table, threads)
        evals[c] = st.evaluations
        if "old" in impls:
            _, img_old, _ = _timed(baseline, cams[c], table, threads)
            agreement[c] = float(np.abs(img_new - img_old).max() / max(img_old.max(), 1e-300))
    for r in range(repeats):
        order = list(impls) if r % 2 else list(reversed(impls))
        for c, table in tables.items():
            for k in order:
                (wall, cpu_s), _, _ = _timed(impls[k], cams[c], table, threads)
                times[(c, k)].append(wall)
                cpu[(c, k)].append(cpu_s)
    rows = []
    for c, table in tables.items():
        new = statistics.median(times[(c, "new")])
        row = {
            "case": "rotated MLA 0.7 deg" if c == "rotated" else f"C = {c} ppm",
            "concentration_ppm": CONCENTRATIONS_PPM[0] if c == "rotated" else c,
            "particles": int(table.shape[0]),
            "evaluations": evals[c],
            "new_median_s": new,
            "new_times_s": times[(c, "new")],
            "new_cpu_median_s": statistics.median(cpu[(c, "new")]),
            "images_per_s": 1.0 / new,
            "evaluations_per_s": evals[c] / new,
            "projected_h": PROJECTED_IMAGES * new / 3600.0,
        }
        if "old" in impls:
            old = statistics.median(times[(c, "old")])
            pairs = zip(times[(c, "old")], times[(c, "new")], strict=True)
            row.update(
                old_median_s=old,
                old_times_s=times[(c, "old")],
                old_cpu_median_s=statistics.median(cpu[(c, "old")]),
                cpu_ratio=statistics.median(cpu[(c, "old")]) / statistics.median(cpu[(c, "new")]),
                ratio_of_medians=old / new,
                median_ratio=statistics.median(o / n for o, n in pairs),
                min_ratio=min(times[(c, "old")]) / min(times[(c, "new")]),
                old_projected_h=PROJECTED_IMAGES * old / 3600.0,
                max_rel_difference=agreement[c],
            )
        rows.append(row)
    return {"config": config, "threads": threads, "note": note, "rows": rows}


def profile(config: str = "paper", concentration_ppm: float = 0.5) -> list[tuple[str, float]]:
    """Where today's tracer spends its CPU time on one image (one thread, cProfile with the
    process's CPU clock, after a warm-up): (stage, seconds) with the total first. The profiler
    adds its own overhead to every call (a few per cent)."""
    import cProfile
    import pstats

    cfg = load_config(ROOT / "configs" / f"{config}.toml")
    cam = Camera.from_config(cfg)
    table = generate_particles(cfg, concentration_ppm, seed=1234)
    analytic.render_image(cam, table, threads=1)
    prof = cProfile.Profile(timer=time.process_time)
    prof.enable()
    analytic.render_image(cam, table, threads=1)
    prof.disable()
    stats = pstats.Stats(prof).stats

    def cum(name):  # cumulative seconds of the functions called ``name``
        return sum(v[3] for k, v in stats.items() if k[2] == name)

    def own(name):
        return sum(v[2] for k, v in stats.items() if k[2] == name)

    seg, terms, block = cum("_axis_segments"), cum("_edge_terms"), cum("__init__")
    pairs = cum("pairs")
    return [
        ("total", cum("render_image")),
        ("segments (lens pieces, pixel split)", seg),
        ("per-end corner terms of the rim formula", terms),
        ("rest of the per-block work (sort, ...)", block - seg - terms),
        ("pairs: inside prefix, rim tests, rim values", pairs),
        ("  of which the rim's corner formula", cum("linear_corner_integral")),
        ("flat pixel indices", cum("scatter") - pairs),
        ("np.add.at into the image", own("<method 'at' of 'numpy.ufunc' objects>")),
    ]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number (got {text!r})") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {value})")
    return value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.analytic",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--repeats", type=_positive_int, default=5, help="timed repeats (default 5)")
    ap.add_argument(
        "--threads",
        type=_positive_int,
        default=None,
        help="render_image's workers, both tracers (default: all available CPUs; today's "
        "tracer runs them as processes on an aligned MLA, the old one as threads)",
    )
    ap.add_argument("--config", default="paper", choices=["paper", "small", "tiny"])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON (atomically)")
    ap.add_argument(
        "--profile",
        action="store_true",
        help="instead: where today's tracer spends its CPU time on one C = 0.5 image (1 thread)",
    )
    args = ap.parse_args(argv)
    if args.profile:
        rows = profile(args.config)
        total = rows[0][1]
        print(f"analytic tracer, {args.config} config, C = 0.5 ppm, 1 thread, {machine_name()}")
        print(f"load average (1, 5, 15 min) {_load(os.getloadavg())}")
        for name, sec in rows:
            print(f"{name:45s} {sec * 1e3:7.1f} ms {sec / total * 100:4.0f} %")
        return 0
    load_before = os.getloadavg()
    started = datetime.datetime.now(datetime.UTC)
    result = run(args.repeats, args.threads, args.config)
    load_after = os.getloadavg()
    threads = args.threads or default_threads()
    result.update(
        machine=machine_name(),
        date_utc=started.strftime("%Y-%m-%d %H:%M"),
        load_average_before=load_before,
        load_average_after=load_after,
        threads=threads,
        repeats=args.repeats,
    )
    print(
        f"analytic tracer, {args.config} config, {threads} thread(s), median of {args.repeats}, "
        f"{result['date_utc']} UTC\n{result['machine']}\n"
        f"load average (1, 5, 15 min) before {_load(load_before)}, after {_load(load_after)}"
    )
    if result["note"]:
        print(result["note"])
    has_old = "old_median_s" in result["rows"][0]
    head = f"{'case':>19} {'particles':>9} {'Meval/s':>8} {'new s':>7} {'img/s':>6} {'20k imgs':>8}"
    if has_old:
        head += (
            f" {'old s':>7} {'20k imgs':>8} {'ratio':>6} {'med. ratio':>10} {'min ratio':>9}"
            f" {'CPU ratio':>9}"
            f" {'max diff':>9}"
        )
    print(head)
    for r in result["rows"]:
        line = (
            f"{r['case']:>19} {r['particles']:>9d} "
            f"{r['evaluations_per_s'] / 1e6:>8.1f} {r['new_median_s']:>7.3f} "
            f"{r['images_per_s']:>6.2f} {r['projected_h']:>7.2f}h"
        )
        if has_old:
            line += (
                f" {r['old_median_s']:>7.3f} {r['old_projected_h']:>7.2f}h "
                f"{r['ratio_of_medians']:>6.2f} {r['median_ratio']:>10.2f} {r['min_ratio']:>9.2f} "
                f"{r['cpu_ratio']:>9.2f} "
                f"{r['max_rel_difference']:>9.1e}"
            )
        print(line)
    if has_old:
        print(
            "ratio: old median / new median wall time (> 1: today's is faster); med. ratio: "
            "median over the repeats of old / new; min ratio: fastest old / fastest new (the "
            "least disturbed runs); CPU ratio: old / new median CPU time of the process and "
            "its worker processes (less sensitive to other programs on the machine); max "
            "diff: largest "
            "|new - old| pixel / largest pixel"
        )
    print(
        f"20k imgs: {PROJECTED_IMAGES:,} images at the median, one process; wall times under "
        "load are not the machine's speed"
    )
    if args.json:
        write_bytes(args.json, json.dumps(result, indent=2).encode(), what="--json")
    return 0


def _load(avg) -> str:
    return ", ".join(f"{v:.2f}" for v in avg)


if __name__ == "__main__":
    raise SystemExit(main())
