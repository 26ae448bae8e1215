"""``python -m lftrain calibrate``: the sub-image grid from a white image (:mod:`lftrain.data.calibrate`)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from lfsim.camera.optics import Camera
from lftrain.cli.common import check_out, load_config
from lftrain.data.calibrate import calibrate_white
from lftrain.data.decode import SubimageGrid
from lftrain.data.images import load_raw


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="measure the sub-image lattice (rotation, pitch, offset, diameter) from a white image",
        description="Estimate every lens's sub-image centre from a white (uniformly lit) image, "
        "e.g. from 'python -m lfsim white' or a photo of a diffuser: the MLA's rotated, shifted "
        "lattice (and a residual field where it helps), robust to vignetting, noise, hot and "
        "dead pixels and dark lenses; written as JSON (version 2, docs/calibration.md) for "
        "'lftrain decode --calibration'. The config gives the lens count and the nominal grid to "
        "start from (pitch within 8 %, centre within half a pitch). Exit status 2 when the image "
        "is not a white image of this camera (named, nothing written).",
    )
    p.add_argument(
        "--input",
        required=True,
        metavar="WHITE.h5",
        help="HDF5 with a root 'raw' (or a shard), or an 8/16-bit grey TIFF/PNG as the camera "
        "wrote it (docs/images.md)",
    )
    p.add_argument("--sample", type=int, metavar="ID", help="sample id, when the input is a shard")
    p.add_argument("--config", required=True, metavar="FILE", help="TOML config of the camera")
    p.add_argument("--out", required=True, metavar="CAL.json", help="output JSON file")
    p.add_argument(
        "--residual-field",
        choices=("auto", "on", "off"),
        default="auto",
        help="a smooth per-lens correction on top of the rotated lattice (lens distortion): "
        "kept where an F-test finds it and it moves a lens by >= 0.01 px (auto, default), "
        "always, or never (docs/calibration.md)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = check_out(args.out, inputs=(args.input, args.config))
    cfg = load_config(args.config)
    cam = Camera.from_config(cfg)
    inp = load_raw(args.input, args.sample)  # TIFF/PNG too
    nominal = SubimageGrid.from_camera(cam)
    cal = calibrate_white(
        inp.raw,
        nominal,
        source=inp.description,
        residual_field=args.residual_field,
        progress=sys.stderr.isatty(),
    )
    g = cal.grid
    diff = g.lens_centres_px() - nominal.lens_centres_px()
    dev = [float(np.max(np.abs(diff[..., a]))) for a in (0, 1)]
    worst = float(np.max(np.hypot(diff[..., 0], diff[..., 1])))
    # the central lens's offset from the sensor's centre, and the MLA offset it implies
    offset_px = [g.centre_px[a] - (g.pixels[a] - 1) / 2 for a in (0, 1)]
    to_um = 1e3 * cam.pixel * cam.image_distance / (cam.image_distance + cam.mla_distance)
    cal = dataclasses.replace(
        cal,
        extra={
            "config": str(args.config),
            "geometry_pitch_px": list(nominal.pitch_px),
            "geometry_centre_px": list(nominal.centre_px),
            "geometry_rotation_deg": nominal.rotation_deg,
            "geometry_diameter_px": nominal.diameter_px,
            "offset_px": offset_px,
            "mla_offset_um": [v * to_um for v in offset_px],
            "max_deviation_from_geometry_px": dev,
            "max_distance_from_geometry_px": worst,
        },
    )
    cal.save(out)
    field = "a residual field" if cal.residual_field is not None else "no residual field"
    print(
        f"lftrain calibrate: {inp.description}: rotation {g.rotation_deg:+.4f} deg, pitch "
        f"{g.pitch_px[0]:.6f} x {g.pitch_px[1]:.6f} px, centre ({g.centre_px[0]:.4f}, "
        f"{g.centre_px[1]:.4f}) px = offset ({offset_px[0]:+.4f}, {offset_px[1]:+.4f}) px from the "
        f"sensor's centre (MLA offset {offset_px[0] * to_um:+.2f}, {offset_px[1] * to_um:+.2f} um), "
        f"diameter {g.diameter_px:.4f} px (n_p = {g.views_per_axis}), {field}; "
        f"{cal.lenses_used} lenses used ({_excluded(cal)}), residual rms "
        f"{cal.residual_rms_px:.4f} px, max {cal.residual_max_px:.4f} px; the centres differ from "
        f"the geometry by up to {worst:.4f} px -> {out}"
    )
    return 0


def _excluded(cal) -> str:
    parts = [f"{n} {why.replace('_', ' ')}" for why, n in cal.excluded().items() if n]
    return "none excluded" if not parts else "excluded: " + ", ".join(parts)
