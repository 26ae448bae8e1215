"""``python -m lftrain decode``: a raw image -> sub-aperture views (VIEWS.h5, :func:`lftrain.data.decode.save_views`);
a series of raw images (a folder, a glob) -> one views file per image or one for all
(:mod:`lftrain.data.series`, docs/images.md)."""

from __future__ import annotations

import argparse
import contextlib

from lfsim.camera.config import to_toml
from lfsim.camera.grids import sensor_shape
from lfsim.camera.optics import Camera
from lfsim.common.io import output_file
from lftrain.cli.common import (
    INPUT_HELP,
    BadInput,
    add_image_options,
    add_views_option,
    config_from_text,
    file_sha256,
    load_config,
    normalisation_attrs,
    normalisation_from_args,
    series_and_outputs,
)
from lftrain.common.plots import save_montage
from lftrain.data.calibrate import check_calibration, load_calibration
from lftrain.data.decode import SubimageGrid, decoder_for, save_views, volume_crop
from lftrain.data.images import load_raw, probe_image
from lftrain.data.series import SeriesJob, plan_series, run_series


def add_parser(sub) -> None:
    p = sub.add_parser(
        "decode",
        help="decode a raw light-field image into sub-aperture views (HDF5)",
        description="Decode a raw image into n_p x n_p sub-aperture images (paper Eq. 7-8), "
        "cropped to the lenses the volume images onto, by bilinear interpolation at the exact "
        "sub-image centres. Writes datasets 'views' (float32, views x rows x cols), 'uv' "
        "(views x 2: each view's offset from the sub-image centre in px, x then y), "
        "'aperture_mm' (the main-lens aperture point each view sees), 'lens_x', 'lens_y'. "
        "A series (--input a folder or a glob) writes --out DIR/<name>.h5 per image, or one "
        "--out ALL.h5 (a name ending in .h5) with views[i] of sources[i]; a rerun keeps the "
        "outputs of unchanged images and options and redoes the others (docs/images.md).",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML config (default: the one embedded in the input shard or HDF5; TIFF/PNG "
        "images carry none: give it)",
    )
    p.add_argument(
        "--input",
        required=True,
        nargs="+",
        metavar="RAW",
        help=INPUT_HELP + "; an EXR shard too",
    )
    p.add_argument("--sample", type=int, metavar="ID", help="sample id in a shard (one image only)")
    p.add_argument(
        "--out",
        required=True,
        metavar="VIEWS.h5",
        help="output HDF5 file; for a series a folder (one <name>.h5 per image) or a file "
        "ending in .h5 holding all",
    )
    p.add_argument(
        "--calibration",
        metavar="CAL.json",
        help="sub-image grid from 'lftrain calibrate' instead of the geometry",
    )
    add_views_option(p, "all n_p^2 views (default) or those inside the sub-image disc")
    p.add_argument(
        "--orientation",
        choices=["sensor", "object"],
        default="sensor",
        help="sensor: the raw image's axes (default); object: flipped to object space (M < 0), "
        "like the voxel targets",
    )
    p.add_argument("--interpolation", choices=["bilinear", "nearest"], default="bilinear")
    p.add_argument(
        "--png",
        nargs="?",
        const="",
        metavar="MONTAGE.png",
        help="also save a montage of the views (bare --png: beside --out as .png; a series: "
        "<name>.png per image)",
    )
    add_image_options(p)
    p.set_defaults(func=run)


def _decode(args, inp, cfg_given, grid_given):
    """(views, decoder, camera, config, grid) of one raw image (``inp``: a RawInput)."""
    if cfg_given is not None:
        cfg = cfg_given
    elif inp.config_toml:
        cfg = config_from_text(inp.config_toml, f"{inp.description}:config_toml")
    else:
        raise BadInput(f"{inp.description} carries no config: give --config")
    cam = Camera.from_config(cfg)
    if grid_given is not None:  # a calibration of another camera: exit 2 naming the field
        check_calibration(grid_given, cam, args.calibration)
    grid = grid_given or SubimageGrid.from_camera(cam)
    want = sensor_shape(grid.pixels)
    if inp.raw.shape != want:
        source = args.calibration or args.config or f"{inp.description}:config_toml"
        raise BadInput(
            f"{inp.description}: the raw image is {inp.raw.shape[0]} x {inp.raw.shape[1]} "
            f"but {source} describes a {want[0]} x {want[1]} sensor"
        )
    crop = volume_crop(cfg, grid.lenses)
    dec = decoder_for(grid, crop, args.views, args.orientation, args.interpolation)
    return dec(inp.raw), dec, cam, cfg, grid


def _write(args, out, png, inp, views, dec, cam, cfg, grid, **extra) -> None:
    """VIEWS.h5 (and the montage ``png``, renamed into place after it: both or none)."""
    with contextlib.ExitStack() as stack:
        if png:  # the montage first, renamed into place only after VIEWS.h5: both or none
            tmp = stack.enter_context(output_file(png, what="--png"))
            with open(tmp, "wb") as fh:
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
            **extra,
        )


