"""``python -m lftrain piv``: the 3-D vector field between two reconstructed volumes
(:mod:`lftrain.piv`; docs/piv.md)."""

from __future__ import annotations

import argparse
import contextlib
import math

from lfsim.cli.common import option_names
from lfsim.common.io import output_file
from lfsim.common.settings import ConfigError
from lftrain.cli.common import BadInput, check_out, parse_device
from lftrain.piv.core import PIVSettings
from lftrain.piv.field import (
    check_pair,
    field_vti_bytes,
    piv,
    read_volume,
    slices_png_bytes,
    write_field,
)

#: PIVSettings fields -> the options that set them (for messages)
_FLAGS = option_names(
    "window",
    "first_window",
    "overlap",
    "passes",
    "interpolation",
    "median_threshold",
    median_eps_vox="--median-eps",
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "piv",
        help="the 3-D velocity field between two reconstructed volumes (cross-correlation)",
        description="Correlate two particle volumes (VOLUME.h5 of lftrain reconstruct: frame A, "
        "frame B) with multi-pass FFT cross-correlation and symmetric window deformation, a "
        "3-point Gaussian sub-voxel fit and the normalised median test, and write FIELD.h5: the "
        "window centres x_mm, y_mm, z_mm, u_vox, v_vox, w_vox (voxels per frame along x, y, z), "
        "with --dt also u_mm_s, v_mm_s, w_mm_s, the peak, the peak ratio and the outlier flags "
        "(docs/piv.md). Windows are x,y,z voxels; the defaults are the paper's 16^3 and 50 % "
        "overlap (3 passes: 32^3 where it fits, then 16^3 twice). With --input PAIRS --pair ID "
        "instead of --a/--b, both frames of an image pair of lfsim render --flow are "
        "reconstructed by --method first, and the pair's dt gives mm/s. Bad input exits with "
        "status 2, a failing disk with 1; nothing is left half-written.",
    )
    p.add_argument("--a", metavar="VOL_A.h5", help="frame A (the first exposure)")
    p.add_argument("--b", metavar="VOL_B.h5", help="frame B, on the same grid")
    p.add_argument(
        "--input",
        metavar="PAIRS",
        help="instead of --a/--b: a pair shard of lfsim render --flow (or its folder), with --pair",
    )
    p.add_argument("--pair", type=int, metavar="ID", help="the pair id in --input")
    p.add_argument(
        "--method",
        default="lf-dnn",
        choices=["lf-dnn", "mart", "pr-mart", "truth"],
        help="how --input's frames become volumes: the LF-DNN of --run (default), MART, PR-MART "
        "(the camera's weight matrix: --weights), or truth (the particle tables as Gaussians of "
        "sigma 0.75 voxel)",
    )
    p.add_argument("--run", metavar="RUN", help="a trained run or model folder (--method lf-dnn)")
    p.add_argument(
        "--weights",
        metavar="W.npz",
        help="MART's weight matrix: loaded when the file exists, else built and saved there",
    )
    p.add_argument(
        "--iterations", type=int, default=5, help="MART iterations (default 5, the paper's)"
    )
    p.add_argument(
        "--device", help="cpu, cuda ... for the reconstruction (default: cuda when available)"
    )
    p.add_argument("--torch-threads", type=int, default=1, metavar="N",
                   help="torch CPU threads for the reconstruction (default 1: on a loaded 2-core "
                   "machine MART was 19x slower with 2; docs/piv.md)")  # fmt: skip
    p.add_argument(
        "--out", required=True, metavar="FIELD.h5", help="the vector field (docs/piv.md)"
    )
    p.add_argument(
        "--vti", metavar="FIELD.vti", help="also the vectors for ParaView (glyphs, streamlines)"
    )
    p.add_argument(
        "--png",
        metavar="SLICES.png",
        help="also x-y slices: a colour map of one component with in-plane arrows",
    )
    p.add_argument("--png-component", default="v", choices=["u", "v", "w", "mag"],
                   help="the colour of --png (default v, the paper's streamwise component)")  # fmt: skip
    p.add_argument("--window", default="16,16,16", metavar="X,Y,Z",
                   help="the final window in voxels, x,y,z (or one number: a cube); default 16,16,16")  # fmt: skip
    p.add_argument("--first-window", metavar="X,Y,Z",
                   help="the first pass's window (default: twice --window where that fits the volume)")  # fmt: skip
    p.add_argument(
        "--overlap", type=float, default=0.5, help="window overlap in [0, 1) (default 0.5)"
    )
    p.add_argument(
        "--passes", type=int, default=3, help="passes (default 3; 1: plain FFT correlation)"
    )
    p.add_argument("--interpolation", default="cubic", choices=["cubic", "quadratic", "linear"],
                   help="B-spline of the volumes in the window deformation (default cubic; quadratic and linear are faster and less accurate: docs/piv.md)")  # fmt: skip
    p.add_argument("--median-threshold", type=float, default=2.0,
                   help="normalised median test threshold (default 2)")  # fmt: skip
    p.add_argument("--median-eps", type=float, default=0.1,
                   help="normalised median test noise level, voxels (default 0.1)")  # fmt: skip
    p.add_argument(
        "--no-validation", action="store_true", help="no outlier detection or replacement"
    )
    p.add_argument(
        "--dt", type=float, metavar="S", help="the time between the frames, s: also mm/s"
    )
    p.set_defaults(func=run)


