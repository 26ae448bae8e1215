"""The on-the-fly data path against the model (issue 11): how many training samples per second
the exact analytic tracer + decoder + target make (``lftrain.data.synthetic.FieldStream``) with 0, 1
and 2 DataLoader workers and with the symmetries that reuse a render, beside the training step
rate of the same preset on the same machine, in the same run.

Run: ``.venv/bin/python -m benchmarks.data [--camera small] [--preset small] [--seconds 20]``.
Each rate is the number of samples delivered in a fixed wall time after a warm-up, so the
figures of one run compare with each other; these machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.data import DataLoader

from lfsim.camera.load import load_config
from lfsim.common.resources import config_path
from lfsim.common.sysinfo import machine_name
from lftrain.data.synthetic import FieldStream
from lftrain.data.targets import TargetSettings
from lftrain.lfdnn.loss import hybrid_loss
from lftrain.lfdnn.model import LFDNN, ModelSpec


def _rate(loader, seconds: float, warm: int = 2) -> float:
    import gc

    it = iter(loader)
    for _ in range(warm):
        next(it)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += len(next(it)["views"])
    rate = n / (time.perf_counter() - t0)
    del it  # shut the workers down here, not at interpreter exit
    gc.collect()
    return rate


def generation(cfg, workers: int, symmetries: int, batch: int, seconds: float) -> float:
    ds = FieldStream(cfg, 10**7, seed=1, symmetries=symmetries,
                     target=TargetSettings("gaussian", 0.75))  # fmt: skip
    loader = DataLoader(ds, batch_size=batch, num_workers=workers, shuffle=False,
                        multiprocessing_context="spawn" if workers else None)  # fmt: skip
    return _rate(loader, seconds)


def training(cfg, preset: str, batch: int, seconds: float) -> float:
    ds = FieldStream(cfg, batch, seed=1, target=TargetSettings("gaussian", 0.75), fixed=True)
    items = [ds[i] for i in range(batch)]
    x = torch.stack([it["views"] for it in items])
    y = torch.stack([it["target"] for it in items])
    c = torch.tensor([it["concentration_ppm"] for it in items])
    torch.manual_seed(0)
    m = LFDNN(x.shape[1], y.shape[1], ModelSpec.preset(preset))
    opt = torch.optim.Adam(m.parameters(), lr=1e-4)

    def step():
        opt.zero_grad()
        hybrid_loss(m(x), y, c, 2.0, 0.01).backward()
        opt.step()

    step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += batch
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.data", description=__doc__)
    ap.add_argument("--camera", default="small")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--workers", default="0,1,2", help="DataLoader worker counts to measure")
    ap.add_argument("--symmetries", default="1,4", help="symmetries to measure")
    a = ap.parse_args(argv)
    cfg = load_config(config_path(a.camera))
    print(f"machine: {machine_name()}; torch threads {torch.get_num_threads()}; camera {a.camera}, "
          f"preset {a.preset}, batch {a.batch}, {a.seconds:g} s per figure")  # fmt: skip
    train = training(cfg, a.preset, a.batch, a.seconds)
    print(f"training step alone (data in memory): {train:.1f} samples/s")
    print("| workers | symmetries | generated samples/s | / training rate |")
    print("|---:|---:|---:|---:|")
    for workers in (int(v) for v in a.workers.split(",")):
        for sym in (int(v) for v in a.symmetries.split(",")):
            g = generation(cfg, workers, sym, a.batch, a.seconds)
            print(f"| {workers} | {sym} | {g:.1f} | {g / train:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
