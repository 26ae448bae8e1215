"""Command line: ``python -m lfsim {config,psf,render,inspect} ...``.

Subcommands are thin: parse, call the library, report. Exit status 2 for bad input (config,
arguments), with a message naming the field or file; nothing is written then.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from lfsim.config import Config, ConfigError, ConfigWarning, load_config, to_toml

EXIT_BAD_INPUT = 2
_ROOT = Path(__file__).resolve().parents[1]


class _BadInput(Exception):
    """An argument that cannot be used; reported like argparse's own errors."""


def _point(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in mm, got {text!r}") from None
    if len(values) != 3 or not all(v == v and abs(v) != float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z in mm, got {text!r}")
    return values  # type: ignore[return-value]


def _load(path: str) -> Config:
    """Load a config, printing its warnings (f-number mismatch) to stderr."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConfigWarning)
        cfg = load_config(path)
    for w in caught:
        print(f"lfsim: warning: {w.message}", file=sys.stderr)
    return cfg


# ---- lfsim config ---------------------------------------------------------------------------


def cmd_config(args: argparse.Namespace) -> int:
    from lfsim.optics import derived_quantities

    cfg = _load(args.config)
    derived = derived_quantities(cfg)
    if args.json:
        print(json.dumps({"config_toml": to_toml(cfg), "derived": derived}, indent=2))
        return 0
    print(f"# resolved config: {cfg.source}")
    print(to_toml(cfg))
    print("# derived quantities (docs/conventions.md)")
    width = max(len(k) for k in derived)
    for key, value in derived.items():
        if isinstance(value, float):
            text = f"{value:.6g}"
        elif isinstance(value, list):
            text = "  ".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in value)
        else:
            text = str(value)
        print(f"{key:<{width}}  {text}")
    return 0


# ---- lfsim psf ------------------------------------------------------------------------------


def cmd_psf(args: argparse.Namespace) -> int:
    import numpy as np

    from lfsim.analytic import render_psf
    from lfsim.optics import Camera

    cfg = _load(args.config)
    if args.diameter_um is not None and not (0 <= args.diameter_um <= cfg.mla.pitch_um):
        raise _BadInput(
            f"--diameter-um must lie in [0, {cfg.mla.pitch_um}] (got {args.diameter_um})"
        )
    if not args.flux > 0:
        raise _BadInput(f"--flux must be > 0 (got {args.flux})")
    diameter_um = cfg.particles.diameter_um if args.diameter_um is None else args.diameter_um
    cam = Camera.from_config(cfg)
    x, y, z = args.point
    psf = render_psf(cam, x, y, z, diameter_um * 1e-3, flux=args.flux)
    st = psf.stats

    import h5py

    from lfsim.io import atomic_output

    with atomic_output(args.out) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("psf", data=psf.image.astype(np.float32))
        attrs = {
            "row0": psf.row0,
            "col0": psf.col0,
            "x_mm": x,
            "y_mm": y,
            "depth_mm": z,
            "diameter_um": diameter_um,
            "flux": args.flux,
            "flux_on_sensor": st.flux_on_sensor,
            "flux_off_sensor": st.flux_off_sensor,
            "flux_off_mla": st.flux_off_mla,
            "renderer": args.renderer,
            "config_toml": to_toml(cfg),
        }
        f.attrs.update(attrs)
    if args.png:
        from lfsim.plots import save_psf_png

        save_psf_png(
            args.png, psf, title=f"PSF at ({x:g}, {y:g}, {z:g}) mm, d = {diameter_um:g} um"
        )
    h, w = psf.image.shape
    print(
        f"psf {h}x{w} at row0={psf.row0} col0={psf.col0}: {int((psf.image > 1e-12).sum())} lit px, "
        f"sum {st.flux_on_sensor:.6g} of flux {args.flux:g} -> {args.out}"
    )
    if st.flux_on_sensor == 0:
        print(
            "lfsim: warning: no light reaches the sensor (point outside the field of view)",
            file=sys.stderr,
        )
    elif st.lost_fraction > 1e-9:
        print(
            f"lfsim: warning: {100 * st.lost_fraction:.3g} % of the light misses the sensor "
            f"({st.flux_off_sensor:.3g} lands off the sensor, {st.flux_off_mla:.3g} off the MLA)",
            file=sys.stderr,
        )
    return 0


# ---- lfsim render ---------------------------------------------------------------------------


def cmd_render(args: argparse.Namespace) -> int:
    import signal

    from lfsim.dataset import RunError, RunSettings, render_dataset
    from lfsim.noise import NoiseSpec
    from lfsim.render import DEFAULT_RAYS

    if args.count is None or args.count <= 0:
        raise _BadInput(f"--count must be a positive number of samples (got {args.count})")
    if args.samples_per_shard <= 0:
        raise _BadInput(f"--samples-per-shard must be > 0 (got {args.samples_per_shard})")
    if args.workers < 1:
        raise _BadInput(f"--workers must be >= 1 (got {args.workers})")
    if (args.shard_index is None) != (args.num_shards is None):
        raise _BadInput("--shard-index and --num-shards go together")
    num_shards = args.num_shards or 1
    shard_index = args.shard_index or 0
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise _BadInput(
            f"--shard-index must lie in [0, --num-shards) (got {shard_index} of {num_shards})"
        )
    if args.concentration is not None and not args.concentration > 0:
        raise _BadInput(f"--concentration must be > 0 ppm (got {args.concentration})")
    if args.renderer == "analytic" and (args.rays is not None or args.sampling != "independent"):
        raise _BadInput("--rays and --sampling do not apply to --renderer analytic (it is exact)")
    if args.renderer == "ptracer" and args.sampling != "independent":
        raise _BadInput(
            "--sampling applies to --renderer mitsuba only (ptracer uses its own sampler)"
        )
    if args.rays is not None and args.rays < 1:
        raise _BadInput(f"--rays must be >= 1 (got {args.rays})")
    if args.seed < 0:
        raise _BadInput(f"--seed must be >= 0 (got {args.seed})")
    try:
        noise = NoiseSpec.parse(args.noise)
    except ValueError as exc:
        raise _BadInput(f"--noise: {exc}") from None
    if args.variant is not None and args.renderer == "analytic":
        raise _BadInput("--variant applies to the Mitsuba renderers only")
    cfg = _load(args.config)
    run = RunSettings(
        count=args.count,
        seed=args.seed,
        renderer=args.renderer,
        rays_per_particle=0 if args.renderer == "analytic" else (args.rays or DEFAULT_RAYS),
        sampling=args.sampling,
        concentration_ppm=args.concentration or 0.0,
        samples_per_shard=args.samples_per_shard,
        format=args.format,
        noise=noise.to_text(),
    )
    out = Path(args.out) if args.out else Path("data") / (cfg.name or Path(cfg.source).stem)

    def on_term(signum, frame):  # SIGTERM (a scheduler's kill) cleans up like Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    if args.variant:
        from lfsim.mitsuba_env import use_variant

        try:
            use_variant(args.variant)
        except ValueError as exc:
            raise _BadInput(str(exc)) from None
    try:
        rep = render_dataset(
            cfg,
            run,
            out,
            workers=args.workers,
            shard_index=shard_index,
            num_shards=num_shards,
            variant=args.variant,
            progress=not args.quiet,
        )
    except RunError as exc:
        raise _BadInput(str(exc)) from None
    except KeyboardInterrupt:
        print(
            "lfsim render: interrupted; finished shards are kept, run the same command to resume",
            file=sys.stderr,
        )
        return 130
    except OSError as exc:
        print(f"lfsim render: error: {exc.filename or out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(
        f"lfsim render: {len(rep.rendered)} shard(s) rendered ({rep.samples} samples), "
        f"{len(rep.kept)} kept, {len(rep.replaced)} corrupt re-rendered -> {out}"
    )
    return 0


# ---- lfsim inspect --------------------------------------------------------------------------


def cmd_inspect(args: argparse.Namespace) -> int:
    from lfsim.inspect import inspect_path

    return inspect_path(args.path, png=args.png, sample=args.sample)


# ---- parser ---------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lfsim",
        description="Simulate a plenoptic 1.0 (unfocused light-field) camera imaging tracer particles.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "config",
        help="print a config resolved, with every derived quantity",
        description="Validate a config and print it resolved (defaults filled in) with the derived "
        "optics: s_o, s_i, aperture, f-numbers, sub-image pitch and diameter, n_p, lens and "
        "voxel grids, particles per ppm, depth range, defocus blur at the depth limits.",
    )
    p.add_argument("--config", required=True, metavar="FILE", help="TOML config (see configs/)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser(
        "psf",
        help="render the exact PSF of one particle into HDF5",
        description="Render one particle's image (its point-spread function) and write dataset "
        "'psf' (float32 crop of the sensor) with attributes row0, col0 (the crop's top-left "
        "pixel), depth_mm, x_mm, y_mm, diameter_um and where the light went. A particle of "
        "flux 1 sums to 1 when none of its light leaves the sensor.",
    )
    p.add_argument("--config", required=True, metavar="FILE", help="TOML config (see configs/)")
    p.add_argument(
        "--point",
        required=True,
        type=_point,
        metavar="X,Y,Z",
        help="particle position in mm; Z = depth from the focal plane, positive away from the "
        "camera (write --point=-1,0,2 when X is negative)",
    )
    p.add_argument(
        "--renderer",
        choices=["analytic"],
        default="analytic",
        help="analytic: the exact area-integration tracer (default)",
    )
    p.add_argument(
        "--diameter-um",
        type=float,
        default=None,
        metavar="D",
        help="particle diameter in um (default: the config's; 0 = ideal point)",
    )
    p.add_argument("--flux", type=float, default=1.0, help="flux into the aperture (default 1)")
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output HDF5 file")
    p.add_argument("--png", metavar="FILE.png", help="also save a picture of the PSF")
    p.set_defaults(func=cmd_psf)

    p = sub.add_parser(
        "render",
        help="render a dataset of raw light-field images into HDF5/EXR shards",
        description="Render --count random particle fields (concentrations cycling over the "
        "config's list) into OUT/shard-NNNNN.h5 (or .exr), K samples per shard. Resumable: run "
        "the same command again and finished shards are verified and kept, corrupt ones "
        "re-rendered. The same --seed gives the same bytes whatever --workers, batching or "
        "restarts. Split a run over a cluster with --shard-index/--num-shards (docs/render.md).",
    )
    p.add_argument(
        "--config",
        default=str(_ROOT / "configs" / "paper.toml"),
        metavar="FILE",
        help="TOML config (default: configs/paper.toml)",
    )
    p.add_argument("--count", type=int, required=True, help="number of samples (images)")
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
        help="rays per particle for the Mitsuba renderers (default 65536 = 2^16)",
    )
    p.add_argument(
        "--sampling",
        choices=["independent", "stratified"],
        default="independent",
        help="aperture sampling of the mitsuba renderer",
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
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--shard-index", type=int, metavar="I", help="render shards s with s %% n == I")
    p.add_argument("--num-shards", type=int, metavar="N", help="how many ways the run is split")
    p.add_argument(
        "--variant",
        choices=["llvm_ad_mono", "cuda_ad_mono"],
        help="Mitsuba variant (default: cuda_ad_mono when CUDA works, else llvm_ad_mono)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser(
        "inspect",
        help="summarise and verify a shard (or a folder of shards)",
        description="Print a shard's samples, concentrations, particle counts and config, verify "
        "it, and with --png save a picture of one sample (whole raw image and a zoom on a few lenses).",
    )
    p.add_argument("path", metavar="PATH", help="a shard file or a folder of shards")
    p.add_argument("--png", metavar="FILE.png", help="picture of a sample")
    p.add_argument(
        "--sample", type=int, metavar="ID", help="which sample to picture (default: the first)"
    )
    p.set_defaults(func=cmd_inspect)

    from lfsim.white import add_white_parser

    add_white_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"lfsim: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except _BadInput as exc:
        print(f"lfsim {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
