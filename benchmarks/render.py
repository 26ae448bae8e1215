"""The render path: rays per second against a bare Dr.Jit forward kernel (same run), seconds per
paper-scale image at C = 0.1, 0.5, 1 ppm with the default settings, bytes per sample per format,
peak memory and the projected wall time of ``lfsim render --count 20000``.

Run: ``.venv/bin/python -m benchmarks.render [--repeats N] [--rays N] [--quick]``.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from lfsim.sysinfo import machine_name

ROOT = Path(__file__).resolve().parents[1]


def bare_kernel_rays_per_s(n_rays: int, batch: int, repeats: int) -> float:
    """A forward kernel with nothing but the physics: hash RNG, disc sample, the ray transfer
    of one particle per 2^14 rays, uint64 scatter into a 3001^2 image (DESIGN.md §3's ~250 M/s)."""
    import drjit as dr
    import mitsuba as mi

    from lfsim.render import fmix32

    F, si, fm, p, px, n_l, n_p, R = 100.0, 200.0, 0.8, 0.1, 0.0055, 165, 3001, 12.5
    image = dr.zeros(mi.UInt64, n_p * n_p)

    def launch(start):
        j = dr.arange(mi.UInt32, batch) + dr.opaque(mi.UInt32, start)
        pid = j >> 14  # 2^14 rays per particle, consecutive blocks on different particles
        base = fmix32(pid) + j * mi.UInt32(0x9E3779B9 * 4 & 0xFFFFFFFF)
        u0 = mi.Float(fmix32(base) >> 8) * 2.0**-24
        u1 = mi.Float(fmix32(base + mi.UInt32(0x9E3779B9)) >> 8) * 2.0**-24
        d = mi.warp.square_to_uniform_disk_concentric(mi.Point2f(u0, u1)) * R
        x0 = mi.Float(pid % 141) * 0.1 - 7.0
        L = 200.0 + mi.Float(pid % 71) * 0.1 - 3.5
        flat = mi.UInt32(0)
        ok = mi.Bool(True)
        for a, u in ((d.x, x0), (d.y, x0 * 0.5)):
            t1 = (a - u) / L - a / F
            xm = a + si * t1
            k = dr.floor(xm / p + 0.5 * n_l)
            c = (k - 0.5 * (n_l - 1)) * p
            xs = xm + fm * (t1 - (xm - c) / fm)
            f = xs / px + 0.5 * n_p
            ok &= (k >= 0) & (k < n_l) & (f >= 0) & (f < n_p)
            flat = flat * n_p + mi.UInt32(f)
        dr.scatter_reduce(
            dr.ReduceOp.Add, image, mi.UInt64(1 << 24), flat, ok, mode=dr.ReduceMode.Direct
        )
        dr.eval(image)
        dr.sync_thread()  # LLVM launches are asynchronous: wait inside the timed region

    launch(0)  # compile
    dr.sync_thread()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for start in range(0, n_rays, batch):
            launch(start)
        times.append(time.perf_counter() - t0)
    return n_rays / statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rays", type=int, default=None, help="rays per particle (default: lfsim's)")
    ap.add_argument("--quick", action="store_true", help="C = 0.1 only, one repeat (smoke test)")
    args = ap.parse_args(argv)

    from lfsim import shards
    from lfsim.config import load_config, to_toml
    from lfsim.particles import generate_particles
    from lfsim.render import BATCH_RAYS, DEFAULT_RAYS, DEFAULT_SAMPLING, normalise, render_mitsuba
    from lfsim.scene import load_scene

    rays = args.rays or DEFAULT_RAYS
    repeats = 1 if args.quick else args.repeats
    cfg = load_config(ROOT / "configs" / "paper.toml")
    scene = load_scene(ROOT / "scenes" / "paper.xml")
    import mitsuba as mi

    print(f"render benchmark, paper config, {machine_name()}, Mitsuba variant {mi.variant()}")
    print(
        f"rays per particle {rays} (default sampling {DEFAULT_SAMPLING}), {BATCH_RAYS} rays per "
        f"launch, median of {repeats}"
    )

    concs = (0.1,) if args.quick else (0.1, 0.5, 1.0)
    rows = []
    sample_for_io = None
    for sampling in (DEFAULT_SAMPLING, "independent"):
        for c in concs:
            table = generate_particles(cfg, c, seed=99)
            render_mitsuba(scene, table[:50], rays, seed=1, sampling=sampling)  # compile
            times = []
            for r in range(repeats):
                res = render_mitsuba(scene, table, rays, seed=r, sampling=sampling)
                times.append(res.seconds)
            med = statistics.median(times)
            rows.append((sampling, c, table.shape[0], med, res.rays / med))
            if sampling == DEFAULT_SAMPLING:
                sample_for_io = (table, res.image)
    bare = bare_kernel_rays_per_s(
        rows[-1][2] * rays if args.quick else 1 << 27, BATCH_RAYS, repeats
    )

    print(
        f"{'sampling':>15} {'C (ppm)':>8} {'particles':>9} {'s/image':>8} {'M rays/s':>9} {'vs bare':>8}"
    )
    for sampling, c, n, med, rps in rows:
        print(f"{sampling:>15} {c:>8.1f} {n:>9d} {med:>8.2f} {rps / 1e6:>9.1f} {rps / bare:>7.0%}")
    print(f"bare Dr.Jit forward kernel (independent samples): {bare / 1e6:.1f} M rays/s")

    # bytes per sample, each format
    table, image = sample_for_io
    raw, scale = normalise(image)
    s = shards.Sample(
        id=0,
        raw=raw,
        particles=table.astype(np.float32),
        seed=1,
        concentration_ppm=concs[-1],
        renderer="mitsuba",
        rays_per_particle=rays,
        attrs={"raw_scale": scale},
    )
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, ext in (("hdf5", ".h5"), ("exr", ".exr")):
            path = Path(tmp) / f"one{ext}"
            t0 = time.perf_counter()
            shards.write_shard(path, [s], config_toml=to_toml(cfg), fmt=fmt)
            dt = time.perf_counter() - t0
            print(
                f"{fmt}: {path.stat().st_size / 1e6:.2f} MB per sample (C = {concs[-1]}), "
                f"written in {dt:.2f} s"
            )

    # projected wall time of the default dataset: concentrations cycle 0.1 ... 1.0, and the
    # render time is linear in the particle count (measured above)
    main_rows = [r[1:] for r in rows if r[0] == DEFAULT_SAMPLING]
    if len(main_rows) > 1:
        cs = np.array([r[0] for r in main_rows])
        ts = np.array([r[2] for r in main_rows])
        slope, icpt = np.polyfit(cs, ts, 1)
        mean_t = icpt + slope * np.mean(cfg.particles.concentration_ppm)
        print(
            f"projected lfsim render --count 20000 on this machine: {20000 * mean_t / 3600:.1f} h "
            f"({mean_t:.2f} s per image on average, writing excluded)"
        )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (RSS) of this process: {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
