"""Training the LF-DNN (paper §3.4): Adam at 1e-4, cosine annealing, batch 32, hybrid loss,
validation every epoch, best and last checkpoints, exact resume.

Checkpoints (:mod:`lftrain.lfdnn.checkpoint`) hold the model, optimiser, scheduler, step, RNG states
and the run record (:class:`lftrain.lfdnn.run.RunRecord`: camera, decoder, target model, split,
network, these settings), which the training dataset says (``train_ds.provenance()``), so a run
describes itself. DDP helpers: :mod:`lftrain.lfdnn.distributed`; the curve: :mod:`lftrain.common.plots`.

Learning rate. Epoch e (0-based) of a run of E epochs trains at the cosine
``lr_min + (lr - lr_min) (1 + cos(pi e / E)) / 2`` (:func:`cosine_lr`, paper 3.4: cosine
annealing), a function of (e, E) only, set at the start of every epoch.

Resume (``resume=True``) continues ``out/last.pt`` after its last finished epoch. The settings
of the call must be the ones the checkpoint records (``ck["run"].fit``), except those that change
how the work is done but not what is computed, which are applied and recorded:

* ``epochs``: the schedule is re-planned for the new total: the remaining epochs train at
  :func:`cosine_lr` over the new E, continuing from the current epoch (the lr an uninterrupted
  run of E epochs would use there); every plan is kept in the checkpoint (``schedule``:
  ``[{"from_epoch": 0, "epochs": 1}, {"from_epoch": 1, "epochs": 2}]``) and said in the log;
* ``workers`` (DataLoader processes) and ``micro_batch`` (gradient accumulation: the same
  gradient up to rounding);
* the data folder's path (a moved folder; the camera, decoder, target and split must match).

Any other change (lr, lr_min, batch_size, alpha, seed, augment, amp, the target, the network,
the camera, the decoder, ...) is refused before anything is trained, naming every changed field
with both values (:class:`FitError`): a checkpoint never records a setting it did not train with.

Determinism. The order of training samples in epoch e comes from ``torch.Generator`` seeded with
(seed, e) and the augmentation noise from (seed, epoch, sample) in the dataset, so an epoch does
not depend on what ran before it; a resumed run restarts at the epoch after its last checkpoint
and, on the CPU, ends with the same weights as an uninterrupted run (tested).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from lfsim.common.errors import environment_failure, raise_if_signalled
from lfsim.common.io import hold_lock, output_file, write_bytes
from lfsim.common.sysinfo import free_disk_bytes
from lftrain.common.plots import save_training_curve
from lftrain.lfdnn.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_run_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from lftrain.lfdnn.distributed import (
    DeviceError,
    close_dist,
    init_dist,
    rank_batches,
    ranks_flagged,
    torch_device,
)
from lftrain.lfdnn.loss import hybrid_loss, quality
from lftrain.lfdnn.model import LFDNN, model_size_mb, parameter_count
from lftrain.lfdnn.run import RunRecord
from lftrain.lfdnn.settings import FitConfig


class FitError(Exception):
    """Bad training input; the message names the file or option."""


#: the lock file of a run folder (lfsim.common.io.hold_lock): one fit at a time trains into it
FIT_LOCK = ".lftrain-fit.lock"

#: the fit settings a resumed run may change (module docstring): they change how the work is
#: done, not what is computed; ``epochs`` re-plans the schedule
RESUMABLE_CHANGES = ("epochs", "workers", "micro_batch")


def cosine_lr(cfg: FitConfig, epoch: int, epochs: int | None = None) -> float:
    """The learning rate of epoch ``epoch`` (0-based) of a run of ``epochs`` (default
    ``cfg.epochs``): cosine annealing from ``cfg.lr`` at epoch 0 towards ``cfg.lr_min`` (reached
    after the last epoch), ``lr_min + (lr - lr_min) (1 + cos(pi e / E)) / 2``."""
    total = cfg.epochs if epochs is None else epochs
    return cfg.lr_min + (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * epoch / total)) / 2.0


def _device(device: str | None) -> torch.device:
    try:
        return torch_device(device, training=True)
    except DeviceError as exc:
        raise FitError(str(exc)) from None


def _changed_settings(path: Path, old, new) -> list[str]:
    """What a resume changes in the run record (RunRecord ``old`` -> ``new``) that it may not:
    ``FIELD: RECORDED -> NOW`` strings (module docstring)."""
    out = []
    of, nf = dataclasses.asdict(old.fit), dataclasses.asdict(new.fit)
    for k in of:
        if k not in RESUMABLE_CHANGES and of[k] != nf.get(k):
            out.append(f"{k}: {of[k]!r} -> {nf.get(k)!r}")
    for k in ("decoder", "target", "split"):
        if getattr(old, k) != getattr(new, k):
            out.append(f"{k}: {getattr(old, k)} -> {getattr(new, k)}")
    if old.config != new.config:
        out.append(
            f"camera: {old.config.name or '?'!r} -> {new.config.name or '?'!r} (camera_toml differs)"
        )
    return out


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
    """An iterator of the batches in the given order; items are fetched by (epoch, index) so
    that a worker's copy of the dataset needs no state.

    The workers are started with SIGINT blocked, and keep it blocked: a Ctrl-C reaches the
    whole process group, and a worker still importing (spawned workers import torch and the
    project each epoch) printed a ``KeyboardInterrupt`` traceback of its own. The main process
    decides (exit 130) and ends them; a SIGINT that came while they started is delivered to it
    when the mask is restored."""
    loader = torch.utils.data.DataLoader(
        ds,
        batch_sampler=index_batches,
        collate_fn=_collate,
        num_workers=workers,
        multiprocessing_context="spawn" if workers else None,
    )
    if not workers or threading.current_thread() is not threading.main_thread():
        return iter(loader)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        return iter(loader)  # spawns the workers, which inherit the mask
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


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
        raise_if_signalled()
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


@dataclass
class _RunState:
    """Where a run stands: the epoch to start at, the optimiser steps and best validation loss so
    far, the per-epoch log rows, the schedule plans (module docstring), and whether a checkpoint
    of this call is on disk (then fit.json and the side files too)."""

    start_epoch: int
    step: int
    best_val: float
    history: list[dict]
    schedule: list[dict]
    written: bool = False


@dataclass
class _Run:
    """What every epoch of one fit call uses: the settings, data, model, optimiser, devices, the
    run folder and record, and where to report; and, made from those, the model trained
    (``ddp_model``: wrapped for DDP when there are several ranks), the micro-batch size, the loss
    and the training samples per epoch (``max_train_samples``). ``bar``: the progress bar."""

    cfg: FitConfig
    train_ds: object
    val_ds: object
    model: LFDNN
    opt: torch.optim.Optimizer
    dev: torch.device
    dist: object
    out: Path
    record: object
    fit_json: str
    side_files: dict[str, str] | None
    log: Callable[[str], None]
    ddp_model: torch.nn.Module = field(init=False)
    micro: int = field(init=False)
    n_train: int = field(init=False)
    loss_fn: Callable = field(init=False)
    bar: object = None

    def __post_init__(self) -> None:
        self.ddp_model = self.model
        if self.dist.world > 1:
            ids = [self.dist.local_rank] if self.dev.type == "cuda" else None
            self.ddp_model = DDP(self.model, device_ids=ids)
        self.micro = self.cfg.micro_batch or self.cfg.batch_size
        self.loss_fn = loss_of(self.cfg)
        n = len(self.train_ds)
        self.n_train = n if not self.cfg.max_train_samples else min(n, self.cfg.max_train_samples)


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
    side_files: dict[str, str] | None = None,
    space_check: bool = True,
) -> FitResult:
    """Train on ``train_ds`` (indexed by (epoch, i); items: dict with ``views`` (V, H, W),
    ``target`` (K, fH, fW), ``concentration_ppm``; None for a skipped sample),
    validate on ``val_ds`` every epoch, write ``out/{last,best}.pt``, ``log.csv``, ``curve.png``.
    ``train_ds.provenance()`` gives the run record written into every checkpoint
    (:meth:`lftrain.lfdnn.run.RunRecord.for_training`).
    ``stop_after``: stop after that many epochs of this call (an interruption, for tests).
    ``side_files``: name -> text of files written into ``out`` with the first checkpoint of
    the call (the CLI's ``split.json``), like ``fit.json``: a call that fails before its first
    checkpoint writes nothing (and removes ``out`` if it made it and left it empty).
    ``space_check``: refuse (:class:`FitError`) a disk without room for the checkpoints."""
    out = Path(out)
    cfg.validate("fit settings")  # a FitConfig built by hand, or changed with object.__setattr__
    dev, dist = _devices(device)
    try:
        return _fit(
            cfg, train_ds, val_ds, out, dev, dist, resume, progress, log, stop_after,
            side_files, space_check,
        )  # fmt: skip
    finally:
        # on every path, also an error: a rank that exits with its process group alive had
        # gloo's threads destroyed at interpreter exit ("terminate called without an active
        # exception", SIGABRT) about 1 run in 10 of the DDP NaN test on a loaded machine
        close_dist(dist)


def _fit(
    cfg, train_ds, val_ds, out: Path, dev, dist, resume, progress, log, stop_after, side_files,
    space_check,
) -> FitResult:  # fmt: skip
    """:func:`fit`'s body, on the device and distributed context it chose."""
    torch.manual_seed(cfg.seed)
    model = _new_model(cfg, train_ds, dev)
    if not callable(getattr(train_ds, "provenance", None)):
        raise FitError(
            "the training dataset gives no run record (a provenance() method: its camera, "
            "decoder, target and split)"
        )
    record = RunRecord.for_training(train_ds.provenance(), cfg, model.config())
    if dev.type == "cuda":
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    state = _RunState(0, 0, math.inf, [], [{"from_epoch": 0, "epochs": cfg.epochs}])
    if resume:
        state = _resume(cfg, out, dev, model, opt, record, log)
    elif cfg.init:
        _warm_start(cfg.init, model, log)
    elif (out / "last.pt").exists():
        raise FitError(
            f"--out {out}: holds a run already (last.pt); use --resume or another folder"
        )
    if not len(val_ds):
        log(
            "lftrain fit: no validation samples: best.pt is the last epoch's checkpoint "
            "(nothing to choose it by)"
        )
    fit_json = _fit_json(record, model, train_ds, val_ds)
    made = dist.main and not out.exists()
    lock = contextlib.ExitStack()
    try:
        if dist.main:
            _claim_run_folder(out, model, space_check, lock)
            _log_start(log, model, train_ds, val_ds, dev)
        run = _Run(
            cfg, train_ds, val_ds, model, opt, dev, dist, out, record, fit_json, side_files, log
        )
        if progress and dist.main:
            run.bar = _progress_bar(run, state.start_epoch)
        last_epoch = (
            cfg.epochs if stop_after is None else min(cfg.epochs, state.start_epoch + stop_after)
        )
        for epoch in range(state.start_epoch, last_epoch):
            t0 = time.perf_counter()
            lr = cosine_lr(cfg, epoch)
            run_loss, seen = _train_epoch(run, state, epoch, lr)
            row = _epoch_row(run, state, epoch, lr, run_loss, seen, t0)
            if dist.main:
                _save_epoch(run, state, epoch, row)
        _finish(run, state)
    except BaseException:
        lock.close()
        if made and not state.written:  # nothing finished: leave no folder behind
            with contextlib.suppress(OSError):
                (out / FIT_LOCK).unlink(missing_ok=True)
                out.rmdir()  # only when empty
        raise
    lock.close()
    return FitResult(cfg.epochs, state.best_val, state.history)


def _devices(device: str | None):
    """The training device and the distributed context (:func:`init_dist`): with several ranks
    on CUDA, each rank trains on its own GPU."""
    dev = _device(device)
    dist = init_dist()
    if dev.type == "cuda" and dist.world > 1:
        dev = torch.device("cuda", dist.local_rank)
    return dev, dist


def _new_model(cfg: FitConfig, train_ds, dev: torch.device) -> LFDNN:
    """An LF-DNN shaped by the first readable training sample: its views, its target's slices
    and the upsampling from the lens grid to the voxel grid (refused unless a whole multiple)."""
    first = next((it for i in range(len(train_ds)) if (it := train_ds[(0, i)]) is not None), None)
    if first is None:
        raise FitError("the training split has no readable sample")
    views, rows, cols = tuple(first["views"].shape)
    slices, vrows, vcols = tuple(first["target"].shape)
    if vrows % rows or vcols % cols or vrows // rows != vcols // cols:
        raise FitError(
            f"voxel grid {vrows}x{vcols} is not a whole multiple of the lens grid {rows}x{cols}"
        )
    return LFDNN(views, slices, cfg.spec(), upsample=vrows // rows).to(dev)


def _warm_start(init: str, model, log) -> None:
    """The weights of checkpoint ``init`` (train.init: a file, run or model folder) into
    ``model``, refused (:class:`FitError`) when its network has another shape. Only the weights:
    the optimiser, schedule and step start afresh, and the run records ``init``."""
    try:
        ck = load_run_checkpoint(init)
    except CheckpointError as exc:
        raise FitError(f"train.init: {exc}") from None
    if ck["run"].model.config() != model.config():
        raise FitError(
            f"train.init {init}: its network {ck['run'].model.config()} differs from this "
            f"run's {model.config()}"
        )
    model.load_state_dict(ck["model"])
    log(f"lftrain fit: starting from the weights of {init} ({ck['run'].config.name or 'its camera'})")


def _resume(cfg: FitConfig, out: Path, dev, model, opt, record, log) -> _RunState:
    """Load ``out/last.pt`` into ``model`` and ``opt`` and the RNGs, after refusing a checkpoint
    of another model or of other settings (module docstring) or one past ``cfg.epochs``; re-plan
    the schedule for a new ``epochs`` and say what changed."""
    path = out / "last.pt"
    ck = load_checkpoint(path, dev)
    if ck["run"].model.config() != model.config():
        raise FitError(
            f"{path}: the checkpoint's model {ck['run'].model.config()} differs from "
            f"{model.config()}"
        )
    changed = _changed_settings(path, ck["run"], record)
    if changed:
        raise FitError(
            f"--resume {path}: the run was trained with other settings than these, and a "
            f"checkpoint records what it trained with: {'; '.join(changed)} (recorded -> "
            f"now). Resume with the recorded settings, or start a new run in another --out"
        )
    start_epoch, step, best_val = int(ck["epoch"]), int(ck["step"]), float(ck["best_val"])
    if start_epoch > cfg.epochs:
        raise FitError(f"--epochs {cfg.epochs}: {path} has finished {start_epoch} epochs already")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    history = list(ck.get("history", []))
    old_epochs = ck["run"].fit.epochs
    schedule = list(ck.get("schedule") or [{"from_epoch": 0, "epochs": old_epochs}])
    set_rng_state(ck["rng"])
    log(f"lftrain fit: resuming {path} after epoch {start_epoch}")
    if old_epochs != cfg.epochs and start_epoch < cfg.epochs:
        schedule.append({"from_epoch": start_epoch, "epochs": cfg.epochs})
        log(
            f"lftrain fit: epochs {old_epochs} -> {cfg.epochs}: the cosine schedule is "
            f"re-planned over {cfg.epochs} epochs from epoch {start_epoch + 1} (lr "
            f"{cosine_lr(cfg, start_epoch):.3g}; it was {cosine_lr(cfg, start_epoch, old_epochs):.3g})"
        )
    for k in RESUMABLE_CHANGES[1:]:
        if getattr(ck["run"].fit, k) != getattr(cfg, k):
            log(f"lftrain fit: {k} {getattr(ck['run'].fit, k)} -> {getattr(cfg, k)} (recorded)")
    if ck["run"].data != record.data:
        log(f"lftrain fit: data {ck['run'].data} -> {record.data} (recorded)")
    return _RunState(start_epoch, step, best_val, history, schedule)


def _fit_json(record, model, train_ds, val_ds) -> str:
    """The text of ``fit.json``: the run record, the parameter count and the sample counts."""
    return json.dumps(
        {
            "run": record.to_dict(),
            "parameters": parameter_count(model),
            "samples": {"train": len(train_ds), "val": len(val_ds)},
        },
        indent=1,
    )


def _claim_run_folder(out: Path, model, space_check: bool, lock: contextlib.ExitStack) -> None:
    """Make ``out`` (writable, with room: :func:`_check_writable`) and hold its fit lock in
    ``lock``."""
    _check_writable(out, parameter_count(model), space_check)
    # one fit per run folder: a second one (or a --resume beside a running fit) is
    # refused at once, naming the holder; the kernel drops the lock if this one dies
    lock.enter_context(hold_lock(
        out / FIT_LOCK, what=f"--out {out}: another lftrain fit is training into it: "
    ))  # fmt: skip


def _log_start(log, model, train_ds, val_ds, dev) -> None:
    """Say what is trained: the network, its size, the samples and the device."""
    n_par = parameter_count(model)
    log(
        f"lftrain fit: LF-DNN {model.config()}: {n_par:,} parameters, {model_size_mb(model):.1f} MB; "
        f"{len(train_ds)} training and {len(val_ds)} validation samples on {dev}"
    )


def _progress_bar(run: _Run, start_epoch: int):
    """A tqdm bar over the samples of the epochs left to train."""
    return tqdm(
        total=(run.cfg.epochs - start_epoch) * run.n_train,
        unit="sample",
        desc="fit",
        dynamic_ncols=True,
        file=sys.stderr,
    )


def _micro_batches(run: _Run, epoch: int) -> tuple[list[list], list[tuple[int, bool]]]:
    """The epoch's micro-batches in order (lists of (epoch, index)), each tagged with the size
    of its batch and whether it ends it. The batch order comes from (seed, epoch) alone."""
    gen = torch.Generator().manual_seed(run.cfg.seed * 1_000_003 + epoch)
    # fresh data every epoch (lftrain.data.synthetic) needs no shuffling, and keeps its order
    shuffle = getattr(run.train_ds, "shuffle", True)
    batches = rank_batches(run.n_train, run.cfg.batch_size, gen, run.dist, shuffle)
    parts, tags = [], []
    for batch in batches:
        for j in range(0, len(batch), run.micro):
            parts.append([(epoch, i) for i in batch[j : j + run.micro]])
            tags.append((len(batch), j + run.micro >= len(batch)))
    return parts, tags


def _train_epoch(run: _Run, state: _RunState, epoch: int, lr: float) -> tuple[float, int]:
    """Train one epoch at ``lr`` (gradient accumulation over micro-batches, one optimiser step
    per batch with a sample; ``state.step`` counts them); refuse a non-finite loss or an epoch
    without a step. Returns the batch-size-weighted loss sum and the samples seen."""
    cfg, opt, dev = run.cfg, run.opt, run.dev
    for g in opt.param_groups:
        g["lr"] = lr
    run.ddp_model.train()
    if hasattr(run.train_ds, "set_epoch"):
        run.train_ds.set_epoch(epoch)
    run_loss, seen, steps_now, batch_seen = 0.0, 0, 0, 0
    parts, tags = _micro_batches(run, epoch)
    opt.zero_grad(set_to_none=True)
    for b, (size, last) in zip(_loader(run.train_ds, parts, cfg.workers), tags, strict=True):
        raise_if_signalled()  # a Ctrl-C that a finaliser swallowed
        loss, value = None, 0.0
        if b is not None:
            x, y, c = _to(b, dev)
            with _autocast(dev, cfg.amp):
                out_ = run.ddp_model(x)
            loss = run.loss_fn(out_, y, c) * (len(c) / size)
            value = float(loss.detach())
        if _skip_or_stop(run, state, epoch, lr, loss is None, value):
            loss = None
        if loss is not None:
            loss.backward()
            run_loss += value * size
            seen += len(c)
            batch_seen += len(c)
            if run.bar:
                run.bar.update(len(c) * run.dist.world)
        if last:
            if batch_seen:  # a batch whose every sample was skipped is no step
                opt.step()
                state.step += 1
                steps_now += 1
            opt.zero_grad(set_to_none=True)
            batch_seen = 0
    if steps_now == 0:
        raise FitError(
            f"epoch {epoch + 1}: no optimiser step ({run.n_train} training samples, batch "
            f"{cfg.batch_size}): every sample was skipped"
        )
    return run_loss, seen


def _skip_or_stop(
    run: _Run, state: _RunState, epoch: int, lr: float, skipped: bool, value: float
) -> bool:
    """Refuse (:class:`FitError`) a non-finite training loss, on every rank at once: the ranks
    agree on it (:func:`ranks_flagged`) before the backward pass, whose gradient all-reduce
    would otherwise leave the other ranks waiting for the one that stopped. Under DDP a
    micro-batch that one rank skipped (every sample of it corrupt, ``--on-corrupt skip``) is
    skipped by all, for the same reason; True then (one process: never)."""
    dist = run.dist
    bad, skipping = ranks_flagged((not math.isfinite(value), skipped), dist, run.dev)
    if bad:
        where = "" if dist.world == 1 else f" on rank {', '.join(map(str, bad))} of {dist.world}"
        what = f"is {value}" if dist.rank in bad else "is not finite"
        raise FitError(
            f"epoch {epoch + 1}, step {state.step + 1}: the training loss{where} {what} (lr "
            f"{lr:.3g}): the run diverged, or a sample holds NaN/Inf; nothing of this epoch is "
            "saved" + (f" ({run.out / 'last.pt'} holds epoch {epoch})" if epoch else "")
        )
    return dist.world > 1 and bool(skipping)


def _epoch_row(
    run: _Run, state: _RunState, epoch: int, lr: float, run_loss: float, seen: int, t0: float
) -> dict:
    """Validate (NaN without validation samples) and append the epoch's log row to
    ``state.history``."""
    val = (
        evaluate(run.model, run.val_ds, run.dev, run.micro, run.cfg.amp, loss_fn=run.loss_fn)
        if len(run.val_ds)
        else {"loss": float("nan"), "q": float("nan")}
    )
    row = {
        "epoch": epoch + 1,
        "step": state.step,
        "lr": lr,
        "train_loss": run_loss / max(1, seen),
        "val_loss": val["loss"],
        "val_q": val["q"],
        "seconds": time.perf_counter() - t0,
    }
    state.history.append(row)
    return row


def _save_epoch(run: _Run, state: _RunState, epoch: int, row: dict) -> None:
    """On the main rank: write last.pt (and best.pt when it is the best so far), fit.json and the
    side files with the call's first checkpoint, log.csv, and report the epoch."""
    cfg, out = run.cfg, run.out
    # no validation samples: nothing to choose by, best.pt is the last epoch (said above)
    is_best = row["val_loss"] < state.best_val or not len(run.val_ds)
    state.best_val = (
        min(state.best_val, row["val_loss"]) if math.isfinite(row["val_loss"]) else state.best_val
    )
    ck_state = {
        "model": run.model.state_dict(),
        "optimizer": run.opt.state_dict(),
        "scheduler": {"rule": "cosine", "epochs": cfg.epochs, "lr": cfg.lr,
                      "lr_min": cfg.lr_min, "next_epoch": epoch + 1},
        "schedule": state.schedule,
        "epoch": epoch + 1,
        "step": state.step,
        "best_val": state.best_val,
        "rng": rng_state(),
        "history": state.history,
    }  # fmt: skip
    save_checkpoint(out / "last.pt", ck_state, run.record)
    if is_best:
        save_checkpoint(out / "best.pt", ck_state, run.record)
    if not state.written:
        _write_text(out / "fit.json", run.fit_json)
        for name, text in (run.side_files or {}).items():
            _write_text(out / name, text)
        state.written = True
    _write_log(out, state.history)
    if run.bar:
        run.bar.set_postfix(loss=f"{row['train_loss']:.4f}", val_q=f"{row['val_q']:.3f}")
    else:
        run.log(
            f"epoch {epoch + 1}: train {row['train_loss']:.4f}, val {row['val_loss']:.4f}, Q {row['val_q']:.3f}"
        )


def _finish(run: _Run, state: _RunState) -> None:
    """Close the progress bar; on the main rank write the TensorBoard log and the curve."""
    if run.bar:
        run.bar.close()
    if run.dist.main:
        _tensorboard(run.out, state.history)
        save_training_curve(run.out / "curve.png", state.history)


def _check_writable(out: Path, parameters: int, space_check: bool = True) -> None:
    """Make ``out`` and write a probe file into it before any training, so that a read-only or
    missing folder is an :class:`lfsim.common.errors.EnvironmentFailure` naming it at once, not after
    the first epoch; and refuse (:class:`FitError`, with the figures) a disk without room for the
    checkpoints: last.pt, best.pt and the next last.pt while it is written, each ~12 bytes per
    parameter (float32 weights and Adam's two moments) plus ~64 kB of record and RNG state."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
        free = free_disk_bytes(out)
    except OSError as exc:
        raise environment_failure(exc, out) from None
    need = 3 * (12 * parameters + (1 << 16))
    if space_check and free < need:  # refused up front like lfsim render's estimate: exit 2
        raise FitError(
            f"--out {out}: no room for the checkpoints: they need about {need / 1e6:.3g} MB, and "
            f"{free / 1e6:.3g} MB is free there: free space or use another --out (or add "
            "--no-space-check)"
        )  # fmt: skip


def _write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"), what="fit output")


def _write_log(out: Path, history: list[dict]) -> None:
    with output_file(out / "log.csv", what="fit log") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)


def _tensorboard(out: Path, history: list[dict]) -> None:
    try:
        from torch.utils.tensorboard import SummaryWriter  # optional: TensorBoard
    except Exception:  # noqa: BLE001 - TensorBoard is optional
        return
    with SummaryWriter(str(out / "tensorboard")) as w:
        for r in history:
            for k in ("train_loss", "val_loss", "val_q", "lr"):
                w.add_scalar(k, r[k], r["epoch"])
