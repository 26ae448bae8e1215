"""``python -m lftrain piv``: the 3-D vector field between two reconstructed volumes
(:mod:`lftrain.piv`; docs/piv.md)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lfsim.camera.grids import VoxelGrid, sensor_shape
from lfsim.camera.optics import Camera
from lfsim.cli.common import option_names
from lfsim.common.settings import ConfigError
from lfsim.data.shards import read_pair
from lftrain.cli.common import (
    BadInput,
    add_image_options,
    check_out,
    file_sha256,
    load_config,
    normalisation_attrs,
    normalisation_from_args,
    parse_device,
    side_path,
)
from lftrain.data.calibrate import check_calibration, load_calibration
from lftrain.data.images import DEFAULT_WHITE_FLOOR, probe_image
from lftrain.data.series import SINGLE_FILE_SUFFIXES, SeriesJob, plan_series, run_series
from lftrain.data.shards import config_from_toml
from lftrain.piv import field as field_module
from lftrain.piv.core import PIVSettings
from lftrain.piv.field import Volume, check_pair, piv, read_field, read_volume
from lftrain.piv.formats import SUFFIXES, parse_formats
from lftrain.piv.series import (
    ENSEMBLE,
    PAIRINGS,
    EnsembleVolumes,
    ensemble_digest,
    ensemble_kept,
    frame_pairs,
    pair_record,
    read_frame_pair,
    shard_pairs,
    side_suffixes,
    write_field_outputs,
    write_statistics,
)
from lftrain.piv.series import summary as series_summary

#: PIVSettings fields -> the options that set them (for messages)
_FLAGS = option_names(
    "window",
    "first_window",
    "overlap",
    "passes",
    "interpolation",
    "median_threshold",
    "predictor_filter",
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
        "reconstructed by --method first, and the pair's dt gives mm/s. A series: --input PAIRS "
        "without --pair (every pair of the shard or folder), or a real camera's frames "
        "(--frames-a/--frames-b, or --frames with --pairing), reconstructed and correlated pair "
        "by pair into the folder --out (one <name>.h5 per pair, and statistics.h5: the ensemble "
        "mean, rms, Reynolds stresses and valid counts); a rerun keeps the finished pairs, "
        "Ctrl-C keeps the whole ones. --format adds NetCDF-4, Tecplot ASCII and MATLAB files "
        "beside every field. Bad input exits with status 2, a failing disk with 1; nothing is "
        "left half-written.",
    )
    p.add_argument("--a", metavar="VOL_A.h5", help="frame A (the first exposure)")
    p.add_argument("--b", metavar="VOL_B.h5", help="frame B, on the same grid")
    p.add_argument(
        "--input",
        metavar="PAIRS",
        help="instead of --a/--b: a pair shard of lfsim render --flow (or its folder); with "
        "--pair one pair, without it every pair (a series: --out is a folder)",
    )
    p.add_argument("--pair", type=int, metavar="ID", help="the pair id in --input")
    g = p.add_argument_group(
        "a real camera's frames (a series; normalised like lftrain reconstruct's images)",
        "TIFF/PNG frames as camera software writes them: two lists paired in natural order "
        "(--frames-a, --frames-b), or one list (--frames) paired by --pairing. Each is a "
        "folder, a quoted glob ('rec/*_a.tif') or a file. Frames are reconstructed by --method "
        "lf-dnn (--run, optionally --calibration) or mart/pr-mart (--config, --weights); --dt "
        "gives mm/s. Outputs are named after frame A's file.",
    )
    g.add_argument("--frames-a", metavar="GLOB", help="the frames A (first exposures)")
    g.add_argument("--frames-b", metavar="GLOB", help="the frames B, one per frame A")
    g.add_argument("--frames", metavar="GLOB", help="one list of frames, paired by --pairing")
    g.add_argument(
        "--pairing",
        choices=PAIRINGS,
        default="pairs",
        help="how --frames pair: pairs (default: 1+2, 3+4, ...: PIVlab's 'pairwise', a "
        "double-frame camera's frames as separate files), sequence (1+2, 2+3, ...: "
        "time-resolved), double (one file per pair: a 2-page TIFF, page 1 frame A, or one "
        "image of twice the sensor's rows, frame A the top half, as DaVis exports double frames)",
    )
    g.add_argument(
        "--calibration", metavar="CAL.json", help="the sub-image grid (lftrain calibrate; lf-dnn)"
    )
    g.add_argument(
        "--config", metavar="CAMERA", help="the camera (mart/pr-mart on frames; a file or a "
        "shipped name)",
    )  # fmt: skip
    add_image_options(p)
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
        "--out",
        required=True,
        metavar="FIELD.h5",
        help="the vector field (docs/piv.md); a series: a folder (DIR/<name>.h5 per pair and "
        "DIR/statistics.h5)",
    )
    p.add_argument(
        "--format",
        default="h5",
        metavar="LIST",
        help="a comma list of h5, netcdf, tecplot, mat (default h5): FIELD.h5 is always "
        "written; each other format goes beside it with its suffix (.nc NetCDF-4 for xarray "
        "and pivpy, .dat Tecplot ASCII, .mat MATLAB); a series writes them per pair and for "
        "statistics.h5",
    )
    p.add_argument(
        "--vti",
        nargs="?",
        const="",
        metavar="FIELD.vti",
        help="also the vectors for ParaView (glyphs, streamlines); bare --vti: beside --out "
        "(a series: <name>.vti per pair)",
    )
    p.add_argument(
        "--png",
        nargs="?",
        const="",
        metavar="SLICES.png",
        help="also x-y slices: a colour map of one component with in-plane arrows; bare --png: "
        "beside --out (a series: <name>.png per pair)",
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
    p.add_argument("--predictor-filter", default="none", choices=["none", "121", "gauss"],
                   help="low-pass the predictor between passes (Schrijer & Scarano 2008): the "
                   "binomial [1,2,1]/4 or a Gaussian of one vector spacing along each axis. Stops "
                   "the random error growing with the passes (noisy uniform flow, 5 passes: 0.11 "
                   "-> 0.06 voxel) at some spatial resolution (3 passes, wavelength 32 voxels: "
                   "response 0.70 -> 0.61). Default none (docs/piv.md)")  # fmt: skip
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
    p.add_argument(
        "--ensemble",
        action="store_true",
        help="a series: also the ensemble correlation (every pass's correlation planes averaged "
        "over the pairs before the peak search: one field of a steady flow from sparse seeding) "
        "into DIR/ensemble.h5 (and its --format files); the volumes are kept in "
        "DIR/.ensemble-volumes/ until it is written",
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


def _settings(args) -> PIVSettings:
    try:
        return PIVSettings(
            window=parse_window(args.window, "--window"),
            first_window=parse_window(args.first_window, "--first-window"),
            overlap=args.overlap,
            passes=args.passes,
            interpolation=args.interpolation,
            median_threshold=args.median_threshold,
            median_eps_vox=args.median_eps,
            outlier_detection=not args.no_validation,
            predictor_filter=None if args.predictor_filter == "none" else args.predictor_filter,
        )
    except ConfigError as exc:  # name the option, not the settings field
        raise BadInput(f"{_FLAGS.get(exc.field, exc.field)}: {exc.message}") from None


def _checker(settings: PIVSettings):
    def check(shape) -> None:
        """A window that does not fit the volume: refused before any work."""
        try:
            settings.schedule(shape)
        except ConfigError as exc:
            raise BadInput(f"{_FLAGS.get(exc.field, exc.field)} {exc.message}") from None

    return check


def _mode(args) -> str:
    """volumes (--a/--b), pair (--input --pair), pairs (--input alone: a series), frames."""
    frames = args.frames is not None or args.frames_a is not None or args.frames_b is not None
    given = [
        name
        for name, on in (
            ("--a/--b", bool(args.a or args.b)),
            ("--input", args.input is not None),
            ("--frames", frames),
        )
        if on
    ]
    if len(given) > 1:
        raise BadInput(f"{' and '.join(given)}: give two volumes, image pairs or frames, not both")
    if args.pair is not None and args.input is None:
        raise BadInput("--pair ID needs --input PAIRS")
    if frames:
        return "frames"
    if args.input is not None:
        return "pair" if args.pair is not None else "pairs"
    if not (args.a and args.b):
        raise BadInput(
            "give --a VOL_A.h5 --b VOL_B.h5, --input PAIRS [--pair ID], or --frames-a/--frames-b"
        )
    return "volumes"


def _check_options(args, mode: str) -> None:
    """Options that do not apply to the mode: refused naming them."""
    if mode in ("pair", "pairs") and args.dt is not None:
        raise BadInput("--dt: an image pair brings its own dt (lfsim render --dt)")
    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0):
        raise BadInput(f"--dt {args.dt}: must be > 0 and finite (seconds between the frames)")
    if mode != "volumes":
        if args.iterations < 0:
            raise BadInput(f"--iterations {args.iterations}: must be >= 0")
        if args.torch_threads < 1:
            raise BadInput(f"--torch-threads {args.torch_threads}: must be >= 1")
    if mode != "frames":
        norm = (
            args.bit_depth is not None or args.dark or args.white
            or args.white_mode != "lens" or args.white_floor != DEFAULT_WHITE_FLOOR
        )  # fmt: skip
        for flag, on in (("--calibration", args.calibration), ("--config", args.config),
                         ("--bit-depth/--dark/--white", norm)):  # fmt: skip
            if on:
                raise BadInput(
                    f"{flag} applies to a camera's frames (--frames-a/--frames-b, --frames)"
                )
    else:
        if args.method == "truth":
            raise BadInput("--method truth: a camera's frames have no particle tables")
        if args.method == "lf-dnn" and args.config:
            raise BadInput("--config: --method lf-dnn takes the camera of --run")
        if args.method != "lf-dnn" and args.calibration:
            raise BadInput(
                f"--calibration applies to --method lf-dnn; {args.method} takes the aligned "
                "camera of --config"
            )
        if args.method != "lf-dnn" and not args.config:
            raise BadInput(f"--method {args.method} on frames needs --config CAMERA")


def _torch_setup(args) -> str:
    device = str(parse_device(args.device))
    if device == "cpu":
        import torch  # heavy: torch

        torch.set_num_threads(args.torch_threads)
    return device


def _warn(vf, log=None) -> None:
    """The correlator's warning about the field (particles per window), one line on stderr."""
    text = field_module.density_warning(vf)
    if text:
        (log or (lambda m: print(m, file=sys.stderr)))(text)