def run(args: argparse.Namespace) -> int:
    others = (args.calibration, args.config, args.dark, args.white)
    series, out, png = series_and_outputs(args, others, ("png", ".png"))
    if args.sample is not None and args.sample < 0:
        raise BadInput(f"--sample must be >= 0 (got {args.sample})")
    if series is not None and args.sample is not None:
        raise BadInput(f"--sample applies to one shard, not to a series ({args.input})")
    norm = normalisation_from_args(args)
    cfg = load_config(args.config) if args.config else None
    grid = load_calibration(args.calibration) if args.calibration else None
    if series is not None:
        return _run_series(args, series, norm, cfg, grid)
    inp = load_raw(args.input, args.sample, norm)
    views, dec, cam, cfg, grid = _decode(args, inp, cfg, grid)
    _write(args, out, png, inp, views, dec, cam, cfg, grid, **normalisation_attrs(norm))
    print(
        f"lftrain decode: {inp.description} -> {views.shape[0]} views of {views.shape[1]} x "
        f"{views.shape[2]} lenses ({args.interpolation}, {args.orientation} orientation"
        + (
            f"; MLA rotated {grid.rotation_deg:+.4f} deg: the views are in the MLA's frame"
            if grid.rotation_deg
            else ""
        )
        + f") -> {out}"
    )
    return 0


def _run_series(args, sources, norm, cfg, grid) -> int:
    plan = plan_series(sources, args.out, (args.calibration, args.config, args.dark, args.white))
    for src in sources:  # every header before the first output: format, channels, size
        shape = probe_image(src)
        if shape is not None and cfg is not None:
            want = sensor_shape(grid.pixels if grid else cfg.sensor.pixels)
            if shape != want:
                raise BadInput(
                    f"{src}: the raw image is {shape[0]} x {shape[1]} but "
                    f"{args.calibration or args.config} describes a {want[0]} x {want[1]} sensor"
                )
        elif shape is not None and cfg is None:
            raise BadInput(f"{src} carries no config: give --config")
    options = {
        "command": "lftrain decode",
        "config_toml": to_toml(cfg) if cfg is not None else "(each image's own)",
        "calibration_sha256": file_sha256(args.calibration),
        "views": args.views,
        "orientation": args.orientation,
        "interpolation": args.interpolation,
        "normalisation": norm.record(),
    }

    def work(src, data, attrs, out, sides) -> str:
        inp = load_raw(src, None, norm, data)
        views, dec, cam, cfg_i, grid_i = _decode(args, inp, cfg, grid)
        _write(args, out, sides.get(".png"), inp, views, dec, cam, cfg_i, grid_i,
               **normalisation_attrs(norm), **attrs)  # fmt: skip
        return f"{src.name}: {views.shape[0]} views"

    job = SeriesJob(
        "lftrain decode", options, work, "views", (".png",) if args.png is not None else ()
    )
    print(run_series(plan, job))
    return 0
