"""LF-DNN speed: training samples per second and peak memory at small and paper scale, and
inference seconds per paper-scale image in fp32 and in bf16 autocast + channels-last, with the Q
the faster path costs against fp32 (speed against error). Inputs are of the real shapes
(324 views on the lens grid, 71 depth slices) filled with a sparse random field; the Q
comparison uses the same input and weights for both precisions.

Run: ``.venv/bin/python -m benchmarks.train [--quick]``.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np
import torch

from lfsim.common.sysinfo import machine_name
from lftrain.lfdnn.loss import hybrid_loss, quality
from lftrain.lfdnn.model import LFDNN, ModelSpec, parameter_count

SCALES = {  # (views, lens grid, slices, preset)
    "small": (324, 25, 71, "small"),
    "paper": (324, 141, 71, "paper"),
}


def _input(views: int, n: int, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(batch, views, n, n, generator=g) > 0.97).float() * torch.rand(batch, views, n, n, generator=g)
    y = (torch.rand(batch, 71, n, n, generator=g) > 0.995).float()
    return x, y


def train_rate(scale: str, batch: int, steps: int) -> tuple[float, float]:
    views, n, slices, preset = SCALES[scale]
    torch.manual_seed(0)
    m = LFDNN(views, slices, ModelSpec.preset(preset))
    opt = torch.optim.Adam(m.parameters(), lr=1e-4)
    x, y = _input(views, n, batch)
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        opt.zero_grad()
        loss = hybrid_loss(m(x), y, 0.5)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    return batch / statistics.median(times), parameter_count(m)


@torch.no_grad()
def inference(repeats: int) -> dict:
    views, n, slices, preset = SCALES["paper"]
    torch.manual_seed(0)
    m = LFDNN(views, slices, ModelSpec.preset(preset)).eval()
    x, _ = _input(views, n, 1)
    out = {}
    ref = m(x)
    for name in ("fp32", "bf16+channels_last"):
        mm, xx = (m, x)
        if name != "fp32":
            mm = m.to(memory_format=torch.channels_last)
            xx = x.contiguous(memory_format=torch.channels_last)
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=name != "fp32"):
                y = mm(xx)
            times.append(time.perf_counter() - t0)
        out[name] = {"seconds": statistics.median(times[1:]), "q_vs_fp32": float(quality(y.float(), ref)[0])}
    return out


@torch.no_grad()
def trained_q(run: str, data: str, limit: int = 100) -> dict:
    """Q of a trained run on the test split, in fp32 and bf16 autocast (speed against error)."""
    from lftrain.data.dataset import ShardDataset
    from lftrain.lfdnn.checkpoint import load_checkpoint, model_from_checkpoint

    ck = load_checkpoint(f"{run}/best.pt")
    model = model_from_checkpoint(ck)
    rec, d = ck["run"], ck["run"].decoder  # decoded and split as the run was trained
    test = ShardDataset(data, split="test", split_seed=rec.split.seed, noise_mu=None, views=d.views,
                        orientation=d.orientation, interpolation=d.interpolation,
                        spread=rec.target.spread)  # fmt: skip
    out: dict = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        qs, ts = [], []
        for i in range(min(limit, len(test))):
            item = test[i]
            x = item["views"][None]
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                y = model(x)
            ts.append(time.perf_counter() - t0)
            qs.append(float(quality(y.float(), item["target"][None])[0]))
        out[name] = {"q_mean": float(np.mean(qs)), "seconds": statistics.median(ts), "n": len(qs)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small scale and one inference repeat only")
    ap.add_argument("--run", help="also: Q of this trained run on the test split of --data, fp32 vs bf16")
    ap.add_argument("--data", help="shards for --run")
    args = ap.parse_args(argv)
    print(f"LF-DNN benchmark, {machine_name()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    for scale, (batch, steps) in {"small": (32, 3), "paper": (2, 2)}.items():
        if args.quick and scale == "paper":
            continue
        rate, n_par = train_rate(scale, batch, steps)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"train {scale:>5}: {rate:7.2f} samples/s (batch {batch}, fp32), {n_par:,} parameters, "
              f"peak RSS so far {peak:.0f} MB")
    res = inference(1 if args.quick else 3)
    for name, r in res.items():
        print(f"inference paper-scale image, {name:>18}: {r['seconds']:.2f} s, Q against fp32 {r['q_vs_fp32']:.6f}")
    if args.run and args.data:
        for name, r in trained_q(args.run, args.data).items():
            print(f"trained run {args.run}, test split ({r['n']} samples), {name}: mean Q {r['q_mean']:.4f}, "
                  f"{r['seconds'] * 1e3:.1f} ms per sample")
    if torch.cuda.is_available():
        print("CUDA is available: GPU figures are not measured by this script yet")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
