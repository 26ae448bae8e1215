"""Raw images as cameras write them (TIFF, PNG) beside lfsim's HDF5, their normalisation to
[0, 1], and series of them (folders, globs) for ``lftrain decode`` / ``lftrain reconstruct``.

The full description, with the reasons, is ``docs/images.md``. In short:

* **Formats** (:func:`read_image`): greyscale TIFF (``tifffile``, with ``imagecodecs`` for
  LZW and the other compressions camera software writes) and PNG (Pillow), 8 or 16 bits per
  pixel (unsigned; TIFF also 32-bit unsigned and 32/64-bit float), one page, one channel. Colour,
  grey + alpha, palette, multi-page, signed, bilevel and < 8-bit images are refused
  (:class:`lftrain.data.shards.InputError`, exit status 2, naming the file). HDF5 files and shards go
  through :func:`lftrain.data.shards.read_raw` as before. Pixel (row, col) of the file is pixel
  (row, col) of the sensor (row 0 is the file's first row).
* **Normalisation** (:class:`Normalisation`): an integer image of a container of B bits is
  divided by its full scale ``2^B - 1`` (255, 65535), or by ``2^N - 1`` with ``bit_depth = N``
  (the camera's real depth, e.g. 12-bit data in 16-bit words: values above ``2^N - 1`` are
  refused). Float TIFFs and HDF5 images are taken as they are. Then, per pixel,
  ``out = max(raw - dark, 0) / w`` where ``w = max(white - dark, 0) / L`` is the white image
  normalised to its lit level ``L`` (:func:`lit_level`: the 99th percentile), and pixels
  with ``w < floor`` (unlit: the gaps between sub-images, dead pixels, dark lenses) are set to 0
  instead of being divided by a small number.
* **Series** (:func:`expand_inputs`, :func:`natural_key`): a folder (its ``*.tif``, ``*.tiff``,
  ``*.png``, ``*.h5``, ``*.hdf5``) or a glob, sorted naturally (frame2 before frame10). Each
  output records its source's SHA-256 and the options' (:func:`source_record`,
  :func:`options_digest`); a rerun keeps the outputs whose record matches and redoes the others.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from PIL import Image

from lfsim.common.errors import BadInput
from lftrain.data.shards import (
    InputError,
    RawInput,
    check_confined,
    check_finite_raw,
    read_input_bytes,
    read_raw,
)

__all__ = [
    "IMAGE_SUFFIXES",
    "SERIES_SUFFIXES",
    "LIT_PERCENTILE",
    "DEFAULT_WHITE_FLOOR",
    "WHITE_MODES",
    "subimage_period_px",
    "fall_off",
    "ImageFile",
    "Normalisation",
    "read_image",
    "probe_image",
    "to_unit",
    "lit_level",
    "load_raw",
    "is_image_file",
    "is_glob",
    "natural_key",
    "expand_inputs",
    "expand_input_args",
    "source_record",
    "options_digest",
]

#: the camera formats read here (suffix, lower case -> format)
IMAGE_SUFFIXES = {".tif": "tiff", ".tiff": "tiff", ".png": "png"}
#: what a folder given as a series holds: camera images and lfsim's HDF5 (a root 'raw', a shard
#: of one sample)
SERIES_SUFFIXES = (*IMAGE_SUFFIXES, ".h5", ".hdf5")
#: the lit level of a white image: this percentile of its pixels. A sub-image disc covers
#: pi/4 (d/p)^2 = 78 % of the sensor on the paper camera, so the 99th percentile is a lit
#: pixel of the brightest (least vignetted) lenses; hot pixels on < 1 % of it do not move it.
LIT_PERCENTILE = 99.0
#: white-image pixels below this share of the lit level count as unlit (set to 0)
DEFAULT_WHITE_FLOOR = 0.1
#: how --white divides: "lens" by the white image's smooth fall-off only (the sub-image pattern
#: blurred away; what lfsim's images and so the LF-DNN's training data lack), "pixel" by the
#: white image itself, pixel by pixel (a classic flat field)
WHITE_MODES = ("lens", "pixel")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")  # classic and BigTIFF
_PNG_COLOUR = {0: "grey", 2: "RGB colour", 3: "palette colour", 4: "grey + alpha", 6: "RGBA colour"}


@dataclass(frozen=True)
class ImageFile:
    """A camera image as stored: ``pixels`` (rows, cols) in the file's own dtype (uint8,
    uint16, uint32, float32, float64), ``fmt`` "tiff" or "png", and ``path``."""

    pixels: np.ndarray
    fmt: str
    path: Path
    bits_per_sample: int = 0  # what the file says (a packed 12-bit TIFF: 12); 0: the dtype's

    @property
    def container_bits(self) -> int:
        """Bits per sample of an integer image (8, 16, 32, or a packed TIFF's 10, 12, 14: what
        the file says, else the dtype's); 0 for float."""
        if self.pixels.dtype.kind != "u":
            return 0
        return self.bits_per_sample or 8 * self.pixels.dtype.itemsize


def _format_of(path: Path, head: bytes) -> str | None:
    if head.startswith(_PNG_SIGNATURE):
        return "png"
    if head[:4] in _TIFF_MAGICS:
        return "tiff"
    return None


def _png_header(path: Path, data: bytes) -> tuple[int, int, int, int]:
    """(rows, cols, bit depth, colour type) from a PNG's IHDR chunk (the first, 13 bytes):
    Pillow reports 16-bit grey as mode "I;16" or "I" depending on its version, so the bit depth
    is read from the file itself."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise InputError(path, "<file>", "a damaged PNG (no IHDR header)")
    cols, rows = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return rows, cols, data[24], data[25]


def _check_png_header(path: Path, depth: int, colour: int) -> None:
    if colour != 0:
        kind = _PNG_COLOUR.get(colour, f"colour type {colour}")
        raise InputError(
            path, "<image>", f"a {kind} PNG: raw light-field images are one grey channel "
            "(convert it to greyscale with the camera's software, which knows its Bayer pattern)"
        )  # fmt: skip
    if depth not in (8, 16):
        raise InputError(path, "<image>", f"a {depth}-bit PNG: 8 or 16 bits per pixel are read")


def _tiff_pixels(
    path: Path, data: bytes | None, decode: bool
) -> tuple[tuple[int, int], np.dtype, Any]:
    """(shape, dtype, pixels or None) of a one-page grey TIFF; ``data``: its bytes, or None to
    read only what the header needs from ``path``."""
    import tifffile  # heavy: tifffile

    try:
        with tifffile.TiffFile(io.BytesIO(data) if data is not None else path) as tf:
            pages = len(tf.pages)
            page = tf.pages[0]
            shape = tuple(tf.series[0].shape) if tf.series else tuple(page.shape)
            if pages > 1 or len(shape) > 2 and page.samplesperpixel == 1:
                n = pages if pages > 1 else shape[0]
                raise InputError(
                    path, "<image>", f"a TIFF stack of {n} pages/planes ({'x'.join(map(str, shape))}): "
                    "give one image per file (a series is a folder or a glob of files)"
                )  # fmt: skip
            if page.samplesperpixel != 1:
                photometric = getattr(page.photometric, "name", str(page.photometric))
                kind = (
                    "colour"
                    if photometric in ("RGB", "YCBCR", "PALETTE", "CMYK", "SEPARATED")
                    else "multi-channel"
                )
                raise InputError(
                    path, "<image>", f"a {kind} TIFF ({page.samplesperpixel} samples per pixel, "
                    f"photometric {photometric}): raw light-field images are one grey channel"
                )  # fmt: skip
            photometric = getattr(page.photometric, "name", str(page.photometric))
            if photometric == "PALETTE":
                raise InputError(
                    path, "<image>", "a palette (colour-mapped) TIFF: not a grey image"
                )
            if photometric == "MINISWHITE":
                raise InputError(
                    path, "<image>", "a TIFF with photometric MINISWHITE (0 is white): invert "
                    "it into a MINISBLACK image first"
                )  # fmt: skip
            dtype = np.dtype(page.dtype) if page.dtype is not None else None
            if dtype is None or dtype.kind not in "uf" or page.bitspersample == 1:
                raise InputError(
                    path, "<image>", f"a TIFF of {page.bitspersample}-bit "
                    f"{'signed ' if dtype is not None and dtype.kind == 'i' else ''}samples "
                    f"({dtype}): unsigned 8/16/32-bit integers or 32/64-bit floats are read"
                )  # fmt: skip
            pixels = page.asarray() if decode else None
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - tifffile raises many kinds; the file is named
        raise InputError(path, "<file>", f"cannot read as TIFF: {exc}") from None
    return shape, dtype, (pixels, int(page.bitspersample))


def read_image(path: str | os.PathLike[str], data: bytes | None = None) -> ImageFile:
    """A TIFF or PNG camera image as stored (``data``: the file's bytes, when already read).

    Raises:
        InputError: unreadable, not TIFF/PNG, colour, multi-channel, multi-page, signed or
            < 8-bit samples.
    """
    path = Path(path)
    data = read_input_bytes(path) if data is None else data
    fmt = _format_of(path, data[:8])
    if fmt == "tiff":
        _, _, (pixels, bits) = _tiff_pixels(path, data, decode=True)
        pixels = np.asarray(pixels)
        if pixels.dtype.byteorder not in ("=", "|"):
            pixels = pixels.astype(pixels.dtype.newbyteorder("="))  # big-endian TIFF
        return ImageFile(pixels, "tiff", path, bits if pixels.dtype.kind == "u" else 0)
    if fmt == "png":
        _, _, depth, colour = _png_header(path, data)
        _check_png_header(path, depth, colour)
        try:
            with Image.open(io.BytesIO(data)) as im:
                im.load()
                pixels = np.asarray(im)
        except Exception as exc:  # noqa: BLE001 - Pillow raises many kinds; the file is named
            raise InputError(path, "<file>", f"cannot read as PNG: {exc}") from None
        if pixels.ndim != 2:
            raise InputError(path, "<image>", f"decoded to shape {pixels.shape}, not one channel")
        # 16-bit grey may come back as int32 ("I"): the values are 0 ... 65535 by the header
        return ImageFile(pixels.astype(np.uint8 if depth == 8 else np.uint16), "png", path, depth)
    raise InputError(path, "<file>", "neither a TIFF nor a PNG image")


def probe_image(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """The (rows, cols) of a TIFF / PNG read from its header, checking everything
    :func:`read_image` checks that the header says (format, channels, pages, sample type) but
    the pixel values; None for a file that is not TIFF or PNG (HDF5: read_raw checks it, but an
    HDF5 file that would read another file is refused here already, :func:`check_confined`). A
    series checks every file so before its first output."""
    path = Path(path)
    head = read_input_bytes(path, 64)
    fmt = _format_of(path, head)
    if fmt == "png":
        rows, cols, depth, colour = _png_header(path, head)
        _check_png_header(path, depth, colour)
        return rows, cols
    if fmt == "tiff":
        shape, _, _ = _tiff_pixels(path, None, decode=False)
        return int(shape[0]), int(shape[1])
    if head[:8] == b"\x89HDF\r\n\x1a\n":  # a series refuses an HDF5 that reads other files now
        try:
            with h5py.File(path, "r", locking=False) as f:
                check_confined(f, path)
        except OSError:
            pass  # read_raw says what is wrong with it
    return None


def is_image_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` starts like a TIFF or PNG file (its magic bytes, not its suffix)."""
    try:
        with open(path, "rb") as fh:
            return _format_of(Path(path), fh.read(8)) is not None
    except OSError:
        return False


def to_unit(image: ImageFile, bit_depth: int | None = None) -> np.ndarray:
    """The image in [0, 1] as float32 (rows, cols).

    Integers of B bits (uint8, uint16, uint32; a packed 10/12/14-bit TIFF says its B) are
    divided by ``2^B - 1``, or by
    ``2^N - 1`` with ``bit_depth = N`` (1 <= N <= B): the camera's real depth, e.g. 12-bit data
    in 16-bit words, whose full scale 4095 then maps to 1. Floats are taken as they are.
    Quantisation: one count is ``1 / (2^N - 1)`` (1.5e-5 at 16 bits).

    Raises:
        InputError: a value above ``2^N - 1`` (the image is not N-bit), ``bit_depth`` for a
            float image or larger than the container, a NaN or infinite float pixel.
    """
    px = image.pixels
    if px.dtype.kind == "f":
        if bit_depth is not None:
            raise InputError(
                image.path, "--bit-depth", f"applies to integer images; this one is {px.dtype}"
            )
        raw = px.astype(np.float32)
        check_finite_raw(raw, image.path, "<image>")
        return raw
    bits = image.container_bits
    depth = bits if bit_depth is None else int(bit_depth)
    if not 1 <= depth <= bits:
        raise InputError(
            image.path, "--bit-depth", f"{depth} bits do not fit this image's {bits}-bit samples"
        )
    full = float(2**depth - 1)
    peak = int(px.max()) if px.size else 0
    if peak > full:
        r, c = (int(v) for v in np.unravel_index(int(np.argmax(px)), px.shape))
        raise InputError(
            image.path, "--bit-depth", f"the image holds {peak} (row {r}, col {c}), above the "
            f"{depth}-bit full scale {int(full)}: give the camera's real bit depth"
        )  # fmt: skip
    if depth <= 24:  # q and 2^N - 1 are exact in float32, and so is the rounded quotient
        return px.astype(np.float32) / np.float32(full)
    return (px.astype(np.float64) / full).astype(np.float32)


def subimage_period_px(white: np.ndarray) -> float:
    """The sub-image pitch of a white image in px, from the strongest period of its column and
    row means (Hann-windowed spectrum, parabolic peak; periods 3 px ... a quarter of the
    sensor): the mean of the two axes. Accurate to a few per cent, which is all the smoothing
    of :class:`Normalisation` (``white_mode = "lens"``) needs.

    Raises:
        ValueError: no period stands out (the spectrum's peak is under 10 x its median):
            not a white image of a lenslet camera.
    """
    periods = []
    for axis in (0, 1):
        prof = white.mean(axis=axis, dtype=np.float64)
        n = prof.size
        spec = np.abs(np.fft.rfft((prof - prof.mean()) * np.hanning(n)))
        lo, hi = 4, min(n // 3, spec.size - 2)
        if hi <= lo:
            raise ValueError(f"the white image is too small ({n} px) to find its sub-image pitch")
        k = lo + int(np.argmax(spec[lo:hi]))
        if spec[k] < 10 * np.median(spec[lo:hi]):
            raise ValueError(
                "no sub-image pattern found (no period stands out in its spectrum): not a white "
                "image of a lenslet camera; --white-mode pixel divides by any image"
            )
        a, b, c = np.log(spec[k - 1 : k + 2] + 1e-300)
        shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c != 0 else 0.0
        periods.append(n / (k + shift))
    return float(np.mean(periods))


#: a pixel whose pitch-wide box mean is below this share of the blurred white image lies in a
#: dark lens (dust, a defect) or a cut one at the sensor's edge: left out of the fall-off map
DARK_LENS_SHARE = 0.8


def fall_off(white: np.ndarray, period_px: float) -> np.ndarray:
    """The smooth fall-off map of a white image (rows, cols) -> float32, same shape: the
    Gaussian blur (sigma = ``period_px``, one sub-image pitch) of the white image over its lit
    lenses only (a normalised convolution, ``G(white M) / G(M)``). ``M`` leaves out the pixels
    whose box mean over one pitch is below :data:`DARK_LENS_SHARE` of the blurred white image:
    the cells of dark lenses, which would otherwise pull the map down around them by about
    p^2 / (2 pi sigma^2) = 16 %. Where ``G(M) < 0.05`` (no lit lens within about 2 pitches) the
    map is 0. Not normalised (the caller divides by its maximum).

    The blur runs on blocks of ``b = floor(pitch / 6)`` px (3 px on an 18.25 px pitch: 9x fewer
    pixels, 3x shorter kernels) and is interpolated back bilinearly: the map is smooth over a
    pitch, and the sub-image harmonics that the block means alias into the passband are damped
    by the block mean itself (its response at the 6th harmonic, 3.04 px, is ~1 %)."""
    from scipy.ndimage import gaussian_filter, uniform_filter, zoom  # heavy: scipy

    w = white.astype(np.float32)
    rows, cols = w.shape
    box = uniform_filter(w, size=max(3, int(round(period_px))), mode="nearest")
    b = max(1, int(period_px // 6))
    R, C = -(-rows // b) * b, -(-cols // b) * b

    def blocks(a: np.ndarray) -> np.ndarray:
        a = np.pad(a, ((0, R - rows), (0, C - cols)), mode="edge")
        return a.reshape(R // b, b, C // b, b).mean(axis=(1, 3), dtype=np.float32)

    ws, boxs = blocks(w), blocks(box)
    blur = dict(sigma=period_px / b, mode="nearest", truncate=4.0)
    lit = (boxs >= DARK_LENS_SHARE * gaussian_filter(ws, **blur)).astype(np.float32)
    num = gaussian_filter(ws * lit, **blur)
    den = gaussian_filter(lit, **blur)
    m = np.where(den > 0.05, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    if b > 1:
        m = zoom(m, b, order=1, grid_mode=True, mode="nearest")[:rows, :cols]
    return m


def lit_level(white: np.ndarray) -> float:
    """The lit level L of a white image: its :data:`LIT_PERCENTILE` th percentile (the
    brightest lenses' lit pixels; hot pixels on fewer than 1 % of the sensor do not move it)."""
    return float(np.percentile(white, LIT_PERCENTILE))


@dataclass(frozen=True)
class Normalisation:
    """How a raw image becomes the [0, 1] image the decoder reads (``docs/images.md``).

    ``out = max(to_unit(raw) - dark, 0) / w``; pixels with ``w < white_floor`` are 0. With
    ``white_mode = "pixel"``, ``w = max(white - dark, 0) / lit_level`` (a classic flat field,
    pixel by pixel); with ``"lens"`` (the default), ``w = G * max(white - dark, 0)``, the white
    image blurred by a Gaussian of sigma one sub-image pitch over its lit lenses
    (:func:`fall_off`, :func:`subimage_period_px`; the sub-image pattern's fundamental is
    damped by exp(-2 pi^2) = 3e-9) and divided by its maximum: the camera's smooth fall-off, leaving each sub-image's own profile (its partly
    lit rim, the dark gaps) as lfsim renders it. ``dark`` and ``white`` are (rows, cols) float32
    in the same [0, 1] units (read with the same ``bit_depth``), or None.

    Attributes:
        bit_depth: the camera's bits per pixel (None: the container's).
        dark: the dark frame (same exposure, lens cap on), or None.
        white: the white image (a diffuser, uniformly lit), or None.
        white_floor: the share of the lit level below which a white pixel counts as unlit.
        white_mode: "lens" (the fall-off only) or "pixel" (a flat field), above.
        dark_source / white_source: where they came from (named in messages and records).
    """

    bit_depth: int | None = None
    dark: np.ndarray | None = dataclasses.field(default=None, repr=False)
    white: np.ndarray | None = dataclasses.field(default=None, repr=False)
    white_floor: float = DEFAULT_WHITE_FLOOR
    dark_source: str = ""
    white_source: str = ""
    white_mode: str = "lens"

    def __post_init__(self) -> None:
        if self.bit_depth is not None and not 1 <= int(self.bit_depth) <= 32:
            raise ValueError(f"bit_depth must lie in [1, 32] (got {self.bit_depth})")
        if not (math.isfinite(self.white_floor) and 0 < self.white_floor < 1):
            raise ValueError(f"white_floor must lie in (0, 1) (got {self.white_floor})")
        if self.dark is not None and self.white is not None and self.dark.shape != self.white.shape:
            raise ValueError(
                f"{self.dark_source} is {_size(self.dark.shape)}, {self.white_source} "
                f"{_size(self.white.shape)}"
            )
        if self.white_mode not in WHITE_MODES:
            raise ValueError(f"white_mode must be one of {', '.join(WHITE_MODES)}")
        if self.white is not None:
            w = self.white if self.dark is None else np.maximum(self.white - self.dark, 0)
            level = lit_level(w)
            if not level > 0:
                raise ValueError(f"{self.white_source}: no lit pixels (a white image is needed)")
            if self.white_mode == "lens":
                try:
                    period = subimage_period_px(w)
                except ValueError as exc:
                    raise ValueError(f"{self.white_source}: {exc}") from None
                m = fall_off(w, period)
                level = float(m.max())
                object.__setattr__(self, "_period", period)
                w = m
            w = (w / level).astype(np.float32)
            inv = np.where(w >= self.white_floor, 1.0 / np.maximum(w, self.white_floor), 0.0)
            object.__setattr__(self, "_inverse_white", inv.astype(np.float32))
            object.__setattr__(self, "_lit", level)

    @property
    def identity(self) -> bool:
        return self.dark is None and self.white is None

    @property
    def white_lit_level(self) -> float | None:
        """What the white image was divided by (after the dark subtraction): its 99th
        percentile ("pixel"), its blurred maximum ("lens"); None without one."""
        return getattr(self, "_lit", None)

    @property
    def white_period_px(self) -> float | None:
        """The sub-image pitch found in the white image ("lens" mode), or None."""
        return getattr(self, "_period", None)

    def unit(self, image: ImageFile) -> np.ndarray:
        """:func:`to_unit` with this bit depth."""
        return to_unit(image, self.bit_depth)

    def apply(self, raw: np.ndarray, source: str) -> np.ndarray:
        """(rows, cols) float32 in [0, 1] units -> the corrected image (float32, >= 0).
        A dark or white frame of another size is refused, naming it and ``source``."""
        if self.identity:
            return raw
        for what, frame in (("--dark", self.dark), ("--white", self.white)):
            if frame is not None and frame.shape != raw.shape:
                name = self.dark_source if what == "--dark" else self.white_source
                raise InputError(
                    name,
                    what,
                    f"{_size(frame.shape)}, but the image {source} is {_size(raw.shape)}",
                )
        out = raw.astype(np.float32, copy=True)
        if self.dark is not None:
            out -= self.dark
            np.maximum(out, 0, out=out)
        if self.white is not None:
            out *= self._inverse_white
        return out

    def record(self) -> dict[str, Any]:
        """What makes the normalisation what it is (part of a series' options digest): the bit
        depth, the SHA-256 of the dark and white frames' pixels as read, the floor. Not their
        paths: a frame moved elsewhere is the same frame."""
        return {
            "bit_depth": self.bit_depth,
            "dark_sha256": _array_digest(self.dark),
            "white_sha256": _array_digest(self.white),
            "white_floor": self.white_floor if self.white is not None else None,
            "white_mode": self.white_mode if self.white is not None else None,
        }


def _size(shape: tuple[int, ...]) -> str:
    return " x ".join(str(int(v)) for v in shape)


def _array_digest(a: np.ndarray | None) -> str:
    return "" if a is None else hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def load_raw(
    path: str | os.PathLike[str],
    sample: int | None = None,
    norm: Normalisation | None = None,
    data: bytes | None = None,
) -> RawInput:
    """A raw image from any input ``lftrain decode --input`` takes, normalised.

    TIFF / PNG (by their magic bytes), and an HDF5 file whose root ``raw`` holds unsigned
    integers (camera counts) -> :func:`to_unit` with ``norm.bit_depth``; anything else ->
    :func:`lftrain.data.shards.read_raw` (HDF5 float ``raw``, shard samples: taken as stored). Then ``norm.apply`` (dark, white). ``config_toml`` is None for a
    camera image (give the config). ``data``: the file's bytes when already read.
    """
    norm = norm or Normalisation()
    path = Path(path)
    head = data[:8] if data is not None else read_input_bytes(path, 8)
    if _format_of(path, head) is not None:
        if sample is not None:
            raise InputError(path, "sample", "--sample applies to shards only")
        image = read_image(path, data)
        raw = norm.unit(image)
        inp = RawInput(raw, None, str(path), None)
    elif (counts := _hdf5_unsigned_raw(path, head, sample)) is not None:
        pixels, cfg = counts
        inp = RawInput(norm.unit(ImageFile(pixels, "hdf5", path)), cfg, f"{path}:/raw", None)
    else:
        if norm.bit_depth is not None:
            raise InputError(
                path, "--bit-depth", "applies to integer images (TIFF, PNG, an HDF5 'raw' of "
                "unsigned integers); HDF5 float images and shards are taken as stored"
            )  # fmt: skip
        try:
            inp = read_raw(path, sample)
        except InputError as exc:
            if exc.what == "<file>" and "neither" in str(exc):
                raise InputError(
                    path, "<file>", "neither an HDF5 file, an OpenEXR shard, a TIFF nor a PNG image"
                ) from None
            raise
    if norm.identity:
        return inp
    return dataclasses.replace(inp, raw=norm.apply(inp.raw, inp.description))


def _hdf5_unsigned_raw(path: Path, head: bytes, sample: int | None):
    """(pixels, config_toml) of an HDF5 file (not a shard) whose root ``raw`` is a 2-D array of
    unsigned integers (camera counts), or None for anything else (read_raw's business)."""
    if sample is not None or head[:8] != b"\x89HDF\r\n\x1a\n":
        return None
    try:
        with h5py.File(path, "r", locking=False) as f:
            check_confined(f, path)  # first: f.get("raw") would follow an external link
            if "samples" in f and "schema_version" in f.attrs:
                return None
            ds = f.get("raw")
            if not isinstance(ds, h5py.Dataset) or ds.ndim != 2 or ds.dtype.kind != "u":
                return None
            cfg = f.attrs.get("config_toml")
            cfg = cfg.decode() if isinstance(cfg, bytes) else cfg
            return np.asarray(ds[()]), (cfg if isinstance(cfg, str) else None)
    except OSError:
        return None  # read_raw says what is wrong with it


def load_frame(path: str | os.PathLike[str], what: str, bit_depth: int | None) -> np.ndarray:
    """A dark frame or white image (``what``: the option, named in errors) in [0, 1] units:
    TIFF / PNG with ``bit_depth``, or an HDF5 file with a root ``raw`` / a one-sample shard."""
    path = Path(path)
    try:
        inp = load_raw(path, None, Normalisation(bit_depth=bit_depth))
    except InputError as exc:
        message = str(exc)[len(f"{exc.path}: {exc.what}: ") :]
        raise InputError(exc.path, f"{what}: {exc.what}", message) from None
    return np.asarray(inp.raw, dtype=np.float32)


# --------------------------------------------------------------------------------------------
# series


def is_glob(text: str) -> bool:
    """Whether ``text`` holds glob magic (``*``, ``?``, ``[``)."""
    return glob.has_magic(text)


def natural_key(path: str | os.PathLike[str]) -> tuple:
    """Sort key for natural order: runs of digits compare as numbers (frame2 < frame10),
    the rest case-insensitively; ties broken by the exact text."""
    text = str(path)
    parts = re.split(r"(\d+)", text)
    return (tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in parts), text)


def expand_input_args(texts: list[str] | str, what: str = "--input") -> list[Path] | None:
    """:func:`expand_inputs` of ``--input``'s values: one value as there; several (a glob the
    shell expanded, or files named one by one) are a series of those files, naturally sorted,
    each of which must exist."""
    if isinstance(texts, str) or len(texts) == 1:
        return expand_inputs(texts if isinstance(texts, str) else texts[0], what)
    files = []
    for t in texts:
        p = Path(t)
        if p.is_dir() or is_glob(t) and not p.exists():
            raise BadInput(
                f"{what} {t}: several --input values must be files (got a folder or glob)"
            )
        if not p.is_file():
            raise BadInput(f"{what} {t}: no such file")
        files.append(p)
    return sorted(files, key=natural_key)


def expand_inputs(text: str, what: str = "--input") -> list[Path] | None:
    """The files of a series, naturally sorted, or None when ``text`` is one file (not a series).

    A folder gives its files named ``*.tif``, ``*.tiff``, ``*.png``, ``*.h5``, ``*.hdf5``
    (any case; hidden files skipped); a glob (``frames/*.tif``, ``**`` recursive) the regular
    files it matches. An existing file named like a glob is a file.

    Raises:
        lfsim.common.errors.BadInput: a folder or glob with no such file (naming ``what``).
    """
    p = Path(text)
    if p.is_dir():
        files = [
            q
            for q in p.iterdir()
            if q.is_file() and not q.name.startswith(".") and q.suffix.lower() in SERIES_SUFFIXES
        ]
        if not files:
            raise BadInput(
                f"{what} {text}: a folder with no image files ({', '.join(SERIES_SUFFIXES)})"
            )
        return sorted(files, key=natural_key)
    if p.exists() or not is_glob(text):
        return None
    files = [Path(f) for f in glob.glob(text, recursive=True) if Path(f).is_file()]
    if not files:
        raise BadInput(f"{what} {text!r}: no file matches")
    return sorted(files, key=natural_key)


def source_record(path: str | os.PathLike[str], data: bytes) -> dict[str, Any]:
    """What an output records of its source: ``source`` (the file name), ``source_path``,
    ``source_bytes`` and ``source_sha256`` (of the file's bytes: a file rewritten with other
    pixels is redone even with the same size and time; one only touched or copied is not)."""
    path = Path(path)
    return {
        "source": path.name,
        "source_path": str(path),
        "source_bytes": len(data),
        "source_sha256": hashlib.sha256(data).hexdigest(),
    }


def options_digest(options: dict[str, Any]) -> tuple[str, str]:
    """(canonical JSON of ``options``, its SHA-256): what an output of a series records of
    the options that made it (config, calibration, decoder settings, normalisation, ...)."""
    text = json.dumps(options, sort_keys=True, separators=(",", ":"), default=str)
    return text, hashlib.sha256(text.encode()).hexdigest()
