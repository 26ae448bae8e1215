"""``python -m lftrain fit``: train the LF-DNN on shards (:func:`lftrain.fit.fit`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from lftrain.cli.common import BadInput


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="train the LF-DNN on shards",
        description="Train the LF-DNN (paper 3.4: Adam, cosine annealing, batch 32, hybrid loss) on "
        "the training split of --data, validating every epoch on the validation split; writes "
        "RUN/last.pt and best.pt (model, optimiser, scheduler, step, RNG states, configs; loaded "
        "with weights_only), log.csv, curve.png, fit.json and split.json. --resume continues a "
        "run from its last epoch. Multi-GPU: torchrun --nproc_per_node N -m lftrain fit ...",
    )
    p.add_argument(
        "--config", required=True, metavar="FIT.toml", help="training settings (configs/fit-*.toml)"
    )
    p.add_argument("--data", required=True, metavar="DIR", help="shards from lfsim render")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder")
    p.add_argument("--epochs", type=int, help="override the config's epochs")
    p.add_argument("--resume", action="store_true", help="continue RUN from RUN/last.pt")
    p.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    p.add_argument("--workers", type=int, help="DataLoader workers (default: the config's)")
    p.add_argument(
        "--views",
        default="all",
        choices=["all", "aperture"],
        help="all n_p^2 views, or only those inside the circular aperture",
    )
    p.add_argument(
        "--on-corrupt",
        default="raise",
        choices=["raise", "skip"],
        help="a corrupt sample stops the run (default) or is skipped with a warning",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lfsim.noise import PAPER_MU_RANGE
    from lftrain.dataset import ShardDataset, save_split
    from lftrain.fit import FitError, fit
    from lftrain.settings import load_fit_config

    if args.epochs is not None and args.epochs < 1:
        raise BadInput(f"--epochs must be >= 1 (got {args.epochs})")
    cfg = load_fit_config(args.config, {"epochs": args.epochs, "workers": args.workers})
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a folder")
    if (out / "last.pt").exists() and not args.resume:
        raise BadInput(f"--out {out}: holds a run already (last.pt); add --resume to continue it")
    if args.resume and not (out / "last.pt").exists():
        raise BadInput(f"--resume: {out / 'last.pt'} does not exist")
    try:
        train = ShardDataset(
            args.data,
            split="train",
            noise_mu=PAPER_MU_RANGE if cfg.augment else None,
            seed=cfg.seed,
            views=args.views,
            on_corrupt=args.on_corrupt,
        )
        val = ShardDataset(
            args.data, split="val", noise_mu=None, views=args.views, on_corrupt=args.on_corrupt
        )
    except (OSError, ValueError) as exc:
        raise BadInput(f"--data {args.data}: {exc}") from None
    if len(train) == 0:
        raise BadInput(f"--data {args.data}: the training split is empty")
    out.mkdir(parents=True, exist_ok=True)
    if int(os.environ.get("RANK", "0")) == 0:
        save_split(out / "split.json", train.split_record())
    try:
        res = fit(
            cfg,
            train,
            val,
            out,
            resume=args.resume,
            device=args.device,
            progress=not args.quiet,
        )
    except FitError as exc:
        raise BadInput(str(exc)) from None
    last = res.history[-1] if res.history else {}
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    print(
        f"lftrain fit: {res.epochs} epochs; last validation loss {last.get('val_loss', float('nan')):.4f}, "
        f"Q {last.get('val_q', float('nan')):.3f}; best validation loss {res.best_val:.4f} -> {out}"
    )
    return 0
