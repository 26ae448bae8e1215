"""``python -m lfsim psf``: one particle's PSF into ``psf.h5`` (``--point``), or the PSF
cross-check sweep (``--sweep``); the work is :mod:`lfsim.tools.psf`'s."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from tqdm import tqdm

from lfsim.camera.optics import Camera
from lfsim.cli.common import (
    BadInput,
    add_config_option,
    check_memory,
    check_out_and_png,
    option_names,
    read_config,
)
from lfsim.common.plots import save_psf_png
from lfsim.common.settings import ConfigError
from lfsim.common.units import um_to_mm
from lfsim.renderers.analytic import render_psf
from lfsim.renderers.render import DEFAULT_RAYS, DEFAULT_SAMPLING, SAMPLINGS
from lfsim.tools import psf as psfmod

#: SweepSettings / check_point field -> the option that sets it (for error messages)
OPTION_OF_FIELD = option_names(
    "rays",
    "image_rays",
    "positions",
    "image_concentration",
    "seed",
    "point",
    "diameter_um",
    "flux",
    samplers="--sampling",
    depths_mm="--depths",
    diameter_mm="--diameter-um",
)


def _option_error(exc: ConfigError) -> BadInput:
    return BadInput(f"{OPTION_OF_FIELD.get(exc.field, exc.field)}: {exc.message}")


def point(text: str) -> tuple[float, float, float]:
    """argparse type of --point: X,Y,Z in mm, three finite numbers."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in mm, got {text!r}") from None
    if len(values) != 3 or not all(v == v and abs(v) != float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z in mm, got {text!r}")
    return values  # type: ignore[return-value]


def add_parser(sub) -> None:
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
    add_config_option(p)
    p.add_argument(
        "--point",
        type=point,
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
    p.set_defaults(func=run)


def _int_list(text: str, option: str) -> list[int]:
    try:
        return [int(float(v)) for v in text.split(",") if v.strip()]
    except (ValueError, OverflowError):  # "x", "nan", "inf"
        raise BadInput(f"{option}: expected comma-separated integers (got {text!r})") from None


def _names(text: str | None, default: list[str]) -> list[str]:
    if text is None:
        return default
    return [v.strip() for v in text.split(",") if v.strip()]


def run(args: argparse.Namespace) -> int:
    cfg = read_config(args.config)
    if args.diameter_um is not None and not (0 <= args.diameter_um <= cfg.mla.pitch_um):
        raise BadInput(
            f"--diameter-um must lie in [0, {cfg.mla.pitch_um}] (got {args.diameter_um})"
        )
    if not (math.isfinite(args.flux) and args.flux > 0):
        raise BadInput(f"--flux must be a finite number > 0 (got {args.flux})")
    if (args.point is None) == (not args.sweep):
        raise BadInput("give either --point X,Y,Z or --sweep")
    diameter_um = cfg.particles.diameter_um if args.diameter_um is None else args.diameter_um
    if args.sweep:
        return _sweep(args, cfg, diameter_um)
    return _point(args, cfg, diameter_um)


def _point(args, cfg, diameter_um: float) -> int:
    if args.renderer == "analytic" and (args.rays is not None or args.sampling is not None):
        raise BadInput("--rays and --sampling apply to --renderer mitsuba only")
    given = _int_list(args.rays, "--rays") if args.rays else [DEFAULT_RAYS]
    rays = given[0] if given else 0
    if rays < 1:
        raise BadInput(f"--rays must be >= 1 (got {args.rays!r})")
    sampling = _names(args.sampling, [DEFAULT_SAMPLING])
    if not sampling or sampling[0] not in SAMPLINGS:
        raise BadInput(f"--sampling: choose from {', '.join(SAMPLINGS)} (got {args.sampling!r})")
    x, y, z = args.point
    try:
        psfmod.check_point(
            cfg, x, y, z, um_to_mm(diameter_um), flux=args.flux, rays=rays, seed=args.seed
        )
    except ConfigError as exc:
        raise _option_error(exc) from None
    out = check_out_and_png(args.out, args.png)  # before anything is rendered or written
    if args.renderer == "mitsuba":  # rendered on the whole sensor: a uint64 and two float64 images
        cols, rows = cfg.sensor.pixels
        check_memory(
            3 * 8.0 * rows * cols + 700e6, f"{cfg.source}: a Mitsuba PSF on {rows} x {cols} px"
        )
    psf, rays_used = psfmod.render_point(
        cfg,
        x,
        y,
        z,
        um_to_mm(diameter_um),
        flux=args.flux,
        renderer=args.renderer,
        rays=rays,
        sampling=sampling[0],
        seed=args.seed,
    )
    if args.renderer != "analytic" and psf.image.size:
        cam = Camera.from_config(cfg)
        exact = render_psf(cam, x, y, z, um_to_mm(diameter_um), flux=args.flux)
        outside = psfmod.exact_outside(psf, exact, cam)
        if outside > 1e-6 * args.flux:
            print(
                f"lfsim: warning: {outside / args.flux:.3g} of the flux lands where the exact PSF "
                "is dark (a point on a lens edge or corner: which sub-images take its light is "
                "decided by rounding, differently in the two renderers); the crop and "
                "flux_on_sensor are the rendered image's",
                file=sys.stderr,
            )
    psfmod.write_psf(
        out,
        psf,
        cfg,
        point=(x, y, z),
        diameter_um=diameter_um,
        flux=args.flux,
        renderer=args.renderer,
        rays_per_particle=rays_used,
    )
    if args.png:
        save_psf_png(
            args.png, psf, title=f"PSF at ({x:g}, {y:g}, {z:g}) mm, d = {diameter_um:g} um"
        )
    st = psf.stats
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


def _sweep(args, cfg, diameter_um: float) -> int:
    if args.png or args.renderer != "analytic":
        raise BadInput("--png and --renderer apply to --point only (the sweep renders all)")
    try:
        depths = psfmod.parse_range(args.depths)
    except ValueError as exc:
        raise BadInput(f"--depths: {exc}") from None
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
            raise BadInput(
                f"--positions: expected X,Y;X,Y in mm (got {args.positions!r})"
            ) from None
        positions = {f"({x:g}, {y:g})": (x, y) for x, y in pts}
    else:
        positions = dict(psfmod.POSITIONS)
    st = psfmod.SweepSettings(
        depths_mm=depths,
        positions=positions,
        rays=_int_list(args.rays or "256,4096,65536,1048576", "--rays"),
        samplers=_names(args.sampling, ["independent", "stratified", "lowdiscrepancy"]),
        image_rays=_int_list(args.image_rays, "--image-rays") if args.image_rays.strip() else [],
        image_concentration=args.image_concentration,
        diameter_mm=um_to_mm(diameter_um),
        seed=args.seed,
    )
    try:
        psfmod.check_sweep(cfg, st, "<command line>")
    except ConfigError as exc:
        raise _option_error(exc) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a folder (the sweep writes a folder)")
    bar = tqdm(total=len(depths) * len(positions), unit="psf", desc="psf sweep", file=sys.stderr)
    rows = psfmod.sweep(cfg, st, progress=bar.update)
    bar.close()
    if st.image_rays:
        rows += psfmod.image_pareto(cfg, st, log=lambda m: print(m, file=sys.stderr))
    meta = psfmod.sweep_meta(cfg, st, rows)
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
