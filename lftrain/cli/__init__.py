"""Command line: ``python -m lftrain {decode,calibrate,split} ...`` (and the training stage's
``fit``, ``reconstruct``, ``evaluate``: :mod:`lftrain.cli_train`).

Subcommands are thin: parse, call the library, report. Bad input (a config, a file, an argument)
exits with status 2 and a message naming the file and the field; nothing is written then.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_BAD_INPUT = 2


class BadInput(Exception):
    """An argument or input that cannot be used (exit status 2)."""


def _load_config(path: str):
    from lfsim.config import load_config, printed_warnings

    with printed_warnings("lftrain"):
        return load_config(path)


def _config_from_text(text: str, source: str):
    from lfsim.config import printed_warnings
    from lftrain.shards import config_from_toml

    with printed_warnings("lftrain"):
        return config_from_toml(text, source)


def _check_out(path: str, *, what: str = "--out") -> Path:
    p = Path(path)
    if p.is_dir():
        raise BadInput(f"{what} {p} is a folder, not a file")
    return p


# ---- lftrain decode -------------------------------------------------------------------------


def cmd_decode(args: argparse.Namespace) -> int:
    import h5py
    import numpy as np

    from lfsim.config import to_toml
    from lfsim.io import atomic_output
    from lfsim.optics import Camera
    from lftrain.calibrate import load_calibration
    from lftrain.decode import SubimageGrid, decoder_for, view_aperture_points, volume_crop
    from lftrain.shards import read_raw

    out = _check_out(args.out)
    if args.png:
        _check_out(args.png, what="--png")
    if args.sample is not None and args.sample < 0:
        raise BadInput(f"--sample must be >= 0 (got {args.sample})")
    inp = read_raw(args.input, args.sample)
    if args.config:
        cfg = _load_config(args.config)
    elif inp.config_toml:
        cfg = _config_from_text(inp.config_toml, f"{args.input}:config_toml")
    else:
        raise BadInput(f"{args.input} carries no config: give --config")
    cam = Camera.from_config(cfg)
    grid = load_calibration(args.calibration) if args.calibration else SubimageGrid.from_camera(cam)
    want = (grid.pixels[1], grid.pixels[0])
    if inp.raw.shape != want:
        source = args.calibration or args.config or f"{args.input}:config_toml"
        raise BadInput(
            f"{inp.description}: the raw image is {inp.raw.shape[0]} x {inp.raw.shape[1]} "
            f"but {source} describes a {want[0]} x {want[1]} sensor"
        )
    crop = volume_crop(cfg, grid.lenses)
    dec = decoder_for(grid, crop, args.views, args.orientation, args.interpolation)
    views = dec(inp.raw)
    with atomic_output(out) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset(
            "views",
            data=views,
            chunks=(1, *views.shape[1:]),
            compression="gzip",
            compression_opts=4,
        )
        f.create_dataset("uv", data=dec.uv.astype(np.float32))
        f.create_dataset("aperture_mm", data=view_aperture_points(cam, dec.uv))
        f.create_dataset("lens_x", data=dec.lens_x)
        f.create_dataset("lens_y", data=dec.lens_y)
        f.attrs.update(
            {
                "input": inp.description,
                "config_toml": to_toml(cfg),
                "grid": "calibration" if args.calibration else "geometry",
                "calibration": str(args.calibration or ""),
                "pitch_px": list(grid.pitch_px),
                "centre_px": list(grid.centre_px),
                "views_per_axis": grid.views_per_axis,
                "views_selection": args.views,
                "orientation": args.orientation,
                "interpolation": args.interpolation,
                "layout": "views[v, row, col]; v = jy * n_p + jx; uv[v] = (jx, jy) - (n_p - 1) / 2 "
                "px (x, y) from the sub-image centre; aperture_mm = -uv * p_x * s_i / s_mu; "
                "lens_x[col], lens_y[row] = MLA lens indices (docs/decode.md)",
            }
        )
    if args.png:
        from lftrain.plots import save_montage

        save_montage(args.png, views, dec.view_index, grid.views_per_axis, title=inp.description)
    print(
        f"lftrain decode: {inp.description} -> {views.shape[0]} views of {views.shape[1]} x "
        f"{views.shape[2]} lenses ({args.interpolation}, {args.orientation} orientation) -> {out}"
    )
    return 0


# ---- lftrain calibrate ----------------------------------------------------------------------


def cmd_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from lfsim.optics import Camera
    from lftrain.calibrate import calibrate_white
    from lftrain.decode import SubimageGrid
    from lftrain.shards import read_raw

    out = _check_out(args.out)
    cfg = _load_config(args.config)
    cam = Camera.from_config(cfg)
    inp = read_raw(args.input, args.sample)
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


# ---- lftrain split --------------------------------------------------------------------------


def cmd_split(args: argparse.Namespace) -> int:
    from lfsim.shards import CorruptShardError, open_shard
    from lftrain.dataset import save_split, split_record
    from lftrain.shards import shard_files

    out = _check_out(args.out)
    if not 0 <= args.seed < 2**32:
        raise BadInput(f"--seed must be in [0, 2^32) (got {args.seed})")
    ids: list[int] = []
    for f in shard_files(args.data):
        try:
            with open_shard(f) as r:
                ids += r.ids()
        except CorruptShardError as exc:
            print(f"lftrain split: warning: skipping {exc}", file=sys.stderr)
    rec = split_record(ids, seed=args.seed)
    rec["data"] = str(args.data)
    save_split(out, rec)
    c = rec["counts"]
    print(
        f"lftrain split: {len(set(ids))} samples -> train {c['train']}, val {c['val']}, "
        f"test {c['test']} -> {out}"
    )
    return 0


# ---- parser ---------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lftrain",
        description="Decode raw light-field images, calibrate sub-image centres, prepare "
        "datasets, train the LF-DNN, reconstruct particle volumes and evaluate them against "
        "MART / PR-MART (docs/decode.md, docs/model.md, docs/mart.md).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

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
    p.set_defaults(func=cmd_decode)

    p = sub.add_parser(
        "calibrate",
        help="measure the sub-image grid (pitch, offset, diameter) from a white image",
        description="Estimate the sub-image centres from a white (uniformly lit) image, e.g. "
        "from 'python -m lfsim white', and write them as JSON for 'lftrain decode "
        "--calibration'. The config gives the lens count and the nominal grid to start from.",
    )
    p.add_argument(
        "--input", required=True, metavar="WHITE.h5", help="HDF5 with a root 'raw' (or a shard)"
    )
    p.add_argument("--sample", type=int, metavar="ID", help="sample id, when the input is a shard")
    p.add_argument("--config", required=True, metavar="FILE", help="TOML config of the camera")
    p.add_argument("--out", required=True, metavar="CAL.json", help="output JSON file")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "split",
        help="record the deterministic 70/15/15 train/val/test split of a dataset",
        description="Assign every sample of the shards to train, val or test by its id "
        "(lftrain.dataset.split_of) and write the assignment as JSON.",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="a folder of shards (or one shard)")
    p.add_argument("--seed", type=int, default=0, help="split seed (default 0)")
    p.add_argument("--out", required=True, metavar="SPLIT.json")
    p.set_defaults(func=cmd_split)

    # the training stage registers its own subcommands (fit, reconstruct, evaluate)
    from lftrain.cli_train import add_train_parsers

    add_train_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from lfsim.config import ConfigError
    from lfsim.shards import CorruptShardError, MissingFilterError
    from lftrain.calibrate import CalibrationError
    from lftrain.shards import InputError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (
        ConfigError,
        InputError,
        CalibrationError,
        CorruptShardError,
        MissingFilterError,
    ) as exc:
        print(f"lftrain {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BadInput as exc:
        print(f"lftrain {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
