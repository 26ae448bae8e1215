"""``python -m lftrain calibrate``: the sub-image grid from a white image (:mod:`lftrain.calibrate`)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from lftrain.cli.common import check_out, load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="measure the sub-image grid (pitch, offset, diameter) from a white image",
        description="Estimate the sub-image centres from a white (uniformly lit) image, e.g. "
        "from 'python -m lfsim white', and write them as JSON for 'lftrain decode "
        "--calibration'. The config gives the lens count and the nominal grid to start from.",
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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from lfsim.optics import Camera
    from lftrain.calibrate import calibrate_white
    from lftrain.decode import SubimageGrid
    from lftrain.images import load_raw

    out = check_out(args.out, inputs=(args.input, args.config))
    cfg = load_config(args.config)
    cam = Camera.from_config(cfg)
    inp = load_raw(args.input, args.sample)  # TIFF/PNG too
    nominal = SubimageGrid.from_camera(cam)
    cal = calibrate_white(inp.raw, nominal, source=inp.description)
    g = cal.grid
    dev = [float(np.max(np.abs(g.centres_px(a) - nominal.centres_px(a)))) for a in (0, 1)]
    cal = dataclasses.replace(
        cal,
        extra={
            "config": str(args.config),
            "geometry_pitch_px": list(nominal.pitch_px),
            "geometry_centre_px": list(nominal.centre_px),
            "geometry_diameter_px": nominal.diameter_px,
            "max_deviation_from_geometry_px": dev,
        },
    )
    cal.save(out)
    print(
        f"lftrain calibrate: {inp.description}: pitch {g.pitch_px[0]:.6f} x {g.pitch_px[1]:.6f} px, "
        f"centre ({g.centre_px[0]:.4f}, {g.centre_px[1]:.4f}) px, diameter {g.diameter_px:.4f} px "
        f"(n_p = {g.views_per_axis}); {cal.lenses_used} lenses, residual rms {cal.residual_rms_px:.4f} px; "
        f"differs from the geometry by up to {max(dev):.4f} px -> {out}"
    )
    rot = max(abs(v) for v in cal.rotation_px_per_lens)
    if rot * max(g.lenses) > 0.05:
        print(
            f"lftrain calibrate: warning: the MLA is rotated by {rot:.2e} px per lens: the decoder's "
            f"axis-aligned grid is off by up to {rot * max(g.lenses) / 2:.3f} px at the corners",
            file=sys.stderr,
        )
    return 0
