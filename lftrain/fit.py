"""Training the LF-DNN (paper §3.4): Adam at 1e-4, cosine annealing, batch 32, hybrid loss,
validation every epoch, best and last checkpoints, exact resume.

Checkpoints (:mod:`lftrain.checkpoint`) hold the model, optimiser, scheduler, step, RNG states
and the run record (:class:`lftrain.run.RunRecord`: camera, decoder, target model, split,
network, these settings), which the training dataset fills (``train_ds.run_record``), so a run
describes itself. DDP helpers: :mod:`lftrain.distributed`; the curve: :mod:`lftrain.plots`.

Determinism. The order of training samples in epoch e comes from ``torch.Generator`` seeded with
(seed, e) and the augmentation noise from (seed, epoch, sample) in the dataset, so an epoch does
not depend on what ran before it; a resumed run restarts at the epoch after its last checkpoint
and, on the CPU, ends with the same weights as an uninterrupted run (tested).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from lftrain.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from lftrain.distributed import close_dist, init_dist, rank_batches
from lftrain.loss import hybrid_loss, quality
from lftrain.model import LFDNN, model_size_mb, parameter_count
from lftrain.plots import save_training_curve
from lftrain.settings import FitConfig


class FitError(Exception):
    """Bad training input; the message names the file or option."""


# --------------------------------------------------------------------------------------------
# training


def _autocast(device: torch.device, amp: str):
    if amp == "off" or (amp == "auto" and device.type != "cuda"):
        return torch.autocast(device.type, enabled=False)
    dtype = torch.bfloat16
    if device.type == "cuda" and amp == "auto" and not torch.cuda.is_bf16_supported():
        dtype = torch.float16
    return torch.autocast(device.type, dtype=dtype)


def _collate(items: list) -> dict | None:
    """Stack items, leaving out the ones a dataset skipped (None: a corrupt sample)."""
    kept = [it for it in items if it is not None]
    if not kept:
        return None
    return {
        "views": torch.stack([torch.as_tensor(it["views"]) for it in kept]),
        "target": torch.stack([torch.as_tensor(it["target"]) for it in kept]),
        "concentration_ppm": torch.tensor([float(it["concentration_ppm"]) for it in kept]),
    }


def _to(batch: dict, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = batch["views"].to(device)
    if device.type == "cuda":
        x = x.contiguous(memory_format=torch.channels_last)
    return x, batch["target"].to(device), batch["concentration_ppm"].to(device)


def _loader(ds, index_batches: list[list], workers: int):
    """Batches in the given order; items are fetched by (epoch, index) so that a worker's copy
    of the dataset needs no state."""
    return torch.utils.data.DataLoader(
        ds,
        batch_sampler=index_batches,
        collate_fn=_collate,
        num_workers=workers,
        multiprocessing_context="spawn" if workers else None,
    )


def loss_of(cfg: FitConfig):
    """The hybrid loss with the run's settings (alpha, the loss weight rule)."""

    def loss(out: torch.Tensor, y: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return hybrid_loss(out, y, c, cfg.alpha, cfg.nonzero_threshold, cfg.nonzero_weight)

    return loss


@torch.no_grad()
def evaluate(
    model, ds, device, batch: int, amp: str = "off", workers: int = 0, loss_fn=hybrid_loss
) -> dict[str, float]:
    """Mean loss (default: the paper's hybrid loss) and Q over a dataset (no augmentation: the
    dataset decides)."""
    model.eval()
    losses, qs = [], []
    batches = [
        [(0, i) for i in range(j, min(len(ds), j + batch))] for j in range(0, len(ds), batch)
    ]
    for b in _loader(ds, batches, workers):
        if b is None:
            continue
        x, y, c = _to(b, device)
        with _autocast(device, amp):
            out = model(x)
        losses.append(float(loss_fn(out, y, c)) * len(c))
        qs.extend(quality(out, y).tolist())
    n = max(1, len(qs))
    return {"loss": sum(losses) / n, "q": float(np.mean(qs)) if qs else float("nan")}


@dataclass
class FitResult:
    epochs: int
    best_val: float
    history: list[dict] = field(default_factory=list)


def fit(
    cfg: FitConfig,
    train_ds,
    val_ds,
    out: str | Path,
    *,
    resume: bool = False,
    device: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
    stop_after: int | None = None,
) -> FitResult:
    """Train on ``train_ds`` (indexed by (epoch, i); items: dict with ``views`` (V, H, W),
    ``target`` (K, fH, fW), ``concentration_ppm``; None for a skipped sample),
    validate on ``val_ds`` every epoch, write ``out/{last,best}.pt``, ``log.csv``, ``curve.png``.
    ``train_ds.run_record(cfg, model_config)`` gives the run record
    (:meth:`lftrain.dataset.ShardDataset.run_record`) written into every checkpoint.
    ``stop_after``: stop after that many epochs of this call (an interruption, for tests)."""
    out = Path(out)
    dist = init_dist()
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if dev.type == "cuda" and dist.world > 1:
        dev = torch.device("cuda", dist.local_rank)
    torch.manual_seed(cfg.seed)
    first = next((it for i in range(len(train_ds)) if (it := train_ds[(0, i)]) is not None), None)
    if first is None:
        raise FitError("the training split has no readable sample")
    views, rows, cols = tuple(first["views"].shape)
    slices, vrows, vcols = tuple(first["target"].shape)
    if vrows % rows or vcols % cols or vrows // rows != vcols // cols:
        raise FitError(
            f"voxel grid {vrows}x{vcols} is not a whole multiple of the lens grid {rows}x{cols}"
        )
    model = LFDNN(views, slices, cfg.spec(), upsample=vrows // rows).to(dev)
    if not callable(getattr(train_ds, "run_record", None)):
        raise FitError("the training dataset gives no run record (a run_record(cfg, model) method)")
    record = train_ds.run_record(cfg, model.config())
    if dev.type == "cuda":
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs, eta_min=cfg.lr_min)
    start_epoch, step, best_val = 0, 0, math.inf
    history: list[dict] = []
    if resume:
        path = out / "last.pt"
        ck = load_checkpoint(path, dev)
        if ck["run"].model.config() != model.config():
            raise FitError(
                f"{path}: the checkpoint's model {ck['run'].model.config()} differs from "
                f"{model.config()}"
            )
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start_epoch, step, best_val = int(ck["epoch"]), int(ck["step"]), float(ck["best_val"])
        history = list(ck.get("history", []))
        set_rng_state(ck["rng"])
        log(f"lftrain fit: resuming {path} after epoch {start_epoch}")
    elif (out / "last.pt").exists():
        raise FitError(
            f"--out {out}: holds a run already (last.pt); use --resume or another folder"
        )
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        n_par = parameter_count(model)
        log(
            f"lftrain fit: LF-DNN {model.config()}: {n_par:,} parameters, {model_size_mb(model):.1f} MB; "
            f"{len(train_ds)} training and {len(val_ds)} validation samples on {dev}"
        )
        (out / "fit.json").write_text(
            json.dumps(
                {
                    "run": record.to_dict(),
                    "parameters": n_par,
                    "samples": {"train": len(train_ds), "val": len(val_ds)},
                },
                indent=1,
            )
        )
    ddp_model = model
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp_model = DDP(model, device_ids=[dist.local_rank] if dev.type == "cuda" else None)

    micro = cfg.micro_batch or cfg.batch_size
    loss_fn = loss_of(cfg)
    n_train = (
        len(train_ds) if not cfg.max_train_samples else min(len(train_ds), cfg.max_train_samples)
    )
    bar = None
    if progress and dist.main:
        from tqdm import tqdm

        bar = tqdm(
            total=(cfg.epochs - start_epoch) * n_train,
            unit="sample",
            desc="fit",
            dynamic_ncols=True,
            file=sys.stderr,
        )
    last_epoch = cfg.epochs if stop_after is None else min(cfg.epochs, start_epoch + stop_after)
    for epoch in range(start_epoch, last_epoch):
        t0 = time.perf_counter()
        ddp_model.train()
        if hasattr(train_ds, "set_epoch"):
            train_ds.set_epoch(epoch)
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
        run_loss, seen = 0.0, 0
        # fresh data every epoch (lftrain.synthetic) needs no shuffling, and keeps its order
        shuffle = getattr(train_ds, "shuffle", True)
        batches = rank_batches(n_train, cfg.batch_size, gen, dist, shuffle)
        # micro-batches in order, each tagged with the size of its batch and whether it ends it
        parts, tags = [], []
        for batch in batches:
            for j in range(0, len(batch), micro):
                parts.append([(epoch, i) for i in batch[j : j + micro]])
                tags.append((len(batch), j + micro >= len(batch)))
        opt.zero_grad(set_to_none=True)
        for b, (size, last) in zip(_loader(train_ds, parts, cfg.workers), tags, strict=True):
            if b is not None:
                x, y, c = _to(b, dev)
                with _autocast(dev, cfg.amp):
                    out_ = ddp_model(x)
                loss = loss_fn(out_, y, c) * (len(c) / size)
                loss.backward()
                run_loss += float(loss.detach()) * size
                seen += len(c)
                if bar:
                    bar.update(len(c) * dist.world)
            if last:
                opt.step()
                opt.zero_grad(set_to_none=True)
                step += 1
        sched.step()
        val = (
            evaluate(model, val_ds, dev, micro, cfg.amp, loss_fn=loss_fn)
            if len(val_ds)
            else {"loss": float("nan"), "q": float("nan")}
        )
        row = {
            "epoch": epoch + 1,
            "step": step,
            "lr": opt.param_groups[0]["lr"],
            "train_loss": run_loss / max(1, seen),
            "val_loss": val["loss"],
            "val_q": val["q"],
            "seconds": time.perf_counter() - t0,
        }
        history.append(row)
        if dist.main:
            is_best = val["loss"] < best_val
            best_val = min(best_val, val["loss"]) if math.isfinite(val["loss"]) else best_val
            state = {
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "epoch": epoch + 1,
                "step": step,
                "best_val": best_val,
                "rng": rng_state(),
                "history": history,
            }
            save_checkpoint(out / "last.pt", state, record)
            if is_best:
                save_checkpoint(out / "best.pt", state, record)
            _write_log(out, history)
            if bar:
                bar.set_postfix(loss=f"{row['train_loss']:.4f}", val_q=f"{row['val_q']:.3f}")
            else:
                log(
                    f"epoch {epoch + 1}: train {row['train_loss']:.4f}, val {row['val_loss']:.4f}, Q {row['val_q']:.3f}"
                )
    if bar:
        bar.close()
    if dist.main:
        _tensorboard(out, history)
        save_training_curve(out / "curve.png", history)
    close_dist(dist)
    return FitResult(cfg.epochs, best_val, history)


def _write_log(out: Path, history: list[dict]) -> None:
    from lfsim.io import atomic_output

    with atomic_output(out / "log.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)


def _tensorboard(out: Path, history: list[dict]) -> None:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # noqa: BLE001 - TensorBoard is optional
        return
    with SummaryWriter(str(out / "tensorboard")) as w:
        for r in history:
            for k in ("train_loss", "val_loss", "val_q", "lr"):
                w.add_scalar(k, r[k], r["epoch"])
