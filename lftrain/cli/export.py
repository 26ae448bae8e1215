"""``python -m lftrain export``: a run's best checkpoint as a model folder that ships with the
code (``models/NAME/``: weights, run record and model card; :func:`lftrain.lfdnn.checkpoint.export_model`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lfsim.common.sysinfo import machine_name
from lftrain.cli.common import BadInput


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write a run's best checkpoint as a model folder with its model card",
        description="Write RUN/best.pt as OUT/best.pt (weights, run record and training history "
        "only: loaded with weights_only, at most a few MB for the small preset), OUT/card.json "
        "(the model card: checkpoint sha256, camera, target model, network, the training command, "
        "data seeds, training time and machine, the metrics of an evaluate report) and "
        "OUT/README.md. lftrain reconstruct and evaluate check the card against the checkpoint.",
    )
    p.add_argument("--run", required=True, metavar="RUN", help="a run folder from lftrain fit")
    p.add_argument("--out", required=True, metavar="DIR", help="the model folder (models/NAME)")
    p.add_argument("--name", help="the model's name (default: the folder's)")
    p.add_argument("--command", dest="train_command", default="", help="the command that trained it")
    p.add_argument("--report", metavar="REPORT", help="an lftrain evaluate report folder: its metrics go into the card")
    p.add_argument("--summary", default="", help="one paragraph on what the model is for")
    p.add_argument("--limits", default="", help="what the model does not do (its known limits)")
    p.set_defaults(func=run)


def _training(run: Path) -> dict:
    from lftrain.lfdnn.checkpoint import training_seconds  # heavy: torch

    return {"seconds": round(training_seconds(run), 1), "machine": machine_name()}


def run(args: argparse.Namespace) -> int:
    from lftrain.lfdnn.checkpoint import export_model, load_run_checkpoint  # heavy: torch

    run_dir, out = Path(args.run), Path(args.out)
    if not run_dir.is_dir():
        raise BadInput(f"--run {run_dir}: not a run folder")
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a folder")
    if out.exists() and out.samefile(run_dir):
        raise BadInput(f"--out {out} is the run folder itself (--run): export into another folder")
    ck = load_run_checkpoint(run_dir)
    rec = ck["run"]
    card: dict = {
        "name": args.name or out.name,
        "summary": args.summary,
        "limits": args.limits,
        "command": args.train_command,
        "data": {"source": rec.data, "seed": rec.fit.seed, "split": rec.split.rule,
                 "samples_per_epoch": rec.fit.samples_per_epoch, "symmetries": rec.fit.symmetries},
        "training": _training(run_dir),
    }  # fmt: skip
    if args.report:
        rep_path = Path(args.report) / "report.json"
        try:
            rep = json.loads(rep_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise BadInput(f"--report {rep_path}: {exc}") from None
        if not isinstance(rep, dict):
            raise BadInput(f"--report {rep_path}: must be a JSON object (got {type(rep).__name__})")
        positions = rep.get("positions") or {}
        if not isinstance(positions, dict):
            what = type(positions).__name__
            raise BadInput(f"--report {rep_path}: positions: must be a JSON object (got {what})")
        card["evaluation"] = {"data": rep.get("data"), "machine": rep.get("machine")}
        card["metrics"] = {"results": rep.get("results"), "positions": (rep.get("positions") or {}).get("noise_free")}
        md = (Path(args.report) / "report.md")
        if md.exists():
            try:
                card["metrics_markdown"] = md.read_text(encoding="utf-8")
            except UnicodeDecodeError as exc:
                raise BadInput(f"--report {md}: not UTF-8 text (byte {exc.start})") from None
    path = export_model(run_dir, out, card)
    size = path.stat().st_size
    print(f"lftrain export: {path} ({size / 1e6:.1f} MB), {out / 'card.json'}, {out / 'README.md'}")
    return 0
