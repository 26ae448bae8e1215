"""``python -m lftrain fit`` and ``python -m lftrain reconstruct`` (registered by lftrain.cli)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def _bad(msg: str) -> Exception:
    from lftrain.cli import BadInput  # exit status 2, reported by lftrain.cli.main

    return BadInput(msg)


def cmd_fit(args: argparse.Namespace) -> int:
    from lfsim.config import to_toml
    from lfsim.noise import PAPER_MU_RANGE
    from lftrain.dataset import ShardDataset, save_split
    from lftrain.fit import FitError, fit
    from lftrain.settings import load_fit_config

    if args.epochs is not None and args.epochs < 1:
        raise _bad(f"--epochs must be >= 1 (got {args.epochs})")
    cfg = load_fit_config(args.config, {"epochs": args.epochs, "workers": args.workers})
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _bad(f"--out {out}: exists and is not a folder")
    if (out / "last.pt").exists() and not args.resume:
        raise _bad(f"--out {out}: holds a run already (last.pt); add --resume to continue it")
    if args.resume and not (out / "last.pt").exists():
        raise _bad(f"--resume: {out / 'last.pt'} does not exist")
    decoder = {"views": args.views, "orientation": "object", "interpolation": "bilinear"}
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
        raise _bad(f"--data {args.data}: {exc}") from None
    if len(train) == 0:
        raise _bad(f"--data {args.data}: the training split is empty")
    out.mkdir(parents=True, exist_ok=True)
    if int(os.environ.get("RANK", "0")) == 0:
        save_split(out / "split.json", train.split_record())
    info = {"data": str(args.data), "train": len(train), "val": len(val), "decoder": decoder}
    try:
        res = fit(
            cfg,
            train,
            val,
            out,
            camera_toml=to_toml(train.config),
            resume=args.resume,
            device=args.device,
            progress=not args.quiet,
            dataset_info=info,
        )
    except FitError as exc:
        raise _bad(str(exc)) from None
    last = res.history[-1] if res.history else {}
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    print(
        f"lftrain fit: {res.epochs} epochs; last validation loss {last.get('val_loss', float('nan')):.4f}, "
        f"Q {last.get('val_q', float('nan')):.3f}; best validation loss {res.best_val:.4f} -> {out}"
    )
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:
    import numpy as np

    from lftrain.calibrate import load_calibration
    from lftrain.fit import FitError
    from lftrain.reconstruct import load_run_checkpoint, reconstruct, write_volume
    from lftrain.shards import read_raw

    try:
        ck = load_run_checkpoint(args.run, args.checkpoint)
    except FitError as exc:
        raise _bad(str(exc)) from None
    if args.vti and Path(args.vti).is_dir():
        raise _bad(f"--vti {args.vti} is a folder, not a file")
    inp = read_raw(args.input, args.sample)
    cal = load_calibration(args.calibration) if args.calibration else None
    try:
        rec = reconstruct(
            ck, np.asarray(inp.raw, dtype=np.float32), cal, device=args.device, amp=args.amp
        )
    except ValueError as exc:
        raise _bad(f"{inp.description}: {exc}") from None
    write_volume(
        args.out,
        rec,
        {
            "input": inp.description,
            "run": str(args.run),
            "checkpoint_epoch": int(ck["epoch"]),
            "camera_toml": ck["camera_toml"],
        },
    )
    if args.vti:
        from lftrain.vtk import write_vti

        write_vti(args.vti, rec.volume, rec.origin_mm, rec.spacing_mm)
    nz, ny, nx = rec.volume.shape
    print(
        f"lftrain reconstruct: {inp.description} -> volume {nx} x {ny} x {nz} voxels of "
        f"{rec.spacing_mm[0] * 1e3:g} um in {rec.seconds:.2f} s -> {args.out}"
        + (f", {args.vti}" if args.vti else "")
    )
    return 0


def add_train_parsers(sub) -> None:
    from lfsim.noise import PAPER_MU_LEVELS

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
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser(
        "reconstruct",
        help="reconstruct a particle volume from a raw image with a trained run",
        description="Decode a raw light-field image (a shard sample, an EXR shard, or any HDF5 file "
        "with a 2-D 'raw' dataset, e.g. a real camera image normalised to [0, 1]) with the run's "
        "camera, reconstruct it with the run's LF-DNN and write VOLUME.h5 (dataset 'volume' "
        "[iz, iy, ix], origin_mm, spacing_mm) and, with --vti, a VTK image for ParaView.",
    )
    p.add_argument("--run", required=True, metavar="RUN", help="a run folder (or a checkpoint .pt)")
    p.add_argument("--checkpoint", default="best", choices=["best", "last"])
    p.add_argument(
        "--input",
        required=True,
        metavar="RAW",
        help="a shard (with --sample ID) or an HDF5 file with a 2-D raw dataset",
    )
    p.add_argument("--sample", type=int, help="sample id in a shard")
    p.add_argument(
        "--calibration", metavar="CAL.json", help="sub-image grid from lftrain calibrate"
    )
    p.add_argument("--out", required=True, metavar="VOLUME.h5")
    p.add_argument("--vti", metavar="VOLUME.vti", help="also write a VTK ImageData file")
    p.add_argument("--device", help="cpu, cuda ... (default: cuda when available)")
    p.add_argument(
        "--amp",
        default="off",
        choices=["off", "bf16"],
        help="bf16 autocast (faster on recent CPUs; docs/model.md measures the Q it costs)",
    )
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser(
        "evaluate",
        help="compare the LF-DNN with MART and PR-MART on a run's test split",
        description="Reconstruct test-split samples of --data with the run's LF-DNN and with MART "
        "and PR-MART (weight matrix of paper Eq. 2 from the analytic tracer, docs/mart.md); score "
        "Q, recall, ghost rate, precision, ghosts per particle and z extent against C (noise-free) "
        "and against Gaussian noise mu at C = --noise-c; the reprojection residual of every "
        "reconstruction; the LF-DNN on the other renderer's images of the same particles; MART's "
        "quality as its iterations grow. Writes REPORT/report.json, report.md (with a Table 3 "
        "of costs), fig11.png, slices.png and quality_time.png.",
    )
    p.add_argument("--run", required=True, metavar="RUN", help="a run folder from lftrain fit")
    p.add_argument("--data", required=True, metavar="DIR", help="the shards the run was trained on")
    p.add_argument("--out", required=True, metavar="REPORT", help="report folder")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--per-c", type=int, default=2, help="samples per concentration (default 2)")
    p.add_argument(
        "--noise",
        default=",".join(f"{mu:g}" for mu in PAPER_MU_LEVELS),
        metavar="MU,...",
        help="noise levels mu (the paper's, default); '' for none",
    )
    p.add_argument("--noise-c", type=float, default=0.5, help="C of the noise study (default 0.5)")
    p.add_argument(
        "--noise-samples", type=int, default=2, help="samples per noise level (default 2)"
    )
    p.add_argument("--methods", default="lfdnn,mart,pr-mart", help="any of lfdnn,mart,pr-mart")
    p.add_argument(
        "--iterations", type=int, default=5, help="MART iterations (default 5, as the paper)"
    )
    p.add_argument("--relax", type=float, default=0.1, help="MART relaxation mu (default 0.1)")
    p.add_argument(
        "--floor",
        type=float,
        default=0.03,
        help="dark-pixel floor, fraction of the image maximum (default 0.03)",
    )
    p.add_argument("--init", default="uniform", choices=["uniform", "mlos"])
    p.add_argument(
        "--pr-threshold",
        type=float,
        default=None,
        help="PR: pixels at or below this fraction of the maximum are dark (default: estimated "
        "per image as the median + 3 robust sigma, which is 0 for a noise-free image)",
    )
    p.add_argument(
        "--pr-dilate", type=int, default=6, help="PR: dilate the lit pixels by N px (default 6)"
    )
    p.add_argument(
        "--curve-iterations",
        type=int,
        default=10,
        help="MART iterations of the quality-against-time curve (default 10)",
    )
    p.add_argument(
        "--no-cross-renderer", action="store_true", help="skip the other renderer's images"
    )
    p.add_argument("--basis", default="point", choices=["point", "box"], help="voxel basis of W")
    p.add_argument(
        "--supersample",
        type=int,
        default=1,
        help="build MART's W on the voxel grid refined K times per axis and sum the result "
        "back (K^3 the memory; default 1, the paper's grid; docs/mart.md)",
    )
    p.add_argument(
        "--weights", metavar="W.npz", help="load W from this file, or build and save it there"
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda ... (default cpu)")
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from lftrain.evaluate import EvalSettings, evaluate
    from lftrain.fit import FitError
    from lftrain.mart import MartSettings

    if Path(args.out).is_file():
        raise _bad(f"--out {args.out} is a file, not a folder")
    import torch

    try:
        dev = torch.device(args.device)
    except RuntimeError:
        raise _bad(f"--device {args.device}: not a torch device (cpu, cuda, cuda:1 ...)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise _bad(f"--device {args.device}: no CUDA device is available here")
    try:
        noise = tuple(float(v) for v in args.noise.split(",") if v.strip())
        common = dict(
            iterations=args.iterations, relax=args.relax, floor=args.floor, init=args.init
        )
        s = EvalSettings(
            split=args.split, per_c=args.per_c, noise_levels=noise, noise_c=args.noise_c,
            noise_samples=args.noise_samples if noise else 0,
            curve_iterations=args.curve_iterations, cross_renderer=not args.no_cross_renderer,
            methods=tuple(m.strip() for m in args.methods.split(",") if m.strip()),
            mart=MartSettings(**common),
            pr_mart=MartSettings(**common, pre_recognition=True, pr_threshold=args.pr_threshold,
                                 pr_dilate_px=args.pr_dilate),
            weights=args.weights or "", basis=args.basis, supersample=args.supersample,
            device=args.device,
        )  # fmt: skip
    except ValueError as exc:  # a number that does not parse, or a ConfigError naming the field
        raise _bad(str(exc)) from None
    try:
        evaluate(args.run, args.data, args.out, s)
    except (FitError, ValueError, OSError) as exc:
        raise _bad(str(exc)) from None
    return 0