def run(args: argparse.Namespace) -> int:
    mode = _mode(args)
    _check_options(args, mode)
    formats = parse_formats(args.format)
    settings = _settings(args)
    if mode in ("pairs", "frames"):
        return _run_series(args, mode, settings, formats)
    if args.ensemble:
        raise BadInput("--ensemble applies to a series (--input PAIRS without --pair, --frames)")
    inputs = (args.input, args.run, args.weights) if mode == "pair" else (args.a, args.b)
    out = Path(args.out)
    sides = {s: out.with_suffix(s) for s in side_suffixes(formats, False, False)}
    for flag, suffix in (("vti", ".vti"), ("png", ".png")):
        path = side_path(getattr(args, flag), args.out, suffix, f"--{flag}", False)
        if path:
            sides[suffix] = Path(path)
    outs = [("--out", out)] + [(_what(s), p) for s, p in sides.items()]
    for i, (what, path) in enumerate(outs):
        check_out(str(path), what=what, inputs=inputs)
        for other_what, other in outs[:i]:
            if os.path.abspath(path) == os.path.abspath(other):
                raise BadInput(f"{what} {path} is also {other_what}: give each output its own file")
    check = _checker(settings)

    meta: dict = {}
    dt = args.dt
    if mode == "pair":
        from lftrain.piv.pairs import pair_volumes  # heavy: torch (lftrain.methods.registry)

        device = _torch_setup(args)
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
    _warn(vf)
    write_field_outputs(out, vf, sides, png_component=args.png_component, inputs=inputs)
    gz, gy, gx = vf.flags.shape
    n = gx * gy * gz
    wins = " -> ".join(",".join(map(str, w)) for w in vf.windows)
    print(
        f"lftrain piv: {a.source} -> {b.source}: {gx} x {gy} x {gz} vectors (windows {wins}, "
        f"overlap {settings.overlap:g}), {vf.outliers} of {n} replaced "
        f"({100.0 * vf.outliers / n:.1f} %), {_density(vf)}in {vf.seconds:.2f} s -> {args.out}"
        + "".join(f", {p}" for _, p in outs[1:])
    )
    return 0


