"""``python -m lftrain reconstruct``: a particle volume from a raw image with a trained run (:mod:`lftrain.reconstruct`)."""

from __future__ import annotations

import argparse
import contextlib

from lftrain.cli.common import BadInput, check_out, parse_device


def _run_camera(ck: dict, run: str):
    """The camera of a checkpoint's record; a record whose camera config does not make a camera
    is refused naming the checkpoint (not the input image)."""
    from lfsim.optics import Camera
    from lftrain.checkpoint import CheckpointError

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
        "[iz, iy, ix], origin_mm, spacing_mm) and, with --vti, a VTK image for ParaView.",
    )
    p.add_argument("--run", required=True, metavar="RUN", help="a run folder (or a checkpoint .pt)")
    p.add_argument("--checkpoint", default="best", choices=["best", "last"])
    p.add_argument(
        "--input",
        required=True,
        metavar="RAW",
        help="a shard (with --sample ID) or an HDF5 file with a 2-D raw dataset",
    )
    p.add_argument("--sample", type=int, help="sample id in a shard")
    p.add_argument(
        "--calibration", metavar="CAL.json", help="sub-image grid from lftrain calibrate"
    )
    p.add_argument("--out", required=True, metavar="VOLUME.h5")
    p.add_argument("--vti", metavar="VOLUME.vti", help="also write a VTK ImageData file")
    p.add_argument("--device", help="cpu, cuda ... (default: cuda when available)")
    p.add_argument(
        "--amp",
        default="off",
        choices=["off", "bf16"],
        help="bf16 autocast (faster on recent CPUs; docs/model.md measures the Q it costs)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from lfsim.io import output_file
    from lfsim.units import mm_to_um
    from lftrain.calibrate import load_calibration
    from lftrain.checkpoint import load_run_checkpoint
    from lftrain.reconstruct import reconstruct, write_volume
    from lftrain.shards import read_raw

    inputs = (args.input, args.run, args.calibration)
    check_out(args.out, inputs=inputs)
    if args.vti:
        check_out(args.vti, what="--vti", inputs=inputs, outputs=(args.out,))
    device = parse_device(args.device)
    ck = load_run_checkpoint(args.run, args.checkpoint)
    inp = read_raw(args.input, args.sample)
    if inp.config_toml is not None and args.calibration is None:
        from lfsim.optics import Camera
        from lftrain.cli.common import config_from_text

        theirs = config_from_text(inp.config_toml, f"{inp.description}: config_toml")
        ours = ck["run"].config
        if Camera.from_config(theirs) != _run_camera(ck, args.run):
            raise BadInput(
                f"{inp.description}: made with the camera {theirs.name or '?'!r}, the run "
                f"{args.run} was trained on the camera {ours.name or '?'!r}: use a run of that camera"
            )
    cal = load_calibration(args.calibration) if args.calibration else None
    _run_camera(ck, args.run)  # a bad camera in the checkpoint is the checkpoint's fault
    try:
        rec = reconstruct(
            ck, np.asarray(inp.raw, dtype=np.float32), cal, device=str(device), amp=args.amp
        )
    except ValueError as exc:
        raise BadInput(f"{inp.description}: {exc}") from None
    meta = {
        "input": inp.description,
        "run": str(args.run),
        "checkpoint_epoch": int(ck["epoch"]),
        "camera_toml": ck["run"].camera_toml,
    }
    with contextlib.ExitStack() as stack:
        if args.vti:  # written first, renamed into place after VOLUME.h5: both or none
            from lftrain.vtk import vti_bytes

            vti = stack.enter_context(output_file(args.vti, what="--vti"))
            vti.write_bytes(vti_bytes(rec.volume, rec.origin_mm, rec.spacing_mm))
        write_volume(args.out, rec, meta)
    nz, ny, nx = rec.volume.shape
    print(
        f"lftrain reconstruct: {inp.description} -> volume {nx} x {ny} x {nz} voxels of "
        f"{mm_to_um(rec.spacing_mm[0]):g} um in {rec.seconds:.2f} s -> {args.out}"
        + (f", {args.vti}" if args.vti else "")
    )
    return 0
