"""``python -m lftrain decode``: a raw image -> sub-aperture views (VIEWS.h5, :func:`lftrain.decode.save_views`)."""

from __future__ import annotations

import argparse
import contextlib

from lftrain.cli.common import BadInput, check_out, config_from_text, load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "decode",
        help="decode a raw light-field image into sub-aperture views (HDF5)",
        description="Decode a raw image into n_p x n_p sub-aperture images (paper Eq. 7-8), "
        "cropped to the lenses the volume images onto, by bilinear interpolation at the exact "
        "sub-image centres. Writes datasets 'views' (float32, views x rows x cols), 'uv' "
        "(views x 2: each view's offset from the sub-image centre in px, x then y), "
        "'aperture_mm' (the main-lens aperture point each view sees), 'lens_x', 'lens_y'.",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML config (default: the one embedded in the input shard)",
    )
    p.add_argument(
        "--input",
        required=True,
        metavar="RAW",
        help="an HDF5 or EXR shard (pick the sample with --sample), or an HDF5 file with a 2-D "
        "dataset 'raw' at its root",
    )
    p.add_argument("--sample", type=int, metavar="ID", help="sample id in a shard")
    p.add_argument("--out", required=True, metavar="VIEWS.h5", help="output HDF5 file")
    p.add_argument(
        "--calibration",
        metavar="CAL.json",
        help="sub-image grid from 'lftrain calibrate' instead of the geometry",
    )
    p.add_argument(
        "--views",
        choices=["all", "aperture"],
        default="all",
        help="all n_p^2 views (default) or those inside the sub-image disc",
    )
    p.add_argument(
        "--orientation",
        choices=["sensor", "object"],
        default="sensor",
        help="sensor: the raw image's axes (default); object: flipped to object space (M < 0), "
        "like the voxel targets",
    )
    p.add_argument("--interpolation", choices=["bilinear", "nearest"], default="bilinear")
    p.add_argument("--png", metavar="MONTAGE.png", help="also save a montage of the views")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lfsim.config import to_toml
    from lfsim.grids import sensor_shape
    from lfsim.io import output_file
    from lfsim.optics import Camera
    from lftrain.calibrate import load_calibration
    from lftrain.decode import SubimageGrid, decoder_for, save_views, volume_crop
    from lftrain.shards import read_raw

    inputs = (args.input, args.calibration, args.config)
    out = check_out(args.out, inputs=inputs)
    if args.png:
        check_out(args.png, what="--png", inputs=inputs, outputs=(args.out,))
    if args.sample is not None and args.sample < 0:
        raise BadInput(f"--sample must be >= 0 (got {args.sample})")
    inp = read_raw(args.input, args.sample)
    if args.config:
        cfg = load_config(args.config)
    elif inp.config_toml:
        cfg = config_from_text(inp.config_toml, f"{args.input}:config_toml")
    else:
        raise BadInput(f"{args.input} carries no config: give --config")
    cam = Camera.from_config(cfg)
    grid = load_calibration(args.calibration) if args.calibration else SubimageGrid.from_camera(cam)
    want = sensor_shape(grid.pixels)
    if inp.raw.shape != want:
        source = args.calibration or args.config or f"{args.input}:config_toml"
        raise BadInput(
            f"{inp.description}: the raw image is {inp.raw.shape[0]} x {inp.raw.shape[1]} "
            f"but {source} describes a {want[0]} x {want[1]} sensor"
        )
    crop = volume_crop(cfg, grid.lenses)
    dec = decoder_for(grid, crop, args.views, args.orientation, args.interpolation)
    views = dec(inp.raw)
    with contextlib.ExitStack() as stack:
        if args.png:  # the montage first, renamed into place only after VIEWS.h5: both or none
            from lftrain.plots import save_montage

            png = stack.enter_context(output_file(args.png, what="--png"))
            with open(png, "wb") as fh:
                save_montage(fh, views, dec.view_index, grid.views_per_axis, title=inp.description)
        save_views(
            out,
            views,
            dec,
            cam,
            input=inp.description,
            config_toml=to_toml(cfg),
            grid="calibration" if args.calibration else "geometry",
            calibration=str(args.calibration or ""),
        )
    print(
        f"lftrain decode: {inp.description} -> {views.shape[0]} views of {views.shape[1]} x "
        f"{views.shape[2]} lenses ({args.interpolation}, {args.orientation} orientation) -> {out}"
    )
    return 0
