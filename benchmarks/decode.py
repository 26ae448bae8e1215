"""lftrain's data path: decoder speed and error, calibration error, dataset throughput.

Prints (medians after a warm-up, pinned seeds):

1. decode time per 3001^2 image (paper camera, 324 views x 141 x 141): numpy path (all views,
   aperture views, nearest), torch path on the CPU (and on CUDA when present, synchronised),
   and the one-off cost of building a decoder; then (1b) a rotated MLA's 2-D gather beside the
   aligned separable path, interleaved, on the paper and the small camera, with the load average;
2. the interpolation's error: decoded exact raw images (``lfsim.renderers.analytic``, ideal points) against
   the exact sub-aperture values (``lftrain.methods.reference``), bilinear and nearest, by depth;
3. calibration from the paper camera's white image: centre, pitch and diameter errors;
4. dataset samples/s (``lftrain.data.dataset.ShardDataset`` through a DataLoader, noise augmentation
   on) with 0, 1 and 2 workers at small and paper scale, on shards rendered here with
   ``--renderer analytic``, against the training-step rate of the LF-DNN (``lftrain.lfdnn.model``)
   measured on this CPU.

Run: ``.venv/bin/python -m benchmarks.decode [--quick] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.calibrate import off_nominal
from lfsim.camera.grids import sensor_shape
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.common.sysinfo import machine_name
from lfsim.renderers.analytic import render_image
from lftrain.data.decode import SubimageGrid, decoder_for, volume_crop

ROOT = Path(__file__).resolve().parents[1]


def _median_time(fn, repeats: int, sync=None) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# ---- 1. decode speed ------------------------------------------------------------------------


def decode_speed(repeats: int) -> list[dict]:
    import torch

    cfg = load_config(ROOT / "configs" / "paper.toml")
    cam = Camera.from_config(cfg)
    grid = SubimageGrid.from_camera(cam)
    crop = volume_crop(cfg)
    raw = np.random.default_rng(0).random((3001, 3001), dtype=np.float32)
    rows = []
    t0 = time.perf_counter()
    decoder_for.cache_clear()
    dec = decoder_for(grid, crop)
    rows.append(
        {"what": "build the decoder (taps, weights)", "ms": 1e3 * (time.perf_counter() - t0)}
    )
    for label, kw in (
        ("numpy, 324 views, bilinear", {}),
        ("numpy, 256 aperture views, bilinear", {"views": "aperture"}),
        ("numpy, 324 views, nearest", {"interpolation": "nearest"}),
    ):
        d = decoder_for(grid, crop, **kw)
        rows.append({"what": label, "ms": 1e3 * _median_time(lambda d=d: d(raw), repeats)})
    t = torch.from_numpy(raw)
    rows.append(
        {
            "what": f"torch CPU ({torch.get_num_threads()} threads), 324 views",
            "ms": 1e3 * _median_time(lambda: dec.torch(t), repeats),
        }
    )
    if torch.cuda.is_available():
        tc = t.cuda()
        ms = 1e3 * _median_time(lambda: dec.torch(tc), repeats, torch.cuda.synchronize)
        rows.append({"what": f"torch {torch.cuda.get_device_name()}, 324 views", "ms": ms})
        tb = tc.expand(16, -1, -1).contiguous()
        ms = 1e3 * _median_time(lambda: dec.torch(tb), repeats, torch.cuda.synchronize) / 16
        rows.append({"what": "torch CUDA, batch of 16, per image", "ms": ms})
    return rows


def misaligned_decode_speed(repeats: int) -> list[dict]:
    """A rotated MLA's 2-D gather against the aligned separable path, interleaved in one
    process (so the ratio holds under the machine's load): paper camera (3001^2, 324 views x
    141 x 141) and small camera (601^2, 324 x 25 x 25), numpy and torch CPU, and the one-off
    cost of building each decoder."""
    import torch

    rows = []
    for name in ("paper", "small"):
        cfg = load_config(ROOT / "configs" / f"{name}.toml")
        grid = SubimageGrid.from_camera(Camera.from_config(cfg))
        rotated = dataclasses.replace(grid, rotation_deg=0.5)
        crop = volume_crop(cfg)
        built = {}
        for label, g in (("aligned", grid), ("rotated", rotated)):
            t0 = time.perf_counter()
            built[label] = decoder_for.__wrapped__(g, crop)  # not the cache: built here
            built[label + "_build_ms"] = 1e3 * (time.perf_counter() - t0)
        raw = np.random.default_rng(0).random(sensor_shape(grid.pixels), dtype=np.float32)
        t = torch.from_numpy(raw)
        for path, call in (
            ("numpy", lambda d, raw=raw: d(raw)),
            ("torch CPU", lambda d, t=t: d.torch(t)),
        ):
            times = {"aligned": [], "rotated": []}
            for d in (built["aligned"], built["rotated"]):
                call(d)  # warm-up
            for _ in range(repeats):  # interleaved
                for label in ("aligned", "rotated"):
                    t0 = time.perf_counter()
                    call(built[label])
                    times[label].append(time.perf_counter() - t0)
            a, r = (statistics.median(times[k]) for k in ("aligned", "rotated"))
            rows.append(
                {
                    "camera": name,
                    "path": path,
                    "aligned_ms": 1e3 * a,
                    "rotated_ms": 1e3 * r,
                    "ratio": r / a,
                    "aligned_build_ms": built["aligned_build_ms"],
                    "rotated_build_ms": built["rotated_build_ms"],
                }
            )
    return rows


# ---- 2. interpolation error -----------------------------------------------------------------


def interpolation_error(particles: int) -> list[dict]:
    from lftrain.methods.reference import exact_views

    cfg = load_config(ROOT / "configs" / "small.toml")
    cam = Camera.from_config(cfg)
    grid = SubimageGrid.from_camera(cam)
    sx, sy, _ = cfg.volume.size_mm
    rng = np.random.default_rng(2024)
    rows = []
    for depth in (0.0, 1.0, 2.0, 3.55, "uniform"):
        n = particles
        if depth == "uniform":
            z = rng.uniform(-3.55, 3.55, n)
        else:
            z = np.full(n, depth) * rng.choice([-1.0, 1.0], n)
        pts = np.column_stack(
            [
                rng.uniform(-sx / 2, sx / 2, n),
                rng.uniform(-sy / 2, sy / 2, n),
                z,
                np.zeros(n),
                np.ones(n),
            ]
        )
        img, _ = render_image(cam, pts)
        img = img.astype(np.float32)
        row = {"depth_mm": depth if depth == "uniform" else f"+-{depth}", "particles": n}
        for interp in ("bilinear", "nearest"):
            dec = decoder_for(grid, volume_crop(cfg), interpolation=interp)
            got = dec(img).astype(np.float64)
            want = exact_views(cam, pts, dec)
            inside = np.hypot(dec.uv[:, 0], dec.uv[:, 1]) <= grid.radius_px - 1.5
            for name, sel in (("all", slice(None)), ("inner", inside)):
                e = got[sel] - want[sel]
                row[f"{interp}_{name}_rel_l1"] = float(np.abs(e).sum() / want[sel].sum())
                row[f"{interp}_{name}_rel_l2"] = float(
                    np.sqrt((e**2).sum() / (want[sel] ** 2).sum())
                )
        rows.append(row)
    return rows


# ---- 3. calibration -------------------------------------------------------------------------


def calibration_error() -> dict:
    from lfsim.tools.white import white_image
    from lftrain.data.calibrate import calibrate_white

    cfg = load_config(ROOT / "configs" / "paper.toml")
    cam = Camera.from_config(cfg)
    t0 = time.perf_counter()
    white, _ = white_image(cam)
    t_white = time.perf_counter() - t0
    truth = SubimageGrid.from_camera(cam)
    nominal = off_nominal(truth)
    t0 = time.perf_counter()
    cal = calibrate_white(white, nominal)
    t_cal = time.perf_counter() - t0
    (x0, nx), (y0, ny) = volume_crop(cfg)
    g = cal.grid
    # per lens, both axes (2-D centres: a calibration may give a rotated grid)
    err = np.abs(g.lens_centres_px() - truth.lens_centres_px()).max(axis=-1)
    return {
        "white_image_s": t_white,
        "calibrate_s": t_cal,
        "max_centre_error_px": float(err.max()),
        "max_centre_error_in_crop_px": float(err[y0 : y0 + ny, x0 : x0 + nx].max()),
        "pitch_error_px": float(max(abs(g.pitch_px[a] - truth.pitch_px[a]) for a in (0, 1))),
        "diameter_error_px": float(g.diameter_px - truth.diameter_px),
        "per_lens_residual_rms_px": cal.residual_rms_px,
        "lenses_used": cal.lenses_used,
    }


# ---- 4. dataset throughput ------------------------------------------------------------------


def _render(cfg_name: str, count: int, out: Path) -> Path:
    from lfsim.data.dataset import RunSettings, render_dataset

    cfg = load_config(ROOT / "configs" / f"{cfg_name}.toml")
    run = RunSettings(
        count=count, renderer="analytic", rays_per_particle=0, samples_per_shard=max(1, count // 2)
    )
    render_dataset(cfg, run, out, progress=False)
    return out


class _EpochBatches:
    """Batches of (epoch, index) pairs, in order; the epoch is set in the main process, so
    persistent workers need no state (``ShardDataset`` accepts (epoch, index))."""

    def __init__(self, n: int, batch: int):
        self.n, self.batch, self.epoch = n, batch, 0

    def __iter__(self):
        for i in range(0, self.n, self.batch):
            yield [(self.epoch, j) for j in range(i, min(self.n, i + self.batch))]

    def __len__(self) -> int:
        return -(-self.n // self.batch)


def _loader_rate(ds, workers: int, batch: int, epochs: int) -> dict:
    import torch

    from lftrain.data.dataset import collate

    sampler = _EpochBatches(len(ds), batch)
    dl = torch.utils.data.DataLoader(
        ds,
        batch_sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        persistent_workers=workers > 0,
    )
    rates = []
    for e in range(epochs):
        sampler.epoch = e
        t0 = time.perf_counter()
        n = 0
        for b in dl:
            n += len(b["id"])
        rates.append(n / (time.perf_counter() - t0))
    # the first epoch pays for starting the workers
    return {
        "workers": workers,
        "samples_per_s": statistics.median(rates[1:]),
        "first_epoch": rates[0],
    }


def train_step_rate(views: int, slices: int, hw: int, preset: str, batch: int) -> float:
    """Training samples per second of the LF-DNN on this CPU (Adam step, fp32)."""
    import torch

    from lftrain.lfdnn.model import LFDNN, ModelSpec

    torch.manual_seed(0)
    m = LFDNN(views, slices, ModelSpec.preset(preset))
    opt = torch.optim.Adam(m.parameters(), 1e-4)
    x, y = torch.rand(batch, views, hw, hw), torch.rand(batch, slices, hw, hw)

    def step():
        opt.zero_grad()
        (m(x) - y).abs().mean().backward()
        opt.step()

    return batch / _median_time(step, 2)


def dataset_rates(quick: bool) -> list[dict]:
    from lftrain.data.dataset import ShardDataset

    rows = []
    with tempfile.TemporaryDirectory(prefix="lftrain-bench-") as tmp:
        for scale, count, batch in (
            ("small", 32 if quick else 96, 4),
            ("paper", 8 if quick else 16, 2),
        ):
            t0 = time.perf_counter()
            data = _render(scale, count, Path(tmp) / scale)
            t_render = time.perf_counter() - t0
            ds = ShardDataset(data)
            for w in (0, 1, 2):
                r = _loader_rate(ds, w, batch, 3 if quick else 4)
                rows.append(
                    {"scale": scale, "samples": count, "batch": batch, "render_s": t_render, **r}
                )
    return rows


# ---- report ---------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--repeats", type=int, default=9, help="timed repeats of each decode (default 9)"
    )
    ap.add_argument("--quick", action="store_true", help="fewer samples and particles")
    ap.add_argument("--json", metavar="FILE", help="also write every figure as JSON")
    args = ap.parse_args(argv)
    report: dict = {"machine": machine_name()}
    print(f"lftrain data path, {report['machine']}")

    report["decode"] = decode_speed(args.repeats)
    print(f"\n1. decode, paper camera (3001^2 -> views x 141 x 141), median of {args.repeats}")
    for r in report["decode"]:
        print(f"   {r['what']:<44} {r['ms']:8.1f} ms")
    load0 = os.getloadavg()
    report["decode_misaligned"] = misaligned_decode_speed(args.repeats)
    load1 = os.getloadavg()
    report["decode_misaligned_load"] = [load0, load1]
    print(
        f"\n1b. decode of a rotated MLA (0.5 deg: 2-D gather) beside the aligned grid (separable), "
        f"interleaved, median of {args.repeats}; load average {load0[0]:.2f} -> {load1[0]:.2f} "
        f"on {os.cpu_count()} CPUs"
    )
    for r in report["decode_misaligned"]:
        print(
            f"   {r['camera']:<6} {r['path']:<10} aligned {r['aligned_ms']:8.1f} ms   rotated "
            f"{r['rotated_ms']:8.1f} ms   ratio {r['ratio']:4.2f}   (build {r['aligned_build_ms']:.1f} "
            f"/ {r['rotated_build_ms']:.0f} ms)"
        )

    report["interpolation"] = interpolation_error(60 if args.quick else 300)
    print("\n2. interpolation error vs exact sub-aperture values (small camera, ideal points)")
    print("   relative L1 (L2) of the decoded views; inner: views >= 1.5 px inside the disc")
    print(
        f"   {'depth (mm)':>10} {'bilinear all':>18} {'bilinear inner':>18} {'nearest all':>18} {'nearest inner':>18}"
    )
    for r in report["interpolation"]:
        cells = []
        for key in ("bilinear_all", "bilinear_inner", "nearest_all", "nearest_inner"):
            cells.append(f"{100 * r[key + '_rel_l1']:6.2f} % ({100 * r[key + '_rel_l2']:5.2f} %)")
        print(f"   {r['depth_mm']:>10} " + " ".join(f"{c:>18}" for c in cells))

    report["calibration"] = calibration_error()
    c = report["calibration"]
    print("\n3. calibration, paper camera white image (nominal grid off by 2 % pitch, 4 px offset)")
    print(
        f"   max centre error {c['max_centre_error_px']:.2e} px (crop {c['max_centre_error_in_crop_px']:.2e} px), "
        f"pitch {c['pitch_error_px']:.2e} px, diameter {c['diameter_error_px']:+.2e} px, "
        f"per-lens rms {c['per_lens_residual_rms_px']:.3f} px; white image {c['white_image_s']:.1f} s, "
        f"calibration {c['calibrate_s']:.1f} s"
    )

    report["dataset"] = dataset_rates(args.quick)
    print(
        "\n4. ShardDataset -> DataLoader (noise on, HDF5 shards, persistent workers), samples/s "
        "after the first epoch (first epoch, with the workers' start)"
    )
    for r in report["dataset"]:
        print(
            f"   {r['scale']:<6} batch {r['batch']}  {r['workers']} workers  {r['samples_per_s']:7.2f} "
            f"({r['first_epoch']:.2f})"
        )
    steps = {
        "small (small preset, 25^2, batch 8)": train_step_rate(324, 71, 25, "small", 8),
        "small (paper preset, 25^2, batch 8)": train_step_rate(324, 71, 25, "paper", 8),
        "paper (paper preset, 47^2 x 9 = 141^2, batch 1)": train_step_rate(324, 71, 47, "paper", 1)
        / 9,
    }
    report["train_samples_per_s"] = steps
    print("   training on this CPU (LF-DNN fwd + bwd + Adam, fp32), samples/s:")
    for k, v in steps.items():
        print(f"     {k:<50} {v:8.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