def _density(vf) -> str:
    """``"N particles per window, "`` for the summary line (the mean of the final windows'
    counts, :func:`lftrain.piv.field.particles_per_window`), or nothing without a count."""
    ppw = vf.particles_per_window
    return "" if ppw is None or ppw.size == 0 else f"{float(np.mean(ppw)):.1f} particles per window, "


def _what(suffix: str) -> str:
    names = {v: k for k, v in SUFFIXES.items()}
    return f"--format {names[suffix]}" if suffix in names else f"--{suffix[1:]}"


# --------------------------------------------------------------------------------------------
# series


def _run_series(args, mode: str, settings: PIVSettings, formats) -> int:
    if Path(args.out).suffix.lower() in SINGLE_FILE_SUFFIXES:
        raise BadInput(
            f"--out {args.out}: a series writes one field per pair and statistics.h5 into a "
            "folder: give a folder name (without .h5)"
        )
    vti = side_path(args.vti, args.out, ".vti", "--vti", True)
    png = side_path(args.png, args.out, ".png", "--png", True)
    check = _checker(settings)
    if mode == "pairs":
        items = shard_pairs(args.input)
        others = (args.input, args.run, args.weights)
    else:
        items = frame_pairs(args.frames_a, args.frames_b, args.frames, args.pairing)
        others = (args.run, args.weights, args.calibration, args.config, args.dark, args.white)
    plan = plan_series([it.path for it in items], args.out, others, stems=[it.stem for it in items])

    def log(message: str) -> None:
        tqdm.write(message, file=sys.stderr)

    options: dict = {
        "command": "lftrain piv",
        "method": args.method,
        "settings": dataclasses.asdict(settings),
    }
    if args.method == "lf-dnn":
        if not args.run:
            raise BadInput("--method lf-dnn needs --run RUN (a trained run or model folder)")
        run = Path(args.run)
        options["checkpoint_sha256"] = file_sha256(run / "best.pt" if run.is_dir() else run)
    if args.method in ("mart", "pr-mart"):
        options["iterations"] = args.iterations
    if mode == "pairs":
        volumes = _pair_volumes(args, items, check, log)
    else:
        volumes, extra = _frame_volumes(args, items, check, log)
        options.update(extra)
        options["dt_s"] = args.dt
    done: dict = {}
    store = EnsembleVolumes(plan.folder) if args.ensemble else None

    def read(i: int, path: Path):
        src = items[i]
        if mode == "pairs":
            pair = read_pair(src.path, src.pair_id)
            return (src, pair), pair_record(src, pair)
        raw_a, raw_b, record = read_frame_pair(src, volumes.norm)
        return (src, (raw_a, raw_b)), record

    def work(path, data, attrs, out, sides) -> str:
        src, payload = data
        a, b, dt, meta = volumes(src, payload)
        vf = piv(a, b, settings, dt)
        vf.meta.update({**meta, **attrs})
        _warn(vf, log)
        write_field_outputs(
            out, vf, sides, png_component=args.png_component, inputs=others, title=src.label
        )
        if store is not None:
            store.save(src.stem, a, b, attrs["source_sha256"] + attrs["options_sha256"])
        n = vf.flags.size
        return f"{src.label}: {vf.outliers} of {n} replaced, {vf.seconds:.1f} s"

    def finish(outputs: list[Path]) -> None:
        done["stats"] = write_statistics(
            plan.folder, outputs, formats, inputs=others, vti=bool(vti)
        )
        if store is not None:
            done["ensemble"] = _ensemble(outputs)

    def _ensemble(outputs: list[Path]) -> str:
        path = plan.folder / ENSEMBLE
        ens_sides = {sfx: path.with_suffix(sfx) for sfx in sides}
        digest = ensemble_digest(outputs)
        if ensemble_kept(path, digest, list(ens_sides.values())):
            return f"kept (same pairs and options) -> {path}"
        dts = []
        for i, out in enumerate(outputs):  # the volumes of pairs kept from before: again
            rec = read_field(out)["attrs"]
            dts.append(float(rec["dt_s"]) if "dt_s" in rec else None)
            tag = str(rec["source_sha256"]) + str(rec["options_sha256"])
            if not store.has(items[i].stem, tag):
                (src, payload), _ = read(i, items[i].path)
                a, b, _, _ = volumes(src, payload)
                store.save(src.stem, a, b, tag)
        vf = field_module.piv_ensemble(store.sequence([it.stem for it in items]), settings, dts[0])
        vf.meta.update({"ensemble_sha256": digest, "method": args.method,
                        "run": str(args.run or "")})  # fmt: skip
        _warn(vf)
        write_field_outputs(path, vf, ens_sides, png_component=args.png_component,
                            inputs=others, title="ensemble")  # fmt: skip
        store.remove()
        return f"{len(outputs)} pairs, {vf.outliers} of {vf.flags.size} replaced -> {path}"

    sides = side_suffixes(formats, bool(vti), bool(png))
    job = SeriesJob(
        "lftrain piv", options, work, "u_vox", sides, read=read, unit="pair", finish=finish
    )
    print(run_series(plan, job))
    print(f"lftrain piv: statistics: {series_summary(done['stats'])}")
    if "ensemble" in done:
        print(f"lftrain piv: ensemble: {done['ensemble']}")
    return 0


