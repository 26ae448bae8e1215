"""What the lftrain subcommands share: bad input (exit status 2), config loading, output checks
(what both command lines share is :mod:`lfsim.cli.common`'s)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import get_args

from lfsim.camera.load import printed_warnings
from lfsim.cli.common import read_config
from lfsim.common.errors import EXIT_BAD_INPUT, BadInput
from lfsim.common.io import check_output
from lftrain.data.decode import Views
from lftrain.data.images import (
    DEFAULT_WHITE_FLOOR,
    LIT_PERCENTILE,
    WHITE_MODES,
    Normalisation,
    expand_input_args,
    load_frame,
)
from lftrain.data.shards import config_from_toml

__all__ = [
    "EXIT_BAD_INPUT",
    "BadInput",
    "load_config",
    "config_from_text",
    "check_out",
    "parse_device",
    "add_views_option",
]


def load_config(path: str):
    """A camera config file (or a shipped config's short name: tiny, small, paper), its
    warnings printed."""
    return read_config(path, "lftrain")


def config_from_text(text: str, source: str):
    """A config embedded in a file (a shard's ``config_toml``), its warnings printed."""
    with printed_warnings("lftrain"):
        return config_from_toml(text, source)


def check_out(path: str, *, what: str = "--out", inputs=(), outputs=()) -> Path:
    """An output file path that can be one (:func:`lfsim.common.io.check_output`: not a folder, not
    one of the command's ``inputs``) and is not one of its other ``outputs`` (which need not
    exist yet); call it for every output before any work."""
    for other in (o for o in outputs if o):
        if os.path.abspath(path) == os.path.abspath(other):
            raise BadInput(f"{what} {path}: the same file as another output of the command")
    return check_output(path, inputs=[i for i in inputs if i], what=what)


def parse_device(text: str | None, what: str = "--device"):
    """A torch device the machine has (None: cuda when available, else cpu), else BadInput."""
    from lftrain.lfdnn.distributed import DeviceError, torch_device  # heavy: torch

    try:
        return torch_device(text, what)
    except DeviceError as exc:
        raise BadInput(str(exc)) from None


def add_views_option(p, help: str) -> None:
    """--views all|aperture (:data:`lftrain.data.decode.Views`, default all): every sub-aperture
    view, or those inside the sub-image disc."""
    p.add_argument("--views", default="all", choices=get_args(Views), help=help)


# --------------------------------------------------------------------------------------------
# raw images as cameras write them, and series (lftrain.data.images, lftrain.data.series, docs/images.md)

INPUT_HELP = (
    "a raw image: TIFF or PNG (8/16-bit grey, as camera software writes them), an HDF5 file "
    "with a 2-D dataset 'raw' at its root, or a shard (pick the sample with --sample); or a "
    "series: a folder (its *.tif, *.tiff, *.png, *.h5, *.hdf5), a quoted glob ('frames/*.tif') "
    "or several files (the shell's glob), processed in natural order (frame2 before frame10)"
)


def add_image_options(p) -> None:
    """--bit-depth, --dark, --white, --white-floor (the normalisation of docs/images.md)."""
    g = p.add_argument_group(
        "raw image normalisation (docs/images.md)",
        "An integer TIFF/PNG (or HDF5 'raw' of unsigned integers) is divided by its full scale "
        "(255, 65535) or by 2^N - 1 with --bit-depth N; float TIFF and HDF5 images are taken as "
        "stored. Then out = max(raw - dark, 0) / w, where w is, with --white-mode lens (the "
        "default), the white image's smooth fall-off (white - dark blurred over one sub-image "
        "pitch, over its maximum), or with --white-mode pixel the white image itself pixel by "
        f"pixel (white - dark over its {LIT_PERCENTILE:g}th percentile); pixels with w < the floor "
        "are set to 0.",
    )
    g.add_argument(
        "--bit-depth",
        type=int,
        metavar="N",
        help="the camera's bits per pixel when fewer than the file's (12-bit data in 16-bit "
        "TIFF/PNG: 12); a value above 2^N - 1 is refused",
    )
    g.add_argument(
        "--dark",
        metavar="FRAME",
        help="a dark frame (lens cap on, same exposure and size; TIFF, PNG or HDF5 'raw') "
        "subtracted from every image (and from --white)",
    )
    g.add_argument(
        "--white",
        metavar="WHITE",
        help="a white image of the camera (a diffuser; TIFF, PNG or HDF5 'raw') that every "
        "image is divided by, normalised to its lit level: flat-fields the vignetting",
    )
    g.add_argument(
        "--white-mode",
        choices=WHITE_MODES,
        default="lens",
        help="lens (default): divide by the fall-off across the field only, keeping each "
        "sub-image's profile as lfsim renders it (what the LF-DNN was trained on); pixel: a "
        "classic flat field, pixel by pixel (docs/images.md measures what each does to Q)",
    )
    g.add_argument(
        "--white-floor",
        type=float,
        default=DEFAULT_WHITE_FLOOR,
        metavar="F",
        help=f"where w < F the image is set to 0 (pixel mode: the gaps between sub-images, "
        f"dead pixels; lens mode: regions the white image leaves dark; default "
        f"{DEFAULT_WHITE_FLOOR:g})",
    )


def normalisation_from_args(args):
    """The :class:`lftrain.data.images.Normalisation` of the options, the frames read and checked
    (BadInput / InputError naming the option and the file)."""
    if args.bit_depth is not None and not 1 <= args.bit_depth <= 32:
        raise BadInput(f"--bit-depth must lie in 1 ... 32 (got {args.bit_depth})")
    if not 0 < args.white_floor < 1:
        raise BadInput(f"--white-floor must lie in (0, 1) (got {args.white_floor:g})")
    if args.white is None and args.white_floor != DEFAULT_WHITE_FLOOR:
        raise BadInput("--white-floor applies with --white only")
    if args.white is None and args.white_mode != "lens":
        raise BadInput("--white-mode applies with --white only")
    dark = load_frame(args.dark, "--dark", args.bit_depth) if args.dark else None
    white = load_frame(args.white, "--white", args.bit_depth) if args.white else None
    try:
        return Normalisation(
            bit_depth=args.bit_depth,
            dark=dark,
            white=white,
            white_floor=args.white_floor,
            dark_source=str(args.dark or ""),
            white_source=str(args.white or ""),
            white_mode=args.white_mode,
        )
    except ValueError as exc:
        raise BadInput(f"--dark/--white: {exc}") from None


def normalisation_attrs(norm) -> dict:
    """The normalisation as attributes of an output (``normalisation_bit_depth``, ``_dark``,
    ``_white``, their ``_sha256``, ``_white_floor``); none when nothing was asked."""
    if norm.identity and norm.bit_depth is None:
        return {}
    rec = {**norm.record(), "dark": norm.dark_source, "white": norm.white_source}
    return {f"normalisation_{k}": ("" if v is None else v) for k, v in rec.items()}


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes ('' for None): an input a series' outputs record."""
    if not path:
        return ""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def series_and_outputs(args, other_inputs: tuple, side: tuple[str, str]):
    """The first checks of a command that takes ``--input`` (one image or a series) and writes
    ``--out`` and a side output (``side``: its option's attribute and suffix, e.g.
    ("png", ".png")): the series (None for one image), ``args.input`` made one text, the side
    output's path (:func:`side_path`) and, for one image, ``--out`` and the side output checked
    before any work (:func:`check_out`: neither may be one of the inputs, ``--input`` and
    ``other_inputs``). Returns (series, out or None, side path)."""
    series = expand_input_args(args.input)
    args.input = args.input[0] if len(args.input) == 1 else " ".join(args.input)
    inputs = (args.input, *other_inputs)
    name, suffix = side
    what = f"--{name}"
    path = side_path(getattr(args, name), args.out, suffix, what, series is not None)
    out = None
    if series is None:
        out = check_out(args.out, inputs=inputs)
        if path:
            check_out(path, what=what, inputs=inputs, outputs=(args.out,))
    return series, out, path


def side_path(value, out, suffix: str, what: str, series: bool):
    """The path of a side output (--png, --vti) given as ``value`` (None: not asked; "": the
    bare flag). One image: the path given, or ``out`` with ``suffix`` for the bare flag. A
    series: only the bare flag (one side file per image, ``<stem><suffix>``): returns True."""
    if value is None:
        return None
    if series:
        if value:
            raise BadInput(
                f"{what} {value}: with a series, give {what} without a file name (each image's "
                f"goes beside its output as <name>{suffix})"
            )
        return True
    return value or str(Path(out).with_suffix(suffix))