def parse_window(text: str | None, flag: str):
    """A ``--window``-style option, ``"x,y,z"`` voxels or ``"n"`` for a cube, as a tuple
    (x, y, z); None when not given; anything else exits 2 naming ``flag``."""
    if text is None:
        return None
    parts = [t.strip() for t in text.split(",")]
    try:
        vals = [int(t) for t in parts]
    except ValueError:
        raise BadInput(f"{flag} {text}: not whole voxels x,y,z (e.g. 16,16,32)") from None
    if len(vals) == 1:
        vals = vals * 3
    if len(vals) != 3:
        raise BadInput(f"{flag} {text}: give 3 sizes x,y,z or one for a cube")
    return tuple(vals)


def run(args: argparse.Namespace) -> int:
    pair_mode = args.input is not None or args.pair is not None
    if pair_mode:
        if args.a or args.b:
            raise BadInput(
                "--a/--b and --input/--pair: give two volumes or one image pair, not both"
            )
        if args.input is None or args.pair is None:
            raise BadInput("--input PAIRS and --pair ID go together")
        if args.dt is not None:
            raise BadInput("--dt: an image pair brings its own dt (lfsim render --dt)")
        if args.iterations < 0:
            raise BadInput(f"--iterations {args.iterations}: must be >= 0")
        if args.torch_threads < 1:
            raise BadInput(f"--torch-threads {args.torch_threads}: must be >= 1")
        inputs = (args.input, args.run, args.weights)
    else:
        if not (args.a and args.b):
            raise BadInput("give --a VOL_A.h5 --b VOL_B.h5, or --input PAIRS --pair ID")
        inputs = (args.a, args.b)
    outs = [("--out", args.out), ("--vti", args.vti), ("--png", args.png)]
    outs = [(w, p) for w, p in outs if p]
    for i, (what, path) in enumerate(outs):
        check_out(path, what=what, inputs=inputs)
        for other_what, other in outs[:i]:
            if path == other:
                raise BadInput(f"{what} {path} is also {other_what}: give each output its own file")
    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0):
        raise BadInput(f"--dt {args.dt}: must be > 0 and finite (seconds between the frames)")
    try:
        settings = PIVSettings(
            window=parse_window(args.window, "--window"),
            first_window=parse_window(args.first_window, "--first-window"),
            overlap=args.overlap,
            passes=args.passes,
            interpolation=args.interpolation,
            median_threshold=args.median_threshold,
            median_eps_vox=args.median_eps,
            outlier_detection=not args.no_validation,
        )
    except ConfigError as exc:  # name the option, not the settings field
        raise BadInput(f"{_FLAGS.get(exc.field, exc.field)}: {exc.message}") from None

    def check(shape) -> None:
        """A window that does not fit the volume: refused before any work."""
        try:
            settings.schedule(shape)
        except ConfigError as exc:
            raise BadInput(f"{_FLAGS.get(exc.field, exc.field)} {exc.message}") from None

    meta: dict = {}
    dt = args.dt
    if pair_mode:
        from lftrain.piv.pairs import pair_volumes  # heavy: torch (lftrain.methods.registry)

        device = str(parse_device(args.device))
        if device == "cpu":
            import torch  # heavy: torch

            torch.set_num_threads(args.torch_threads)
        a, b, pair = pair_volumes(
            args.input, args.pair, args.method, run=args.run, weights=args.weights,
            device=device, iterations=args.iterations, check=check,
        )  # fmt: skip
        dt = pair["dt_s"]
        meta = {"input": pair["path"], "pair_id": args.pair, "method": args.method,
                "flow": pair["flow"], "run": str(args.run or "")}  # fmt: skip
    else:
        a = read_volume(args.a, "--a")
        b = read_volume(args.b, "--b")
        check_pair(a, b)
        check(a.data.shape)

    vf = piv(a, b, settings, dt)
    vf.meta.update(meta)
    with contextlib.ExitStack() as stack:
        # the extras are written first and renamed into place after FIELD.h5: all or none
        if args.vti:
            tmp = stack.enter_context(output_file(args.vti, what="--vti", inputs=inputs))
            tmp.write_bytes(field_vti_bytes(vf))
        if args.png:
            tmp = stack.enter_context(output_file(args.png, what="--png", inputs=inputs))
            tmp.write_bytes(slices_png_bytes(vf, args.png_component))
        write_field(args.out, vf, inputs=inputs)
    gz, gy, gx = vf.flags.shape
    n = gx * gy * gz
    wins = " -> ".join(",".join(map(str, w)) for w in vf.windows)
    print(
        f"lftrain piv: {a.source} -> {b.source}: {gx} x {gy} x {gz} vectors (windows {wins}, "
        f"overlap {settings.overlap:g}), {vf.outliers} of {n} replaced "
        f"({100.0 * vf.outliers / n:.1f} %), in {vf.seconds:.2f} s -> {args.out}"
        + "".join(f", {p}" for _, p in outs[1:])
    )
    return 0
