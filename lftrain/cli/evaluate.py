"""``python -m lftrain evaluate``: LF-DNN against MART and PR-MART (:mod:`lftrain.evaluate`), and
with ``--flows PAIRS`` the end-to-end velocimetry of image pairs of known flows through every
method and the 3-D correlator (:mod:`lftrain.piv.evaluate`; docs/piv.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lfsim.cli.common import add_skip_check_options
from lfsim.common.errors import is_environment_error
from lfsim.common.settings import ConfigError
from lfsim.data.noise import PAPER_MU_LEVELS
from lftrain.cli.common import BadInput, parse_device
from lftrain.cli.piv import parse_window
from lftrain.piv.core import PIVSettings


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="compare the LF-DNN with MART and PR-MART on a run's test split",
        description="Reconstruct test-split samples of --data with the run's LF-DNN and with MART "
        "and PR-MART (weight matrix of paper Eq. 2 from the analytic tracer, docs/mart.md); score "
        "Q, recall, ghost rate, precision, ghosts per particle and z extent against C (noise-free) "
        "and against Gaussian noise mu at C = --noise-c; the reprojection residual of every "
        "reconstruction; the LF-DNN on the other renderer's images of the same particles; MART's "
        "quality as its iterations grow. Every method is scored against the same fixed truths "
        "(Gaussian sigma 0.75 voxel, the headline Q; trilinear; Gaussian 0.5 and 1.0), and its "
        "particles are localised and matched to the true ones (recall, precision within 1 and 2 "
        "voxels, lateral and axial bias and RMS, against depth). A run trained on fields "
        "rendered on the fly is evaluated on every sample of --data. Writes REPORT/report.json, "
        "report.md (with a Table 3 of costs), fig11.png, slices.png, quality_time.png and "
        "positions_depth.png.",
    )
    p.add_argument(
        "--run",
        metavar="RUN",
        help="a run folder from lftrain fit (required), or with --flows the LF-DNN's run or model "
        "folder (e.g. models/small)",
    )
    p.add_argument(
        "--data",
        metavar="DIR",
        help="shards of the run's camera: its own data (the test split is used) or any other "
        "(a run trained on the fly: every sample)",
    )
    p.add_argument("--out", required=True, metavar="REPORT", help="report folder")
    f = p.add_argument_group(
        "velocimetry (--flows)",
        "With --flows instead of --data: image pairs of known flows (lfsim render --flow SPEC "
        "--dt S) through every method (truth volumes, LF-DNN, MART, PR-MART) and the 3-D "
        "correlator; the errors of u, v, w (bias, RMS, voxels) against the analytic flow at the "
        "vector positions (the centred displacement over dt), flagged and outlier shares, the "
        "paper's eps (Eq. 12, streamwise, as a mean), per concentration and noise level, and "
        "the mean field over each input's pairs (the cylinder wake of Fig. 14-16). Writes "
        "REPORT/report.json, report.md, pairs.csv, summary.csv, mean_fields.h5 and figures "
        "(docs/piv.md). Applies there: --run, --out, --methods (default "
        "truth,lf-dnn,mart,pr-mart), --noise (default none), --noise-c, --noise-samples (pairs "
        "per noise level), --iterations, --weights, --device.",
    )
    f.add_argument(
        "--flows",
        action="append",
        metavar="PAIRS",
        help="a pair shard or folder of lfsim render --flow (repeat for several inputs: "
        "flows, speeds, concentrations; one camera)",
    )
    f.add_argument(
        "--pairs", type=int, metavar="N", help="at most N pairs of each input (default all)"
    )
    f.add_argument("--window", default="8,8,16", metavar="X,Y,Z",
                   help="the final window in voxels (default 8,8,16: sized for the small camera's "
                   "25 x 25 x 71 voxels, longer in depth against the elongation; 16 is the paper's)")  # fmt: skip
    f.add_argument("--first-window", metavar="X,Y,Z",
                   help="the first pass's window (default twice --window where it fits)")  # fmt: skip
    f.add_argument("--overlap", type=float, default=0.5, help="window overlap (default 0.5)")
    f.add_argument("--passes", type=int, default=3, help="correlator passes (default 3)")
    f.add_argument("--torch-threads", type=int, default=1,
                   help="torch CPU threads for the reconstructions (default 1: on a loaded "
                   "2-core machine MART's many small products were 4-20x slower with 2)")  # fmt: skip
    f.add_argument("--outlier-vox", type=float, default=1.0,
                   help="a vector further than this from the truth is an outlier (default 1 voxel)")  # fmt: skip
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--per-c", type=int, default=2, help="samples per concentration (default 2)")
    p.add_argument(
        "--noise",
        metavar="MU,...",
        help="noise levels mu (default the paper's, "
        + ",".join(f"{mu:g}" for mu in PAPER_MU_LEVELS)
        + "; with --flows none); '' for none",
    )
    p.add_argument("--noise-c", type=float, default=0.5, help="C of the noise study (default 0.5)")
    p.add_argument(
        "--noise-samples", type=int, default=2, help="samples per noise level (default 2)"
    )
    p.add_argument(
        "--methods",
        help="any of lf-dnn,mart,pr-mart (default all three); with --flows any of "
        "truth,lf-dnn,mart,pr-mart (default all four)",
    )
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
    add_skip_check_options(
        p,
        memory="build MART's weight matrix even when its estimate exceeds the memory available "
        "(by default such a run is refused up front, with the estimate in GB)",
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda ... (default cpu)")
    p.add_argument(
        "--radii",
        default="2,1",
        metavar="R,...",
        help="matching radii in voxels (Euclidean) of the position metrics; errors of the pairs "
        "within the first (default 2,1)",
    )
    p.add_argument(
        "--expect-target",
        default="",
        metavar="MODEL",
        help="refuse a run not trained against this target model (trilinear, box, gaussian-0.75 ...)",
    )
    p.set_defaults(func=run)


#: EvalSettings fields -> the options that set them (for messages)
_FLAGS = {
    "noise_levels": "--noise", "mart.iterations": "--iterations", "pr_mart.iterations": "--iterations",
    "mart.relax": "--relax", "pr_mart.relax": "--relax", "mart.floor": "--floor",
    "pr_mart.floor": "--floor", "mart.init": "--init", "pr_mart.init": "--init",
    "pr_mart.pr_threshold": "--pr-threshold", "pr_mart.pr_dilate_px": "--pr-dilate",
    "pr_dilate_px": "--pr-dilate",
}  # fmt: skip


def _floats(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise BadInput(f"{flag} {text}: not a comma-separated list of numbers") from None


def run(args: argparse.Namespace) -> int:
    # heavy: torch
    from lftrain.methods.mart import MartSettings
    from lftrain.methods.registry import method_name

    if args.flows:
        return _run_flows(args)
    if not args.run or not args.data:
        raise BadInput("give --run RUN and --data DIR (or --flows PAIRS for the velocimetry)")
    if args.methods is None:
        args.methods = "lf-dnn,mart,pr-mart"
    if args.noise is None:
        args.noise = ",".join(f"{mu:g}" for mu in PAPER_MU_LEVELS)
    from lftrain.evaluate import EvalSettings, evaluate  # heavy: torch

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise BadInput(f"--out {args.out} is a file, not a folder")
    for what, given in (("--run", args.run), ("--data", args.data)):
        if Path(args.out).exists() and Path(given).exists() and Path(args.out).samefile(given):
            raise BadInput(f"--out {args.out} is the command's own input ({what}): write elsewhere")
    parse_device(args.device)
    noise = _floats(args.noise, "--noise")
    radii = _floats(args.radii, "--radii")
    try:
        common = dict(
            iterations=args.iterations, relax=args.relax, floor=args.floor, init=args.init
        )
        s = EvalSettings(
            split=args.split, per_c=args.per_c, noise_levels=noise, noise_c=args.noise_c,
            noise_samples=args.noise_samples if noise else 0,
            curve_iterations=args.curve_iterations, cross_renderer=not args.no_cross_renderer,
            methods=tuple(method_name(m) for m in args.methods.split(",") if m.strip()),
            mart=MartSettings(**common),
            pr_mart=MartSettings(**common, pre_recognition=True, pr_threshold=args.pr_threshold,
                                 pr_dilate_px=args.pr_dilate),
            weights=args.weights or "", basis=args.basis, supersample=args.supersample,
            device=args.device, expect_target=args.expect_target, radii=radii,
            memory_check=not args.no_memory_check,
        )  # fmt: skip
    except ConfigError as exc:  # name the option, not the settings field
        flag = _FLAGS.get(exc.field, "--" + exc.field.replace("_", "-"))
        raise BadInput(f"{flag}: {exc.message}") from None

    try:
        evaluate(args.run, args.data, args.out, s)
    except ValueError as exc:  # bad input (a mismatched run, a memory estimate): nothing written
        if is_environment_error(exc):
            raise
        raise BadInput(str(exc)) from None
    return 0


#: FlowEvalSettings / PIVSettings fields -> the options that set them (for messages)
_FLOW_FLAGS = {
    "methods": "--methods", "noise_levels": "--noise", "noise_c": "--noise-c",
    "noise_pairs": "--noise-samples", "max_pairs": "--pairs", "outlier_vox": "--outlier-vox",
    "iterations": "--iterations", "window": "--window", "first_window": "--first-window",
    "overlap": "--overlap", "passes": "--passes", "torch_threads": "--torch-threads",
}  # fmt: skip


def _run_flows(args: argparse.Namespace) -> int:
    """``lftrain evaluate --flows PAIRS ...`` (:func:`lftrain.piv.evaluate.evaluate_flows`)."""
    # heavy: torch
    from lftrain.methods.registry import method_name
    from lftrain.piv.evaluate import FlowEvalSettings, evaluate_flows

    if args.data:
        raise BadInput("--data and --flows: give particle shards or image pairs, not both")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {args.out} is a file, not a folder")
    for what, given in [("--flows", f) for f in args.flows] + [("--run", args.run),
                                                               ("--weights", args.weights)]:  # fmt: skip
        if given and out.exists() and Path(given).exists() and out.samefile(given):
            raise BadInput(f"--out {args.out} is the command's own input ({what}): write elsewhere")
    device = str(parse_device(args.device))
    methods = tuple(
        method_name(m) for m in (args.methods or "truth,lf-dnn,mart,pr-mart").split(",") if m.strip()
    )
    noise = _floats(args.noise or "", "--noise")
    try:
        piv = PIVSettings(
            window=parse_window(args.window, "--window"),
            first_window=parse_window(args.first_window, "--first-window"),
            overlap=args.overlap,
            passes=args.passes,
        )
        s = FlowEvalSettings(
            methods=methods, piv=piv, noise_levels=noise, noise_c=args.noise_c,
            noise_pairs=args.noise_samples if noise else 0, max_pairs=args.pairs,
            outlier_vox=args.outlier_vox, iterations=args.iterations, run=args.run,
            weights=args.weights, device=device, torch_threads=args.torch_threads,
        )  # fmt: skip
    except ConfigError as exc:  # name the option, not the settings field
        raise BadInput(f"{_FLOW_FLAGS.get(exc.field, exc.field)}: {exc.message}") from None
    if "lf-dnn" in methods and not args.run:
        raise BadInput("--methods lf-dnn needs --run RUN (e.g. models/small)")
    report = evaluate_flows(args.flows, out, s)
    print(f"lftrain evaluate --flows: {sum(i['pairs'] for i in report['inputs'])} pairs of "
          f"{len(report['inputs'])} input(s), {len(methods)} method(s), in "
          f"{report['seconds']:.0f} s -> {out}/report.md")  # fmt: skip
    return 0
