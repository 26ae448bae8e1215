"""``python -m lftrain reconstruct``: a particle volume from a raw image with a trained run (:mod:`lftrain.lfdnn.reconstruct`);
a series of raw images (a folder, a glob) with the model loaded once (:mod:`lftrain.data.series`,
docs/images.md)."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np

from lfsim.camera.grids import sensor_shape
from lfsim.camera.optics import Camera
from lfsim.common.io import output_file
from lfsim.common.units import mm_to_um
from lftrain.cli.common import (
    INPUT_HELP,
    BadInput,
    add_image_options,
    config_from_text,
    file_sha256,
    normalisation_attrs,
    normalisation_from_args,
    parse_device,
    series_and_outputs,
)
from lftrain.common.vtk import vti_bytes
from lftrain.data.calibrate import check_calibration, load_calibration
from lftrain.data.decode import SubimageGrid
from lftrain.data.images import load_raw, probe_image
from lftrain.data.series import SeriesJob, plan_series, run_series


def _run_camera(ck: dict, run: str):
    """The camera of a checkpoint's record; a record whose camera config does not make a camera
    is refused naming the checkpoint (not the input image)."""
    from lftrain.lfdnn.checkpoint import CheckpointError  # heavy: torch

    try:
        return Camera.from_config(ck["run"].config)
    except ValueError as exc:
        raise CheckpointError(f"{run}: run.camera_toml: not a usable camera ({exc})") from None


def add_parser(sub) -> None:
    p = sub.add_parser(
        "reconstruct",
        help="reconstruct a particle volume from a raw image with a trained run",
        description="Decode a raw light-field image (a shard sample, an EXR shard, or any HDF5 file "
        "with a 2-D 'raw' dataset, e.g. a real camera image normalised to [0, 1]) with the run's "
        "camera, reconstruct it with the run's LF-DNN and write VOLUME.h5 (dataset 'volume' "
        "[iz, iy, ix], origin_mm, spacing_mm) and, with --vti, a VTK image for ParaView. "
        "TIFF/PNG camera images are read too (normalised as docs/images.md says; the "
        "reconstructor then divides each image by its maximum, as the training images were). "
        "A series (--input a folder or a glob) loads the model once and writes --out "
        "DIR/<name>.h5 per image, or one --out ALL.h5 (a name ending in .h5) with volume[i] "
        "of sources[i]; a rerun keeps the outputs of unchanged images and options.",
    )
    p.add_argument("--run", required=True, metavar="RUN", help="a run folder (or a checkpoint .pt)")
    p.add_argument("--checkpoint", default="best", choices=["best", "last"])
    p.add_argument("--input", required=True, nargs="+", metavar="RAW", help=INPUT_HELP)
    p.add_argument("--sample", type=int, help="sample id in a shard (one image only)")
    p.add_argument(
        "--calibration", metavar="CAL.json", help="sub-image grid from lftrain calibrate"
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="VOLUME.h5",
        help="output HDF5 file; for a series a folder (one <name>.h5 per image) or a file "
        "ending in .h5 holding all",
    )
    p.add_argument(
        "--vti",
        nargs="?",
        const="",
        metavar="VOLUME.vti",
        help="also write a VTK ImageData file (bare --vti: beside --out as .vti; a series: "
        "<name>.vti per image)",
    )
    p.add_argument("--device", help="cpu, cuda ... (default: cuda when available)")
    p.add_argument(
        "--amp",
        default="off",
        choices=["off", "bf16"],
        help="bf16 autocast (faster on recent CPUs; docs/model.md measures the Q it costs)",
    )
    p.add_argument(
        "--frame",
        default="world",
        choices=["world", "mla"],
        help="the frame of the volume: 'world' (default) turns the volume of a rotated or "
        "shifted MLA (a calibration's rotation_deg and offset, or the input's own camera) into "
        "the world's axes; 'mla' keeps the MLA's frame the network sees (docs/conventions.md, "
        "'Misaligned MLA'); the same for an aligned camera",
    )
    add_image_options(p)
    p.set_defaults(func=run)


def _check_camera(ck, args, inp):
    """An input that says its camera (a shard, lfsim's HDF5) must be the run's, unless a
    calibration gives the grid. A camera that differs from the run's only by its MLA's
    rotation and offset (``mla.rotation_deg``, ``mla.offset_um``) is the run's camera with a
    misaligned MLA: its own sub-image grid is returned, to decode it with (None otherwise)."""
    if inp.config_toml is None or args.calibration is not None:
        return None
    from lftrain.methods.registry import camera_match  # heavy: torch (MART beside it)

    theirs = config_from_text(inp.config_toml, f"{inp.description}: config_toml")
    ours = ck["run"].config
    _run_camera(ck, args.run)  # a bad camera in the checkpoint is the checkpoint's fault
    match = camera_match(ours, theirs)
    if match == "same":
        return None
    if match == "misaligned":
        return SubimageGrid.from_camera(Camera.from_config(theirs))
    raise BadInput(
        f"{inp.description}: made with the camera {theirs.name or '?'!r}, the run "
        f"{args.run} was trained on the camera {ours.name or '?'!r}: use a run of that camera"
    )


def _reconstruct(rec, inp):
    try:
        return rec(np.asarray(inp.raw, dtype=np.float32))
    except ValueError as exc:
        raise BadInput(f"{inp.description}: {exc}") from None


def _write(out, vti, result, meta) -> None:
    from lftrain.lfdnn.reconstruct import write_volume  # heavy: torch

    with contextlib.ExitStack() as stack:
        if vti:  # written first, renamed into place after VOLUME.h5: both or none
            tmp = stack.enter_context(output_file(vti, what="--vti"))
            tmp.write_bytes(vti_bytes(result.volume, result.origin_mm, result.spacing_mm))
        write_volume(out, result, meta)


def run(args: argparse.Namespace) -> int:
    # heavy: torch
    from lftrain.lfdnn.checkpoint import load_run_checkpoint
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor

    others = (args.run, args.calibration, args.dark, args.white)
    series, _, vti = series_and_outputs(args, others, ("vti", ".vti"))
    if series is not None and args.sample is not None:
        raise BadInput(f"--sample applies to one shard, not to a series ({args.input})")
    device = parse_device(args.device)
    norm = normalisation_from_args(args)
    ck = load_run_checkpoint(args.run, args.checkpoint)
    if series is not None:
        return _run_series(args, series, ck, norm, device)
    inp = load_raw(args.input, args.sample, norm)
    own_grid = _check_camera(ck, args, inp)
    cal = _calibration(args, ck) or own_grid
    rec = LFDNNReconstructor(ck, cal, device=str(device), amp=args.amp, frame=args.frame)
    rec = _reconstruct(rec, inp)
    meta = {
        "input": inp.description,
        "run": str(args.run),
        "checkpoint_epoch": int(ck["epoch"]),
        "camera_toml": ck["run"].camera_toml,
        **normalisation_attrs(norm),
    }
    _write(args.out, vti, rec, meta)
    nz, ny, nx = rec.volume.shape
    print(
        f"lftrain reconstruct: {inp.description} -> volume {nx} x {ny} x {nz} voxels of "
        f"{mm_to_um(rec.spacing_mm[0]):g} um in {rec.seconds:.2f} s{_frame_note(rec)} -> "
        f"{args.out}" + (f", {vti}" if vti else "")
    )
    return 0


def _calibration(args, ck):
    """The calibration's grid, checked against the run's camera (pixels, lenses, pitch,
    diameter: a calibration of another camera exits 2 naming the file and the field)."""
    cam = _run_camera(ck, args.run)  # a bad camera in the checkpoint is the checkpoint's fault
    if not args.calibration:
        return None
    grid = load_calibration(args.calibration)
    check_calibration(grid, cam, args.calibration)
    return grid


def _frame_note(rec) -> str:
    """', MLA rotated ... : world frame' for a misaligned grid, else ''."""
    f = rec.mla_frame
    if f is None:
        return ""
    dx, dy = (1e3 * v for v in f.offset_mm)
    return (
        f" (MLA rotated {f.rotation_deg:+.4f} deg, shifted ({dx:+.2f}, {dy:+.2f}) um; "
        f"volume in the {rec.frame} frame)"
    )


def _checkpoint_path(args):
    run = Path(args.run)
    return run / f"{args.checkpoint}.pt" if run.is_dir() else run


def _run_series(args, sources, ck, norm, device) -> int:
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor  # heavy: torch

    plan = plan_series(sources, args.out, (args.run, args.calibration, args.dark, args.white))
    cal = _calibration(args, ck)
    want = sensor_shape(cal.pixels) if cal else sensor_shape(ck["run"].config.sensor.pixels)
    for src in sources:  # every header before the first output: format, channels, size
        shape = probe_image(src)
        if shape is not None and shape != want:
            raise BadInput(
                f"{src}: the raw image is {shape[0]} x {shape[1]}, the run's camera "
                f"{want[0]} x {want[1]}"
            )
    rec = LFDNNReconstructor(ck, cal, device=str(device), amp=args.amp, frame=args.frame)
    options = {
        "command": "lftrain reconstruct",
        "checkpoint_sha256": file_sha256(_checkpoint_path(args)),
        "checkpoint_epoch": int(ck["epoch"]),
        "calibration_sha256": file_sha256(args.calibration),
        "amp": args.amp,
        "frame": args.frame,
        "normalisation": norm.record(),
    }
    meta = {
        "run": str(args.run),
        "checkpoint_epoch": int(ck["epoch"]),
        "camera_toml": ck["run"].camera_toml,
        **normalisation_attrs(norm),
    }

    def work(src, data, attrs, out, sides) -> str:
        inp = load_raw(src, None, norm, data)
        if _check_camera(ck, args, inp) is not None:
            raise BadInput(
                f"{inp.description}: made with the run's camera with a rotated or shifted MLA: "
                "give the series its --calibration (lfsim white, lftrain calibrate)"
            )
        result = _reconstruct(rec, inp)
        _write(out, sides.get(".vti"), result, {"input": inp.description, **meta, **attrs})
        return f"{src.name}: {result.seconds:.2f} s"

    sides = (".vti",) if args.vti is not None else ()
    print(run_series(plan, SeriesJob("lftrain reconstruct", options, work, "volume", sides)))
    return 0