def _pair_volumes(args, items, check, log):
    """volumes(src, pair) -> (A, B, dt, meta) of a shard's pairs (the reconstructors kept)."""
    from lftrain.piv.pairs import pair_volumes  # heavy: torch (lftrain.methods.registry)

    device = _torch_setup(args)
    cache: dict = {}
    first = read_pair(items[0].path, items[0].pair_id) if items else None
    if first is not None:  # the window against the grid, before the first pair's work
        cfg = config_from_toml(first["config_toml"], f"{first['path']}: config_toml")
        check(VoxelGrid.from_config(cfg).shape)

    def volumes(src, pair):
        a, b, pair = pair_volumes(
            src.path, src.pair_id, args.method, run=args.run, weights=args.weights,
            device=device, iterations=args.iterations, log=log, pair=pair, cache=cache,
        )  # fmt: skip
        meta = {"input": pair["path"], "pair_id": src.pair_id, "method": args.method,
                "flow": pair["flow"], "run": str(args.run or "")}  # fmt: skip
        return a, b, pair["dt_s"], meta

    return volumes


class _FrameVolumes:
    """volumes(src, (raw A, raw B)) -> (A, B, dt, meta) of a camera's frames: the LF-DNN of
    --run (with --calibration) or MART of --config, set up once; ``norm`` the normalisation."""

    def __init__(self, args, items, check, log):
        from lftrain.lfdnn.checkpoint import load_run_checkpoint  # heavy: torch
        from lftrain.lfdnn.reconstruct import LFDNNReconstructor  # heavy: torch
        from lftrain.methods.registry import Reconstructors  # heavy: torch

        self.args = args
        self.norm = normalisation_from_args(args)
        device = _torch_setup(args)
        cal = None
        if args.method == "lf-dnn":
            ck = load_run_checkpoint(args.run)
            cfg = ck["run"].config
            if args.calibration:
                cal = load_calibration(args.calibration)
                check_calibration(cal, Camera.from_config(cfg), args.calibration)
            self.rec = LFDNNReconstructor(ck, cal, device=device, frame="world")
            self.extra = {"calibration_sha256": file_sha256(args.calibration)}
        else:
            cfg = load_config(args.config)
            self.rec = Reconstructors(
                cfg, VoxelGrid.from_config(cfg), args.config, weights=args.weights,
                device=device, iterations=args.iterations, log=log,
            )  # fmt: skip
            self.extra = {"config_sha256": file_sha256(args.config) if Path(args.config).is_file()
                          else args.config}  # fmt: skip
        self.grid = VoxelGrid.from_config(cfg)
        check(self.grid.shape)
        want = sensor_shape(cal.pixels) if cal else sensor_shape(cfg.sensor.pixels)
        for src in items:  # every header before the first output: format, channels, size
            for path in (src.path, src.path_b):
                shape = probe_image(path) if path is not None and not src.double else None
                if shape is not None and shape != want:
                    raise BadInput(
                        f"{path}: the frame is {shape[0]} x {shape[1]} pixels, the camera's "
                        f"{want[0]} x {want[1]}"
                    )
        self.extra["normalisation"] = self.norm.record()
        self.extra["pairing"] = args.pairing if args.frames else "a/b"

    def __call__(self, src, frames):
        out = []
        for raw, what in zip(frames, ("A", "B"), strict=True):
            where = f"{src.label} frame {what}"
            try:
                if self.args.method == "lf-dnn":
                    r = self.rec(raw)
                    vol, origin, spacing = r.volume, r.origin_mm, r.spacing_mm
                else:
                    vol = self.rec(self.args.method, raw, None)
                    origin, spacing = self.grid.origin, (self.grid.voxel,) * 3
            except ValueError as exc:
                raise BadInput(f"{where}: {exc}") from None
            out.append(Volume(np.asarray(vol, np.float32), tuple(origin), tuple(spacing), where))
        meta = {"input": str(src.path), "frames": src.label, "method": self.args.method,
                "run": str(self.args.run or ""), **normalisation_attrs(self.norm)}  # fmt: skip
        return out[0], out[1], self.args.dt, meta


def _frame_volumes(args, items, check, log):
    v = _FrameVolumes(args, items, check, log)
    return v, v.extra
