"""The Mitsuba render path against the bare Dr.Jit forward kernel and against the kernel before
issue 15, in the same run; what locality buys; the projected wall time of
``lfsim render --count 20000`` for each renderer; bytes per sample per format.

Per repeat, at C = 0.1, 0.5 and 1 ppm on the paper camera with the default settings (2^14
low-discrepancy rays per particle), three things are timed one after the other, their order
turning every repeat: the bare kernel (the physics and nothing else: hash RNG, disc sample, the
ray transfer, a uint64 scatter into a 3001^2 image, as many rays as the image), the render path
before issue 15 (``lfsim/render.py`` at commit 3573a47, loaded from git history: today's
kernel in the issue's words) and today's :func:`lfsim.renderers.render.render_mitsuba`. A warm-up of each
first checks that old and new give the same bytes. Printed: median wall seconds per image,
M rays/s, the medians of the per-repeat ratios (new / bare: item 1's target >= 0.9; new / old:
item 2's target >= 1.5), and rays per CPU-second (process time, all threads: less disturbed by
other processes than wall time, not immune to them).

Then, at C = 0.5, the variants of the question "what does locality buy" (timed against the
default in the same repeats): the fast kernel with its ray order or its particle order
replaced by the identity, or one atomic add per ray instead of its packet-local pre-reduction
(``dr.ReduceMode.Direct`` for ``Local``; the same bytes each way), 2^22 and 2^26 rays per
launch; and on the bare kernel: the scatter target cut to 2 MB (an L2-sized tile), float32
instead of uint64 accumulation, and the fast kernel's ``Local`` scatter. The fixed cost of an
image (one particle) and the kernels compiled while timing close the kernel part.

The projection: seconds per image is linear in the particle count, so a line through the
three concentrations gives the mean over the config's concentrations (0.1 ... 1 ppm cycling),
times 20,000, for ``--renderer mitsuba`` (old and new) and ``--renderer analytic`` (timed
here by calling it), in wall hours on this machine and in CPU hours (per core). Writing the
shards is excluded. The CPU model and the load average before and after are printed: on a
shared machine the wall times are not the machine's speed, the ratios are.

Run: ``.venv/bin/python -m benchmarks.render [--repeats N] [--quick] [--json FILE]``.
``cuda_ad_mono`` is used when a CUDA device works (``lfsim.renderers.mitsuba_env``); without one, the
LLVM variant.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import statistics
import tempfile
import time
import types
from pathlib import Path

import numpy as np

from benchmarks.baseline import module_at
from lfsim.common.sysinfo import machine_name

ROOT = Path(__file__).resolve().parents[1]
#: the last commit with the render path as issue 15 measured it
BASELINE_COMMIT = "3573a47"
CONCENTRATIONS_PPM = (0.1, 0.5, 1.0)
#: the dataset size the projection is for (``lfsim render --count 20000``)
PROJECTED_IMAGES = 20_000


def load_baseline(commit: str = BASELINE_COMMIT) -> types.ModuleType | str:
    """``lfsim/render.py`` as of ``commit`` (:func:`benchmarks.baseline.module_at`), or a
    sentence saying why not."""
    return module_at(commit, "lfsim/render.py")


def bare_kernel(
    n_rays: int,
    batch: int,
    target_px: int = 3001 * 3001,
    dtype: str = "uint64",
    mode: str = "Direct",
):
    """A forward kernel with nothing but the physics: hash RNG, disc sample, the ray transfer
    of one particle per 2^14 rays, a scatter-add into a 3001^2 image (``target_px`` smaller: the
    flat index wrapped into it; ``dtype`` ``float32``: float accumulation; ``mode`` the
    ``dr.ReduceMode`` of the scatter, ``Direct`` as the issue measured it). Returns a function
    that traces ``n_rays`` rays and returns its wall seconds."""
    import drjit as dr
    import mitsuba as mi

    from lfsim.renderers.render import fmix32

    F, si, fm, p, px, n_l, n_p, R = 100.0, 200.0, 0.8, 0.1, 0.0055, 165, 3001, 12.5
    T = mi.UInt64 if dtype == "uint64" else mi.Float
    image = dr.zeros(T, target_px)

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
        if target_px != n_p * n_p:
            flat = flat % target_px
        dr.scatter_reduce(
            dr.ReduceOp.Add, image, T(1 << 24), flat, ok, mode=getattr(dr.ReduceMode, mode)
        )
        dr.eval(image)
        dr.sync_thread()  # LLVM launches are asynchronous: wait inside the timed region

    launch(0)  # compile
    dr.sync_thread()

    def run():
        t0 = time.perf_counter()
        for start in range(0, n_rays, batch):
            launch(start)
        return time.perf_counter() - t0

    return run


def _cpu() -> float:
    """CPU seconds of this process (all threads) and of its kept worker processes (the
    analytic tracer's bands, :func:`lfsim.renderers.forkpool.cpu_seconds`)."""
    from lfsim.renderers import forkpool

    return time.process_time() + forkpool.cpu_seconds()


def timed(fn):
    """(wall seconds, CPU seconds of this process and its workers) of ``fn()``."""
    w0, c0 = time.perf_counter(), _cpu()
    fn()
    return time.perf_counter() - w0, _cpu() - c0


def pixels_per_packet(scene, table: np.ndarray, rays: int) -> dict[str, float]:
    """Distinct pixels the 16 rays of a packet hit (mean over the packets of the first 64
    particles), with the rays in index order and in :func:`lfsim.renderers.render.ld_ray_order`."""
    import drjit as dr
    import mitsuba as mi

    from lfsim.renderers import render
    from lfsim.renderers.scene import sensor_of, set_particles

    table = table[:64]
    set_particles(scene, table)
    sensor, emitter = sensor_of(scene), scene.emitters()[0]
    spec = render.RaySpec(
        rays, "lowdiscrepancy", 0, 8, rays // 64, sensor.camera.pixels[0], None, 0.0
    )
    k0, k1 = mi.sample_tea_32(dr.arange(mi.UInt32, len(table)), mi.UInt32(5))
    out = {}
    for name, order in (
        ("index order", np.arange(rays)),
        ("ld_ray_order", render.ld_ray_order(rays)),
    ):
        lane = dr.arange(mi.UInt32, len(table) * rays)
        pid = lane // rays
        s = dr.gather(mi.UInt32, mi.UInt32(order.astype(np.uint32)), lane % rays)
        args = [dr.gather(mi.UInt32, k0, pid), render.fmix32(dr.gather(mi.UInt32, k1, pid))]
        args.append(render.fmix32(dr.gather(mi.UInt32, k1, pid) + mi.UInt32(render.WEYL_GOLDEN)))
        args += [
            dr.gather(mi.Float, getattr(emitter, a), pid) for a in ("x", "y", "z", "half_size")
        ]
        flat, ok = render.ray_target(sensor, spec, s, *args, sobol=render.sobol_2)
        flat = np.where(np.asarray(ok), np.asarray(flat).astype(np.int64), -1).reshape(-1, 16)
        srt = np.sort(flat, axis=1)
        distinct = 1 + (np.diff(srt, axis=1) != 0).sum(axis=1) - (srt[:, 0] < 0)
        out[name] = float(distinct.mean())
    return out


def med(xs):
    return statistics.median(xs) if xs else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (default 3)")
    ap.add_argument("--quick", action="store_true", help="C = 0.1 only, one repeat (smoke test)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    from lfsim.camera.config import to_toml
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.data import shards
    from lfsim.fields.particles import generate_particles
    from lfsim.renderers import render as new
    from lfsim.renderers.scene import load_scene

    load_before = os.getloadavg()
    repeats = 1 if args.quick else args.repeats
    concs = (0.1,) if args.quick else CONCENTRATIONS_PPM
    cfg = load_config(ROOT / "configs" / "paper.toml")
    cam = Camera.from_config(cfg)
    scene = load_scene(cfg)
    import drjit as dr
    import mitsuba as mi

    old = load_baseline()
    rays = new.DEFAULT_RAYS
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"render benchmark, paper camera, {machine_name()}, {when}")
    print(f"Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}, variant {mi.variant()}")
    if not mi.variant().startswith("cuda"):
        print("no CUDA device: cuda_ad_mono not run")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in load_before)}")
    print(
        f"{rays} rays per particle ({new.DEFAULT_SAMPLING}), {new.BATCH_RAYS} rays per launch, "
        f"median of {repeats}"
    )
    if isinstance(old, str):
        print(old + ": the old render path is not timed")
        old = None

    tables = {c: generate_particles(cfg, c, seed=99) for c in concs}
    bare_batch = 1 << 23  # the bare kernel's launch size since it was written
    bares = {c: bare_kernel(len(t) * rays, bare_batch) for c, t in tables.items()}

    def r_new(table, **kw):
        return new.render_mitsuba(scene, table, rays, seed=5, **kw)

    def r_old(table):
        return old.render_mitsuba(scene, table, rays, seed=5)

    # warm-up (compiles) and the check that the old and new paths give the same bytes
    for c, t in tables.items():
        a = r_new(t)
        if old is not None:
            b = r_old(t)
            same = a.image.tobytes() == b.image.tobytes()
            print(f"C = {c}: new and old images {'identical' if same else 'DIFFER'}")
    one = tables[concs[0]][:1]
    r_new(one)

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    t = {}  # (what, c) -> list of (wall, cpu)
    for rep in range(repeats):
        for c, table in tables.items():
            runs = [("bare", bares[c]), ("new", lambda tb=table: r_new(tb))]
            if old is not None:
                runs.append(("old", lambda tb=table: r_old(tb)))
            k = rep % len(runs)
            for what, fn in runs[k:] + runs[:k]:
                t.setdefault((what, c), []).append(timed(fn))
    compiled = sum(1 for k in dr.kernel_history() if not k.get("cache_hit", True))

    print()
    print(
        f"{'C (ppm)':>7} {'particles':>9} {'path':>5} {'s/image':>8} {'M rays/s':>9} "
        f"{'M rays/CPU-s':>12} {'new/bare':>8} {'new/old':>8}"
    )
    summary = {"rows": [], "load_before": load_before}
    for c, table in tables.items():
        n_rays = len(table) * rays
        ratio = {}
        for ref in ("bare", "old"):
            if (ref, c) in t:
                ratio[ref] = med(
                    [r[0] / w[0] for w, r in zip(t[("new", c)], t[(ref, c)], strict=True)]
                )
        for what in ("bare", "old", "new"):
            if (what, c) not in t:
                continue
            wall = med([x[0] for x in t[(what, c)]])
            cpu = med([x[1] for x in t[(what, c)]])
            extra = ""
            if what == "new":
                extra = f" {ratio.get('bare', float('nan')):>8.2f} {ratio.get('old', float('nan')):>8.2f}"
            print(
                f"{c:>7.1f} {len(table):>9d} {what:>5} {wall:>8.2f} {n_rays / wall / 1e6:>9.1f} "
                f"{n_rays / cpu / 1e6:>12.1f}{extra}"
            )
            summary["rows"].append(
                {"c_ppm": c, "path": what, "s_per_image": wall, "cpu_s_per_image": cpu,
                 "rays": n_rays, **({f"new_over_{k}": v for k, v in ratio.items()}
                                    if what == "new" else {})}
            )  # fmt: skip
    print("(new/bare, new/old: medians of the per-repeat ratios of rays/s, same run)")
    print(f"kernels compiled while timing (all paths): {compiled}")

    # fixed cost per image: one particle
    fixed = {}
    for what, fn in (("new", lambda: r_new(one)), ("old", lambda: old and r_old(one))):
        if what == "old" and old is None:
            continue
        fixed[what] = med([timed(fn)[0] for _ in range(max(3, repeats))])
    # kernels compiled for particle counts not seen yet (each concentration has its own count)
    fresh = {}
    for what, fn in (("new", r_new), ("old", r_old if old is not None else None)):
        if fn is None:
            continue
        dr.kernel_history()
        w0 = time.perf_counter()
        # counts neither path has rendered (nor, likely, Dr.Jit's disk cache has seen)
        base_count = 1000 + 2 * (os.getpid() % 400) + (what == "old")
        for k in (0, 1000, 2000):
            fn(tables[concs[0]][: base_count + k // 4])
        hist = dr.kernel_history()
        fresh[what] = (
            sum(1 for h in hist if not h.get("cache_hit", True)),
            sum(h.get("backend_time", 0.0) for h in hist) / 1e3,
            time.perf_counter() - w0,
        )
    print(
        "3 images of new particle counts: "
        + ", ".join(
            f"{k} compiled {v[0]} kernels ({v[1] * 1e3:.0f} ms of LLVM)" for k, v in fresh.items()
        )
    )
    print(
        "fixed cost of an image (one particle: zeroed accumulator, conversion, sum): "
        + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in fixed.items())
    )
    if "old" in fixed:
        # the kernels alone: each path's median image less its own one-particle image
        alone = {
            c: (med([x[0] for x in t[("old", c)]]) - fixed["old"])
            / (med([x[0] for x in t[("new", c)]]) - fixed["new"])
            for c in concs
        }
        summary["kernel_alone_new_over_old"] = alone
        print(
            "the kernels alone (median image less the one-particle image), new / old: "
            + ", ".join(f"{v:.2f} at C = {c}" for c, v in alone.items())
        )

    # what locality buys (C = 0.5, or the only one): the fast kernel with one of its orders
    # replaced by the identity (the same bytes), launch sizes, and the bare kernel's target
    c_loc = 0.5 if 0.5 in tables else concs[0]
    table = tables[c_loc]

    def without(name, ident):
        def run():
            real = getattr(new, name)
            setattr(new, name, ident)
            try:
                return r_new(table)
            finally:
                setattr(new, name, real)

        return run

    no_ray_order = without("ld_ray_order", lambda m: np.arange(m, dtype=np.uint32))
    direct = without("SCATTER_MODE_NAME", "Direct")
    no_particle_order = without("particle_z_order", lambda tb: np.arange(len(tb), dtype=np.uint32))
    n_loc = len(table) * rays
    variants = {
        "fast kernel (default)": lambda: r_new(table),
        "  rays in index order (no ld_ray_order)": no_ray_order,
        "  particles in table order (no Z order)": no_particle_order,
        "  one atomic per ray (Direct, not Local)": direct,
        "  2^22 rays per launch": lambda: r_new(table, batch_rays=1 << 22),
        "  2^26 rays per launch": lambda: r_new(table, batch_rays=1 << 26),
        "bare kernel, 72 MB uint64 target": bare_kernel(n_loc, bare_batch),
        "  2 MB target (an L2-sized tile)": bare_kernel(n_loc, bare_batch, target_px=1 << 18),
        "  float32 accumulation": bare_kernel(n_loc, bare_batch, dtype="float32"),
        "  Local scatter (as the fast kernel's)": bare_kernel(n_loc, bare_batch, mode="Local"),
    }
    for check in (no_ray_order, no_particle_order, direct):  # warm-up, and the same bytes
        if check().image.tobytes() != r_new(table).image.tobytes():
            print("WARNING: an order changed the image's bytes")
    loc = {k: [] for k in variants}
    for rep in range(repeats):
        keys = list(variants)
        keys = keys[rep % len(keys) :] + keys[: rep % len(keys)]
        for k in keys:
            loc[k].append(timed(variants[k]))
    ppp = pixels_per_packet(scene, table, rays)
    print()
    print(f"what locality buys, C = {c_loc} ({len(table)} particles), median of {repeats}:")
    print(
        "  distinct pixels hit by a packet of 16 rays: "
        + ", ".join(f"{v:.1f} in {k}" for k, v in ppp.items())
    )
    summary["pixels_per_packet"] = ppp
    bare_name = "bare kernel, 72 MB uint64 target"
    base = {"fast": loc["fast kernel (default)"], "bare": loc[bare_name]}
    print(f"  {'':<40} {'M rays/s':>8} {'M rays/CPU-s':>12}  speed against its default: wall, CPU")
    for k, ts in loc.items():
        ref = base["bare" if list(variants).index(k) >= list(variants).index(bare_name) else "fast"]
        wall = med([r[0] / x[0] for x, r in zip(ts, ref, strict=True)])
        cpu = med([r[1] for r in ref]) / med([x[1] for x in ts])
        print(
            f"  {k:<40} {n_loc / med([x[0] for x in ts]) / 1e6:>8.1f} "
            f"{n_loc / med([x[1] for x in ts]) / 1e6:>12.1f}  x{wall:.2f}, x{cpu:.2f}"
        )
    summary["locality_rays_per_cpu_s"] = {k: n_loc / med([x[1] for x in v]) for k, v in loc.items()}

    # analytic renderer, timed by calling it (what --renderer analytic runs)
    an = {}
    for c, table in tables.items():
        new.render_analytic(cam, table[:10])
        an[c] = [timed(lambda tb=table: new.render_analytic(cam, tb)) for _ in range(repeats)]

    # projection
    print()
    mean_c = float(np.mean(cfg.particles.concentration_ppm))
    proj = {}
    for name, series in (
        ("mitsuba (new)", {c: t[("new", c)] for c in concs}),
        ("mitsuba (old)", {c: t[("old", c)] for c in concs} if old is not None else None),
        ("analytic", an),
    ):
        if series is None:
            continue
        cs = np.array(concs)
        out = []
        for col in (0, 1):
            ys = np.array([med([x[col] for x in series[c]]) for c in concs])
            if len(cs) > 1:
                slope, icpt = np.polyfit(cs, ys, 1)
                out.append(icpt + slope * mean_c)
            else:
                out.append(float(ys[0]))
        proj[name] = out
        print(
            f"projected lfsim render --count {PROJECTED_IMAGES} --renderer {name}: "
            f"{PROJECTED_IMAGES * out[0] / 3600:.1f} h on this machine (wall), "
            f"{PROJECTED_IMAGES * out[1] / 3600:.1f} CPU-core hours "
            f"({out[0]:.2f} s, {out[1]:.2f} CPU-s per image at the mean C = {mean_c:.2f}"
            f"{'' if len(cs) > 1 else ', C = 0.1 only'}; writing excluded)"
        )
    summary["projection_s_per_image"] = proj

    # bytes per sample, each format
    c_io = concs[-1]
    res = r_new(tables[c_io])
    raw, scale = new.normalise(res.image)
    s = shards.Sample(
        id=0,
        raw=raw,
        particles=tables[c_io].astype(np.float32),
        seed=1,
        concentration_ppm=c_io,
        renderer="mitsuba",
        rays_per_particle=rays,
        attrs={"raw_scale": scale},
    )
    print()
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, ext in (("hdf5", ".h5"), ("exr", ".exr")):
            path = Path(tmp) / f"one{ext}"
            w, _ = timed(
                lambda p=path, f=fmt: shards.write_shard(p, [s], config_toml=to_toml(cfg), fmt=f)
            )
            print(
                f"{fmt}: {path.stat().st_size / 1e6:.2f} MB per sample (C = {c_io}), written in {w:.2f} s"
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (RSS) of this process: {peak:.0f} MB")
    load_after = os.getloadavg()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in load_after)}")
    summary["load_after"] = load_after
    if args.json:
        from lfsim.common.io import write_bytes

        write_bytes(args.json, json.dumps(summary, indent=1).encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
