"""``python -m lftrain fit``: train the LF-DNN (:func:`lftrain.lfdnn.fit.fit`) on shards, or on fields
rendered on the fly by the exact analytic tracer (:class:`lftrain.data.synthetic.FieldStream`).

With no arguments it mirrors ``lfsim render``'s defaults: ``--data data/paper``, the fit settings
of the shards' camera (``configs/fit-NAME.toml``), ``--out runs/NAME``; it prints what it chose."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lfsim.camera.config import ConfigError
from lfsim.cli.common import add_skip_check_options
from lfsim.common.names import check_plain_name
from lfsim.common.resources import config_path, shipped_configs
from lfsim.data.noise import PAPER_MU_RANGE
from lfsim.data.shards import CorruptShardError, open_shard
from lftrain.cli.common import (
    BadInput,
    add_views_option,
    config_from_text,
    load_config,
    parse_device,
)
from lftrain.data.shards import InputError, shard_files


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="train the LF-DNN on shards, or on fields rendered on the fly",
        description="Train the LF-DNN (paper 3.4: Adam, cosine annealing, batch 32, hybrid loss) on "
        "the training split of --data, validating every epoch on the validation split, or (--camera) "
        "on fresh random fields rendered by the exact analytic tracer every step, validating on a "
        "fixed set of fields of its own. Without arguments: --data data/paper, the fit settings "
        "of the shards' camera, --out runs/NAME (printed). Writes "
        "RUN/last.pt and best.pt (model, optimiser, schedule, step, RNG states, configs; loaded "
        "with weights_only, their CRCs checked), log.csv, curve.png, fit.json and split.json "
        "(written with the first checkpoint: a fit that fails before it leaves nothing). --resume "
        "continues a run from its last epoch with the recorded settings: --epochs may change "
        "(the cosine schedule is re-planned over the new total, continuing from the current "
        "epoch), and --workers and micro_batch; any other changed setting is refused, naming it. "
        "Without validation samples best.pt is the last epoch. One fit at a time trains into a RUN "
        "folder (a lock; a second is refused naming the first's pid); the checkpoints' room on "
        "disk is checked before training (--no-space-check skips it). Multi-GPU: torchrun --nproc_per_node N -m lftrain fit ...",
    )
    p.add_argument(
        "--config",
        metavar="FIT.toml",
        help="training settings (default: configs/fit-NAME.toml of the camera NAME of the shards "
        "or of --camera)",
    )
    p.add_argument(
        "--data",
        metavar="DIR",
        help=f"shards from lfsim render (default: {DEFAULT_DATA}, like lfsim render's --out)",
    )
    p.add_argument(
        "--camera",
        metavar="CONFIG",
        help="train on fresh fields rendered on the fly by the exact analytic tracer with this "
        "camera (a config file or a shipped name: small, paper, tiny) instead of shards; the fit "
        "settings' [data] table sets samples per epoch, validation size and symmetries",
    )
    p.add_argument("--out", metavar="RUN", help="run folder (default: runs/NAME, the camera's name)")
    p.add_argument("--epochs", type=int, help="override the config's epochs")
    p.add_argument("--resume", action="store_true", help="continue RUN from RUN/last.pt")
    p.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    p.add_argument("--workers", type=int, help="DataLoader workers (default: the config's)")
    add_views_option(p, "all n_p^2 views, or only those inside the circular aperture")
    p.add_argument(
        "--on-corrupt",
        default="raise",
        choices=["raise", "skip"],
        help="a corrupt sample stops the run (default) or is skipped with a warning",
    )
    add_skip_check_options(
        p,
        space="train even when the free space of --out is below what the checkpoints need "
        "(by default refused before training, with both figures)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


DEFAULT_DATA = "data/paper"


def _shards_camera_name(data: str) -> str:
    """The camera name recorded in the first shard under ``data`` (BadInput when none)."""
    try:
        first = shard_files(data)[0]
        reader = open_shard(first)
        return config_from_text(reader.config_toml, f"{first}:config_toml").name or "run"
    except InputError as exc:
        if data == DEFAULT_DATA and not Path(data).exists():
            raise BadInput(
                f"--data {data}: no shards there (the default). Render them first, e.g.\n"
                "  python -m lfsim render --count 20000            (the paper camera into data/paper)\n"
                "  python -m lfsim render --config small --count 2000 --out data/small\n"
                "or train on fields rendered on the fly by the exact analytic tracer:\n"
                "  python -m lftrain fit --camera small"
            ) from None
        raise BadInput(f"--data {data}: {exc}") from None
    except (CorruptShardError, OSError, ValueError) as exc:
        raise BadInput(f"--data {data}: {exc}") from None


def _fit_config_for(name: str) -> str:
    shipped = shipped_configs()
    if f"fit-{name}" not in shipped:
        raise BadInput(
            f"--config: no shipped fit settings for the camera {name!r} (have "
            f"{', '.join(k for k in shipped if k.startswith('fit-'))}): give --config FIT.toml"
        )
    return str(shipped[f"fit-{name}"])


def run(args: argparse.Namespace) -> int:
    # heavy: torch
    from lftrain.data.dataset import ShardDataset, split_json
    from lftrain.data.synthetic import TRAIN, VALIDATION, FieldStream
    from lftrain.lfdnn.fit import FitError, fit
    from lftrain.lfdnn.settings import load_fit_config

    if args.epochs is not None and args.epochs < 1:
        raise BadInput(f"--epochs must be >= 1 (got {args.epochs})")
    if args.workers is not None and args.workers < 0:
        raise BadInput(f"--workers must be >= 0 (got {args.workers})")
    if args.device is not None:
        parse_device(args.device)
    if args.camera and args.data:
        raise BadInput("--camera (fields rendered on the fly) and --data (shards) exclude each other")
    chosen = []
    camera = None
    data_given = args.data is not None
    if args.camera:
        camera = load_config(config_path(args.camera))
        name = camera.name or Path(args.camera).stem
    else:
        if args.data is None:
            args.data = DEFAULT_DATA
            chosen.append(f"--data {args.data}")
        name = None
    if args.config is None:
        name = name or _shards_camera_name(args.data)
        args.config = _fit_config_for(name)
        chosen.append(f"--config {args.config}")
    args.config = str(config_path(args.config))  # a shipped short name (fit-tiny) works too
    cfg = load_fit_config(args.config, {"epochs": args.epochs, "workers": args.workers})
    if camera is None and cfg.source == "analytic":
        if not cfg.camera:
            raise ConfigError(args.config, "data.camera", "is required when data.source = \"analytic\"")
        if data_given:
            raise BadInput(f"--data {args.data}: {args.config} trains on fields rendered on the fly (data.source = \"analytic\")")
        args.data = None  # not the shards default: this config renders its own data
        chosen = [c for c in chosen if not c.startswith("--data")]
        camera = load_config(config_path(cfg.camera))
    if args.out is None:
        name = name or (camera.name if camera is not None else _shards_camera_name(args.data))
        # runs/<the camera's name>: a name that is not one folder entry would land elsewhere
        came = (f"--camera {args.camera}" if args.camera else f"{args.config}: data.camera"
                if camera is not None else f"--data {args.data}")  # fmt: skip
        name = check_plain_name(name or "run", f"{came}: the camera name", "give --out RUN")
        args.out = f"runs/{name}"
        chosen.append(f"--out {args.out}")
    if chosen:
        print(f"lftrain fit: defaults {' '.join(chosen)}", file=sys.stderr)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a folder")
    if args.data and out.exists() and Path(args.data).exists() and out.samefile(args.data):
        raise BadInput(f"--out {out} is the --data folder: keep the run beside the shards, not among them")
    if (out / "last.pt").exists() and not args.resume:
        raise BadInput(f"--out {out}: holds a run already (last.pt); add --resume to continue it")
    if args.resume and not (out / "last.pt").exists():
        raise BadInput(f"--resume: {out / 'last.pt'} does not exist")
    noise = (PAPER_MU_RANGE[0], cfg.augment_mu_max) if cfg.augment else None
    if camera is not None:
        common = {"seed": cfg.seed, "views": args.views, "target": cfg.target, "window": cfg.window}
        train = FieldStream(
            camera, cfg.samples_per_epoch, stream=TRAIN, noise_mu=noise,
            symmetries=cfg.symmetries, **common,
        )  # fmt: skip
        val = FieldStream(
            camera, cfg.val_samples, stream=VALIDATION, noise_mu=None, fixed=True, **common
        )
    else:
        common = {"views": args.views, "on_corrupt": args.on_corrupt, "target": cfg.target,
                  "window": cfg.window}  # fmt: skip
        try:
            train = ShardDataset(args.data, split="train", noise_mu=noise, seed=cfg.seed, **common)
            val = ShardDataset(args.data, split="val", noise_mu=None, **common)
        except (OSError, ValueError) as exc:
            raise BadInput(f"--data {args.data}: {exc}") from None
        if len(train) == 0:
            raise BadInput(f"--data {args.data}: the training split is empty")
    train.camera_share = cfg.augment_camera if cfg.augment else 0.0
    side = {}
    if int(os.environ.get("RANK", "0")) == 0 and camera is None:
        side["split.json"] = split_json(train.split_record())
    try:
        res = fit(
            cfg,
            train,
            val,
            out,
            resume=args.resume,
            device=args.device,
            progress=not args.quiet,
            side_files=side,
            space_check=not args.no_space_check,
        )
    except FitError as exc:
        raise BadInput(str(exc)) from None
    last = res.history[-1] if res.history else {}
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    best = (
        f"best validation loss {res.best_val:.4f}"
        if len(val)
        else "no validation samples: best.pt is the last epoch"
    )
    print(
        f"lftrain fit: {res.epochs} epochs; last validation loss {last.get('val_loss', float('nan')):.4f}, "
        f"Q {last.get('val_q', float('nan')):.3f}; {best} -> {out}"
    )
    return 0
