"""``python -m lfsim render``: a dataset of raw light-field images into shards
(:func:`lfsim.data.dataset.render_dataset`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lfsim.cli.common import (
    DEFAULT_CONFIG,
    BadInput,
    add_skip_check_options,
    option_names,
    read_config,
)
from lfsim.common.errors import Terminated
from lfsim.common.names import check_plain_name
from lfsim.common.settings import ConfigError
from lfsim.data.dataset import RunError, RunSettings, render_dataset
from lfsim.fields import flows
from lfsim.renderers.mitsuba_env import use_variant
from lfsim.renderers.render import DEFAULT_RAYS, DEFAULT_SAMPLING

#: RunSettings field -> the option that sets it: the one map from a settings error to an option
OPTION_OF_FIELD = option_names(
    "count",
    "seed",
    "renderer",
    "sampling",
    "samples_per_shard",
    "format",
    "noise",
    "diffraction_nm",
    "flow",
    rays_per_particle="--rays",
    concentration_ppm="--concentration",
    dt_s="--dt",
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "render",
        help="render a dataset of raw light-field images into HDF5/EXR shards",
        description="Render --count random particle fields (concentrations cycling over the "
        "config's list) into OUT/shard-NNNNN.h5 (or .exr), K samples per shard; with --flow "
        "and --dt, --count image pairs of a known flow (frame B = frame A's particles moved by "
        "the flow over dt; docs/flows.md), K pairs per shard. Resumable: run "
        "the same command again and finished shards are verified and kept, corrupt ones "
        "re-rendered. The same --seed gives the same bytes whatever --workers, batching or "
        "restarts. Split a run over a cluster with --shard-index/--num-shards (docs/render.md). "
        "One render at a time writes into an --out (a lock), and every file named like a shard "
        "there must belong to this run (its seed, config, renderer, ...) and lie within --count, "
        "or the render refuses, naming it, and deletes nothing. Exit status: 0 done, 1 the "
        "environment failed (disk full, permission; the message names the file), 2 refused "
        "before writing anything (a bad option or config, too little memory or disk: see "
        "--no-memory-check, --no-space-check), 130/143 stopped by Ctrl-C/SIGTERM: finished "
        "shards stay whole, run the same command to resume (docs/reliability.md).",
    )
    p.add_argument(
        "--config",
        default=DEFAULT_CONFIG,
        metavar="FILE",
        help="TOML config (default: configs/paper.toml)",
    )
    p.add_argument(
        "--count",
        type=int,
        required=True,
        help="number of samples (images); with --flow, of image pairs (2 samples each)",
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: data/<config name>)")
    p.add_argument(
        "--renderer",
        choices=["mitsuba", "ptracer", "analytic"],
        default="mitsuba",
        help="mitsuba: batched forward light tracing (default); ptracer: Mitsuba's "
        "particle tracer (cross-check); analytic: the exact expectation",
    )
    p.add_argument(
        "--rays",
        type=int,
        metavar="N",
        help="rays per particle for the Mitsuba renderers (default 16384 = 2^14; docs/psf.md)",
    )
    p.add_argument(
        "--sampling",
        choices=["independent", "stratified", "lowdiscrepancy"],
        default=None,
        help="aperture sampling of the mitsuba renderer (default lowdiscrepancy; docs/psf.md "
        "compares them)",
    )
    p.add_argument("--seed", type=int, default=0, help="master seed of the run (default 0)")
    p.add_argument(
        "--concentration",
        type=float,
        metavar="PPM",
        help="fix the concentration instead of cycling over the config's list",
    )
    p.add_argument("--samples-per-shard", type=int, default=100, metavar="K")
    p.add_argument("--format", choices=["hdf5", "exr"], default="hdf5")
    p.add_argument(
        "--noise",
        default="none",
        metavar="SPEC",
        help="bake noise into the images: none (default), gaussian:MU, or "
        "camera[:key=value,...] (docs/shards.md)",
    )
    p.add_argument(
        "--diffraction-nm",
        type=float,
        default=0.0,
        metavar="LAMBDA",
        help="add microlens diffraction at this wavelength (e.g. 532; default 0: geometric "
        "optics only; docs/psf.md measures what it changes)",
    )
    p.add_argument(
        "--flow",
        metavar="SPEC",
        help="render image pairs of this known flow: NAME[:key=value,...] (uniform, rotation, "
        "lamb-oseen, burgers, hill, abc, cylinder; e.g. lamb-oseen:gamma_mm2_s=800,rc_mm=1.5), "
        "or a TOML file with a [flow] table (name = ..., parameters); mm and mm/s "
        "(docs/flows.md). --count and --samples-per-shard then count pairs: pair p is samples "
        "2p (frame A) and 2p+1 (frame B, the particles advected over --dt); needs --dt",
    )
    p.add_argument(
        "--dt",
        type=float,
        metavar="SECONDS",
        help="time between the two frames of a pair (s, > 0; with --flow)",
    )
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--shard-index", type=int, metavar="I", help="render shards s with s %% n == I")
    p.add_argument("--num-shards", type=int, metavar="N", help="how many ways the run is split")
    p.add_argument(
        "--variant",
        choices=["llvm_ad_mono", "cuda_ad_mono"],
        help="Mitsuba variant (default: cuda_ad_mono when CUDA works, else llvm_ad_mono)",
    )
    add_skip_check_options(
        p,
        space="render even when the shards still to render look larger than the free space of "
        "--out (the estimate: the size per sample of the shards kept, else a lower bound; a "
        "full disk then stops the run with exit status 1, finished shards whole)",
        memory="render even when --workers x the memory a worker needs (a whole shard of "
        "--samples-per-shard images, in memory before it is written) exceeds the available memory",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run_settings(args: argparse.Namespace):
    """The :class:`lfsim.data.dataset.RunSettings` of the command line, validated; a bad value is a
    :class:`BadInput` naming its option."""
    # options given where they do nothing (the settings hold a value either way)
    if args.renderer == "analytic" and (args.rays is not None or args.sampling is not None):
        raise BadInput("--rays and --sampling do not apply to --renderer analytic (it is exact)")
    if args.renderer == "ptracer" and args.sampling is not None:
        raise BadInput(
            "--sampling applies to --renderer mitsuba only (ptracer uses its own sampler)"
        )
    # 0 is how the settings say "cycle over the config's list": a given concentration is > 0
    if args.concentration is not None and not args.concentration > 0:
        raise BadInput(f"--concentration must be > 0 ppm (got {args.concentration})")
    if (args.flow is None) != (args.dt is None):
        raise BadInput(
            "--dt needs --flow (the flow the particles move with)"
            if args.flow is None
            else "--flow needs --dt (the time between the frames of a pair, s)"
        )
    flow = "none"
    if args.flow is not None:
        flow = _flow_spec(args.flow)
    default_rays = 0 if args.renderer == "analytic" else DEFAULT_RAYS
    settings = RunSettings(
        count=args.count,
        seed=args.seed,
        renderer=args.renderer,
        rays_per_particle=default_rays if args.rays is None else args.rays,
        sampling=args.sampling
        or (DEFAULT_SAMPLING if args.renderer == "mitsuba" else "independent"),
        concentration_ppm=args.concentration or 0.0,
        samples_per_shard=args.samples_per_shard,
        format=args.format,
        noise=args.noise,
        diffraction_nm=args.diffraction_nm,
        flow=flow,
        dt_s=0.0 if args.dt is None else args.dt,
    )
    try:
        settings.validate("<command line>")
    except ConfigError as exc:
        raise BadInput(f"{OPTION_OF_FIELD[exc.field]} {exc.message}") from None
    return settings.resolved()


def _flow_spec(text: str) -> str:
    """The canonical spec of ``--flow``: a spec, or a TOML file with a [flow] table."""
    try:
        if text.endswith(".toml"):
            flow = flows.load_flow(text)
        else:
            flow = flows.parse_flow(text, "--flow")
    except ConfigError as exc:
        where = "" if exc.source == "--flow" else f"{exc.source}: "
        raise BadInput(f"--flow {where}{exc.field}: {exc.message}") from None
    return flows.flow_to_text(flow)


def run(args: argparse.Namespace) -> int:
    settings = run_settings(args)
    if args.workers < 1:
        raise BadInput(f"--workers must be >= 1 (got {args.workers})")
    if (args.shard_index is None) != (args.num_shards is None):
        raise BadInput("--shard-index and --num-shards go together")
    num_shards = 1 if args.num_shards is None else args.num_shards
    shard_index = 0 if args.shard_index is None else args.shard_index
    if num_shards < 1:
        raise BadInput(f"--num-shards must be >= 1 (got {num_shards})")
    if not 0 <= shard_index < num_shards:
        raise BadInput(
            f"--shard-index must lie in [0, --num-shards) (got {shard_index} of {num_shards})"
        )
    if args.variant is not None and args.renderer == "analytic":
        raise BadInput("--variant applies to the Mitsuba renderers only")
    cfg = read_config(args.config)
    if args.out:
        out = Path(args.out)
    else:  # data/<the camera's name>: a name that is not one folder entry would land elsewhere
        name = cfg.name or Path(cfg.source).stem
        out = Path("data") / check_plain_name(name, f"--config {args.config}: name", "give --out")
    if args.variant:
        try:
            use_variant(args.variant)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    try:
        rep = render_dataset(
            cfg,
            settings,
            out,
            workers=args.workers,
            shard_index=shard_index,
            num_shards=num_shards,
            variant=args.variant,
            progress=not args.quiet,
            check_space=not args.no_space_check,
            check_memory=not args.no_memory_check,
        )
    except RunError as exc:
        raise BadInput(str(exc)) from None
    except (KeyboardInterrupt, Terminated):
        print(
            "lfsim render: stopped; finished shards are kept whole, run the same command to resume",
            file=sys.stderr,
        )
        raise  # lfsim.common.errors.run_command: exit status 130 (SIGINT) or 143 (SIGTERM)
    what = f"{rep.samples} samples" + (
        f", {rep.samples // 2} pairs of {settings.flow.split(':')[0]}" if settings.pairs else ""
    )
    print(
        f"lfsim render: {len(rep.rendered)} shard(s) rendered ({what}), "
        f"{len(rep.kept)} kept, {len(rep.replaced)} damaged or incomplete re-rendered -> {out}"
    )
    return 0
