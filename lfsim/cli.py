"""Command line: ``python -m lfsim {config,psf,render,inspect} ...``.

Subcommands are thin: parse, call the library, report. Exit status 2 for bad input (config,
arguments), with a message naming the field or file; nothing is written then.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from lfsim.config import Config, ConfigError, load_config, printed_warnings, to_toml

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
    with printed_warnings("lfsim"):
        return load_config(path)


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


def _int_list(text: str, name: str) -> list[int]:
    try:
        values = [int(float(v)) for v in text.split(",") if v.strip()]
    except ValueError:
        raise _BadInput(f"{name}: expected comma-separated integers (got {text!r})") from None
    if any(v < 1 for v in values):
        raise _BadInput(f"{name}: every value must be >= 1 (got {text!r})")
    return values


def _samplers(text: str | None, default: list[str]) -> list[str]:
    from lfsim.render import SAMPLINGS

    if text is None:
        return default
    values = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in values if v not in SAMPLINGS]
    if bad or not values:
        raise _BadInput(f"--sampling: choose from {', '.join(SAMPLINGS)} (got {text!r})")
    return values


def cmd_psf(args: argparse.Namespace) -> int:
    cfg = _load(args.config)
    if args.diameter_um is not None and not (0 <= args.diameter_um <= cfg.mla.pitch_um):
        raise _BadInput(
            f"--diameter-um must lie in [0, {cfg.mla.pitch_um}] (got {args.diameter_um})"
        )
    if not args.flux > 0:
        raise _BadInput(f"--flux must be > 0 (got {args.flux})")
    if (args.point is None) == (not args.sweep):
        raise _BadInput("give either --point X,Y,Z or --sweep")
    diameter_um = cfg.particles.diameter_um if args.diameter_um is None else args.diameter_um
    if args.sweep:
        return _psf_sweep(args, cfg, diameter_um)
    return _psf_point(args, cfg, diameter_um)


def _psf_point(args, cfg, diameter_um: float) -> int:
    import numpy as np

    from lfsim.analytic import render_psf
    from lfsim.optics import Camera

    cam = Camera.from_config(cfg)
    x, y, z = args.point
    if args.renderer == "analytic" and (args.rays is not None or args.sampling is not None):
        raise _BadInput("--rays and --sampling apply to --renderer mitsuba only")
    psf = render_psf(cam, x, y, z, diameter_um * 1e-3, flux=args.flux)
    st = psf.stats
    rays = 0
    if args.renderer == "mitsuba" and psf.image.size:
        from lfsim.analytic import Psf
        from lfsim.psf import comparison_window
        from lfsim.render import DEFAULT_RAYS, DEFAULT_SAMPLING, render_mitsuba
        from lfsim.scene import load_scene

        rays = _int_list(args.rays, "--rays")[0] if args.rays else DEFAULT_RAYS
        sampling = _samplers(args.sampling, [DEFAULT_SAMPLING])[0]
        r0, c0, h, w = comparison_window(psf, cam)
        res = render_mitsuba(
            load_scene(cfg),
            np.array([[x, y, z, diameter_um * 1e-3, args.flux]]),
            rays,
            seed=args.seed,
            sampling=sampling,
            crop=(r0, c0, h, w),
        )
        psf = Psf(res.image, r0, c0, st)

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
            "rays_per_particle": rays,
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
        f"sum {float(psf.image.sum()):.6g} of flux {args.flux:g} -> {args.out}"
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


def _psf_sweep(args, cfg, diameter_um: float) -> int:
    import platform

    from lfsim import psf as psfmod

    if args.png or args.renderer != "analytic":
        raise _BadInput("--png and --renderer apply to --point only (the sweep renders all)")
    try:
        depths = psfmod.parse_range(args.depths)
    except ValueError as exc:
        raise _BadInput(f"--depths: {exc}") from None
    if args.positions:
        try:
            pts = [
                tuple(float(v) for v in p.split(","))
                for p in args.positions.split(";")
                if p.strip()
            ]
            if not pts or any(len(p) != 2 for p in pts):
                raise ValueError
        except ValueError:
            raise _BadInput(
                f"--positions: expected X,Y;X,Y in mm (got {args.positions!r})"
            ) from None
        positions = {f"({x:g}, {y:g})": (x, y) for x, y in pts}
    else:
        positions = dict(psfmod.POSITIONS)
    st = psfmod.SweepSettings(
        depths_mm=depths,
        positions=positions,
        rays=_int_list(args.rays or "256,4096,65536,1048576", "--rays"),
        samplers=_samplers(args.sampling, ["independent", "stratified", "lowdiscrepancy"]),
        image_rays=_int_list(args.image_rays, "--image-rays") if args.image_rays.strip() else [],
        image_concentration=args.image_concentration,
        diameter_mm=diameter_um * 1e-3,
        seed=args.seed,
    )
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _BadInput(f"--out {out}: exists and is not a folder (the sweep writes a folder)")
    from tqdm import tqdm

    bar = tqdm(total=len(depths) * len(positions), unit="psf", desc="psf sweep", file=sys.stderr)
    rows = psfmod.sweep(cfg, st, progress=bar.update)
    bar.close()
    if st.image_rays:
        rows += psfmod.image_pareto(cfg, st, log=lambda m: print(m, file=sys.stderr))
    import mitsuba as mi

    from lfsim.sysinfo import machine_name

    meta = {
        "config": cfg.source,
        "config_toml": to_toml(cfg),
        "machine": machine_name(),
        "platform": platform.platform(),
        "variant": mi.variant(),
        "settings": {
            k: (list(v) if isinstance(v, tuple | list) else v) for k, v in vars(st).items()
        },
        "summary": psfmod.summarise(rows),
    }
    psfmod.write_report(out, rows, meta)
    made = psfmod.figures(out, rows, cfg, st)
    summary = meta["summary"]
    print(
        f"lfsim psf: {len(rows)} rows -> {out}/report.json, report.csv; figures: "
        + ", ".join(p.name for p in made)
    )
    for key, worst in summary["psf_worst_ssim"].items():
        print(
            f"  worst SSIM over depth and position, {key} rays: {worst:.4f}; "
            f"median rel L1 {summary['psf_median_rel_l1'][key]:.4f}"
        )
    return 0


# ---- lfsim render ---------------------------------------------------------------------------


def cmd_render(args: argparse.Namespace) -> int:
    import signal

    from lfsim.dataset import RunError, RunSettings, render_dataset
    from lfsim.noise import NoiseSpec
    from lfsim.render import DEFAULT_RAYS, DEFAULT_SAMPLING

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
    if args.renderer == "analytic" and (args.rays is not None or args.sampling is not None):
        raise _BadInput("--rays and --sampling do not apply to --renderer analytic (it is exact)")
    if args.renderer == "ptracer" and args.sampling is not None:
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
    if not 0 <= args.diffraction_nm <= 2000:
        raise _BadInput(f"--diffraction-nm must lie in [0, 2000] nm (got {args.diffraction_nm})")
    if args.variant is not None and args.renderer == "analytic":
        raise _BadInput("--variant applies to the Mitsuba renderers only")
    cfg = _load(args.config)
    run = RunSettings(
        count=args.count,
        seed=args.seed,
        renderer=args.renderer,
        rays_per_particle=0 if args.renderer == "analytic" else (args.rays or DEFAULT_RAYS),
        sampling=args.sampling
        or (DEFAULT_SAMPLING if args.renderer == "mitsuba" else "independent"),
        concentration_ppm=args.concentration or 0.0,
        samples_per_shard=args.samples_per_shard,
        format=args.format,
        noise=noise.to_text(),
        diffraction_nm=args.diffraction_nm,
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
        help="one particle's PSF into HDF5, or the PSF cross-check sweep (--sweep)",
        description="One point (--point): render one particle's image (its point-spread "
        "function) and write dataset 'psf' (float32 crop of the sensor) with attributes row0, "
        "col0 (the crop's top-left pixel), depth_mm, x_mm, y_mm, diameter_um and where the "
        "light went; a particle of flux 1 sums to 1 when none of its light leaves the sensor. "
        "Sweep (--sweep): depths x lateral positions x (analytic, Mitsuba at a ladder of rays "
        "per particle and samplers), each compared with the analytic PSF (SSIM, relative L1, "
        "flux, peak/centroid offsets, seconds), plus speed against error for a paper-scale "
        "image; writes report.json, report.csv, meta.json and figures into --out DIR.",
    )
    p.add_argument("--config", required=True, metavar="FILE", help="TOML config (see configs/)")
    p.add_argument(
        "--point",
        type=_point,
        metavar="X,Y,Z",
        help="particle position in mm; Z = depth from the focal plane, positive away from the "
        "camera (write --point=-1,0,2 when X is negative)",
    )
    p.add_argument("--sweep", action="store_true", help="the cross-check sweep (see above)")
    p.add_argument(
        "--renderer",
        choices=["analytic", "mitsuba"],
        default="analytic",
        help="with --point: analytic (the exact tracer, default) or mitsuba (--rays, --sampling)",
    )
    p.add_argument(
        "--diameter-um",
        type=float,
        default=None,
        metavar="D",
        help="particle diameter in um (default: the config's; 0 = ideal point)",
    )
    p.add_argument("--flux", type=float, default=1.0, help="flux into the aperture (default 1)")
    p.add_argument(
        "--out", required=True, metavar="PATH", help="FILE.h5 with --point, a folder with --sweep"
    )
    p.add_argument("--png", metavar="FILE.png", help="with --point: also save a picture")
    p.add_argument(
        "--rays",
        default=None,
        metavar="N[,N...]",
        help="rays per particle: one with --point (default 2^14), a ladder with "
        "--sweep (default 256,4096,65536,1048576)",
    )
    p.add_argument(
        "--sampling",
        default=None,
        metavar="S[,S...]",
        help="independent, stratified, lowdiscrepancy: one with --point (default "
        "independent), a list with --sweep (default all three)",
    )
    p.add_argument(
        "--depths",
        default="-10:10:0.5",
        metavar="A:B:STEP",
        help="--sweep depths in mm (default -10:10:0.5) or a comma list",
    )
    p.add_argument(
        "--positions",
        default=None,
        metavar="X,Y;X,Y...",
        help="--sweep lateral positions in mm (default: lens centre, lens edge, lens "
        "corner, field edge)",
    )
    p.add_argument(
        "--image-rays",
        default="256,1024,4096,16384,65536",
        metavar="N[,N...]",
        help="--sweep: ladder for the whole-image speed/error study ('' to skip)",
    )
    p.add_argument("--image-concentration", type=float, default=0.5, metavar="PPM")
    p.add_argument("--seed", type=int, default=0)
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
