"""``python -m lfsim white``: the exact white image of a camera (:mod:`lfsim.tools.white`)."""

from __future__ import annotations

import argparse

from lfsim.camera.optics import Camera
from lfsim.cli.common import add_config_option, check_memory, check_out_and_png, read_config
from lfsim.common.plots import save_white_png
from lfsim.tools.white import white_image, white_memory_bytes, write_white


def add_parser(sub) -> None:
    p = sub.add_parser(
        "white",
        help="render the exact white (uniformly lit) image of a camera, for calibration",
        description="Render the image of a uniformly lit object: every lens's sub-image is the "
        "main-lens aperture's image, a disc of diameter D s_mu / s_i centred on the sub-image "
        "centre (averaged over the lens cell), cut by the sensor's edge. Writes dataset 'raw' "
        "(float32, rows x cols, 1 = a fully lit pixel) at the root of an HDF5 file, for "
        "'python -m lftrain calibrate'.",
    )
    add_config_option(p)
    p.add_argument("--out", required=True, metavar="WHITE.h5", help="output HDF5 file")
    p.add_argument(
        "--sharp",
        action="store_true",
        help="the sharp aperture disc, without the lens cell's 0.07 px smear of the rim",
    )
    p.add_argument("--png", metavar="FILE.png", help="also save a picture")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = read_config(args.config)
    out = check_out_and_png(args.out, args.png)
    cam = Camera.from_config(cfg)
    check_memory(
        white_memory_bytes(cam),
        f"{cfg.source}: a white image of {cam.pixels[1]} x {cam.pixels[0]} px",
    )
    raw, scale = white_image(cam, lens_cell=not args.sharp)
    write_white(out, cfg, raw, scale, lens_cell=not args.sharp)
    if args.png:
        save_white_png(args.png, raw)
    print(
        f"white image {raw.shape[0]}x{raw.shape[1]}: sub-images {cam.subimage_diameter / cam.pixel:.4f} px "
        f"across on a {cam.subimage_pitch / cam.pixel:.4f} px pitch, mean {float(raw.mean()):.4f} -> {out}"
    )
    return 0
