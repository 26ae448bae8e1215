"""Raw images as cameras write them (lftrain.data.images, ``lftrain decode --input X.tif|X.png``):
8/16-bit TIFF and PNG against the HDF5 path, --bit-depth, dark and white normalisation,
refusals (exit 2 naming the file, nothing written)."""

import h5py
import numpy as np
import pytest
import tifffile
from PIL import Image

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lftrain.cli import main
from lftrain.data.decode import SubimageGrid, decoder_for, volume_crop
from lftrain.data.images import (
    Normalisation,
    lit_level,
    natural_key,
    read_image,
    to_unit,
)
from lftrain.data.shards import InputError
from tests.helpers import CONFIGS, run_cli

TINY = str(CONFIGS / "tiny.toml")
SHAPE = (201, 201)  # the tiny camera's sensor (rows, cols)


@pytest.fixture(scope="module")
def decoder():
    cfg = load_config(TINY)
    return decoder_for(SubimageGrid.from_camera(Camera.from_config(cfg)), volume_crop(cfg))


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A checkpoint of an untrained tiny-preset LF-DNN of the tiny camera (seeded weights), with
    its run record: reconstruct reads it like a trained run, in a fraction of a second and
    without rendering training data."""
    import torch

    from lftrain.data.decode import DecoderSettings
    from lftrain.data.targets import TargetSettings
    from lftrain.lfdnn.checkpoint import save_checkpoint
    from lftrain.lfdnn.model import LFDNN, ModelSpec
    from lftrain.lfdnn.run import ModelRecord, RunRecord, SplitInfo
    from lftrain.lfdnn.settings import FitConfig

    torch.manual_seed(0)
    cfg = load_config(TINY)
    model = LFDNN(324, 71, ModelSpec.preset("tiny"), upsample=1)
    record = RunRecord.create(
        cfg,
        decoder=DecoderSettings("all", "object", "bilinear"),
        target=TargetSettings("trilinear"),
        split=SplitInfo("stream", 0, (1.0, 0.0, 0.0)),
        model=ModelRecord(**model.config()),
        fit=FitConfig(preset="tiny", epochs=1, batch_size=4),
        data="tests: untrained",
    )
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_checkpoint(path, {"model": model.state_dict(), "epoch": 1}, record)
    return path


def raw_image(seed=0, shape=SHAPE):
    """A raw image in [0, 1] with every value (uniform noise): each pixel's rounding shows."""
    return np.random.default_rng(seed).random(shape).astype(np.float32)


def write_h5(path, raw):
    with h5py.File(path, "w") as f:
        f["raw"] = raw
    return path


def write_png(path, pixels):
    Image.fromarray(pixels).save(path)
    return path


def decode(tmp_path, src, *extra, name="v.h5"):
    out = tmp_path / name
    argv = ["decode", "--input", src, "--config", TINY, "--out", out, *extra]
    rc = run_cli(main, [str(a) for a in argv])
    return rc, out


def views_of(path):
    with h5py.File(path) as f:
        return f["views"][()]


# --------------------------------------------------------------------------------------------
# reading and normalising


@pytest.mark.parametrize("fmt", ["tiff", "png"])
@pytest.mark.parametrize("bits", [8, 16])
def test_integer_images_read_back_as_written_and_divide_by_full_scale(tmp_path, fmt, bits):
    dtype = np.uint8 if bits == 8 else np.uint16
    q = np.random.default_rng(1).integers(0, 2**bits, SHAPE, dtype=dtype)
    q[0, 0], q[-1, -1] = 0, 2**bits - 1  # both ends of the scale
    path = tmp_path / f"x.{'tif' if fmt == 'tiff' else 'png'}"
    if fmt == "tiff":
        tifffile.imwrite(path, q)
    else:
        write_png(path, q)
    img = read_image(path)
    assert img.fmt == fmt and img.pixels.dtype == dtype and img.container_bits == bits
    np.testing.assert_array_equal(img.pixels, q)
    unit = to_unit(img)
    assert unit.dtype == np.float32 and unit[0, 0] == 0.0 and unit[-1, -1] == 1.0
    # float32 rounding of q / (2^B - 1): within one float32 ulp of 1 (6e-8)
    np.testing.assert_allclose(unit, q / (2.0**bits - 1), rtol=0, atol=6e-8)


def test_big_endian_and_compressed_tiffs_read_the_same(tmp_path):
    q = np.random.default_rng(2).integers(0, 65536, (20, 30), dtype=np.uint16)
    for kw in ({"byteorder": ">"}, {"compression": "zlib"}, {"compression": "lzw"}):
        path = tmp_path / "x.tif"
        tifffile.imwrite(path, q, **kw)
        np.testing.assert_array_equal(read_image(path).pixels, q, err_msg=str(kw))
    # LZW as Pillow (and much camera software) writes it
    Image.fromarray(q).save(tmp_path / "p.tif", compression="tiff_lzw")
    np.testing.assert_array_equal(read_image(tmp_path / "p.tif").pixels, q)


def test_bit_depth_divides_by_its_full_scale_and_refuses_values_above_it(tmp_path):
    q = np.array([[0, 1, 4095]], dtype=np.uint16)
    tifffile.imwrite(tmp_path / "x.tif", q)
    img = read_image(tmp_path / "x.tif")
    np.testing.assert_allclose(to_unit(img, 12), [[0, 1 / 4095, 1]], rtol=1e-7)
    np.testing.assert_allclose(to_unit(img), [[0, 1 / 65535, 4095 / 65535]], rtol=1e-7)
    tifffile.imwrite(tmp_path / "y.tif", np.array([[4096]], dtype=np.uint16))
    with pytest.raises(InputError, match=r"y\.tif: --bit-depth: .*4096 .*4095"):
        to_unit(read_image(tmp_path / "y.tif"), 12)
    with pytest.raises(InputError, match="17 bits"):
        to_unit(img, 17)


def test_a_tiff_that_says_12_bits_per_sample_is_divided_by_4095(tmp_path):
    q = np.array([[0, 100, 4095]], dtype=np.uint16)
    tifffile.imwrite(tmp_path / "x.tif", q, bitspersample=12)
    img = read_image(tmp_path / "x.tif")
    assert img.container_bits == 12
    np.testing.assert_allclose(to_unit(img), q / 4095, rtol=1e-7)


def test_dark_and_white_give_the_known_answer():
    """raw = (scene * g + dark) with a white image L' g (g: the share of light a pixel gets:
    1 in the best lenses, 0.5 vignetted, 0.05 barely lit, 0 in the gaps): the corrected image is
    the scene where g >= floor (0.1), 0 elsewhere; negative differences clip to 0."""
    rows = 200
    g = np.ones((rows, 10))
    g[20:60] = 0.5
    g[60:70] = 0.05
    g[70:80] = 0.0
    scene = np.linspace(0.1, 0.6, rows * 10).reshape(rows, 10)
    dark = np.full((rows, 10), 0.02)
    dark[0, 0] = 0.3  # a warm pixel: brighter in the dark frame than in the image
    raw = (scene * g + dark).astype(np.float32)
    raw[0, 0] = 0.25
    white = (0.8 * g + dark).astype(np.float32)  # exposed to 80 % of full scale
    norm = Normalisation(
        dark=dark.astype(np.float32), white=white, dark_source="d", white_source="w",
        white_mode="pixel",
    )  # fmt: skip
    assert norm.white_lit_level == pytest.approx(0.8, rel=1e-6)  # the 99th percentile: lit
    out = norm.apply(raw, "raw")
    want = np.where(g >= 0.1, scene, 0.0)
    want[0, 0] = 0.0  # 0.25 - 0.3 < 0 -> 0
    # float32 inputs: relative rounding ~1e-7 of values <= 1, divided by w >= 0.5
    np.testing.assert_allclose(out, want, rtol=0, atol=2e-6)
    # a lower floor lets the barely lit pixels (g = 0.05) through, divided by their light share
    w_only = (white - dark).astype(np.float32)
    low = Normalisation(white=w_only, white_floor=0.01, white_source="w", white_mode="pixel")
    got = low.apply((raw - dark).astype(np.float32), "raw")
    np.testing.assert_allclose(got[60:70], scene[60:70], rtol=0, atol=2e-5)  # 1/w = 20: 20x
    assert not got[70:80].any()
    # dark only: a plain difference, clipped at 0
    only_dark = Normalisation(dark=dark.astype(np.float32), dark_source="d").apply(raw, "raw")
    np.testing.assert_allclose(only_dark, np.maximum(raw - dark, 0), atol=1e-7)


def test_lens_mode_divides_by_the_fall_off_and_keeps_the_sub_image_profile(tiny_cam):
    """A camera with a 30 % radial fall-off: white = W f, image = 0.5 W f (W: lfsim's exact
    white image, f = 1 - 0.3 r^2 / r_corner^2). Lens mode divides by f only (blurred over one
    pitch and normalised to its maximum), so the result is proportional to W: the sub-image
    rims and gaps as lfsim renders them. Bound: the blur of W f is mean(W) (f + sigma^2
    lap(f) / 2) inside (ripple ~ exp(-2 pi^2)), lap f = -4a with a = 0.3 / r_c^2, so f is
    recovered to 2 a sigma^2 = 1.0e-2 (sigma = 18.25 px, r_c = 141 px) up to a constant;
    pixels within 3 sigma of the sensor's edge (blurred against the replicated border) are left
    out. Pixel mode flattens the lit pixels instead."""
    from lfsim.tools.white import white_image
    from lftrain.data.images import subimage_period_px

    W, _ = white_image(tiny_cam)
    assert subimage_period_px(W) == pytest.approx(1004 / 55, rel=0.02)  # 18.2545 px
    n = W.shape[0]
    y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
    f = 1 - 0.3 * (x * x + y * y) / (2 * ((n - 1) / 2) ** 2)
    white, raw = (W * f).astype(np.float32), (0.5 * W * f).astype(np.float32)
    # dust on one lens of the white image only (lens (6, 6), the cell around pixel 118.25):
    # left out of the map, which the neighbours fill (0.5 % measured on the small camera)
    white[109:128, 109:128] = 0
    lens = Normalisation(white=white, white_source="w")
    assert lens.white_period_px == pytest.approx(18.25, rel=0.02)
    out = lens.apply(raw, "raw")
    inner = np.zeros_like(W, dtype=bool)
    inner[55:-55, 55:-55] = True
    lit = inner & (W > 0.05)
    ratio = out[lit] / W[lit]
    assert ratio.max() / ratio.min() - 1 < 2e-2  # proportional to W: the profile kept (1 % + 1 %)
    assert np.abs(out[lit] / (0.5 * W[lit] * f[lit]) - 1).max() > 0.05  # the fall-off removed
    pixel = Normalisation(white=white, white_source="w", white_mode="pixel")
    flat = pixel.apply(raw, "raw")  # raw L / white = 0.5 L wherever white >= floor L
    np.testing.assert_allclose(
        flat[inner & (white > 0.1)], 0.5 * pixel.white_lit_level, rtol=1e-5
    )  # flattened
    assert not flat[115:122, 115:122].any()  # and the dusty lens is dark (below the floor)
    # without the mask the blur would dip by ~16 % around the dusty lens
    from scipy.ndimage import gaussian_filter

    plain = gaussian_filter(white, 18.25, mode="nearest", truncate=4.0)
    full = gaussian_filter(W * f, 18.25, mode="nearest", truncate=4.0)
    assert (1 - plain[118, 118] / full[118, 118]) > 0.1


def test_decode_white_lens_mode_by_default(tmp_path, tiny_cam, decoder):
    """The CLI's default: 16-bit TIFFs of white = W f and image = 0.5 W f (the lens-mode test's
    camera); the views are those of the image without the fall-off, 0.5 W up to one constant:
    every view value over the decoded 0.5 W agrees with the others to 2 % (the bound of the
    library test) plus the TIFF rounding."""
    from lfsim.tools.white import white_image

    W, _ = white_image(tiny_cam)
    n = W.shape[0]
    y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
    f = 1 - 0.3 * (x * x + y * y) / (2 * ((n - 1) / 2) ** 2)
    tifffile.imwrite(tmp_path / "white.tif", np.round(W * f * 65535).astype(np.uint16))
    tifffile.imwrite(tmp_path / "raw.tif", np.round(0.5 * W * f * 65535).astype(np.uint16))
    rc, out = decode(tmp_path, tmp_path / "raw.tif", "--white", tmp_path / "white.tif")
    assert rc == 0
    got, want = views_of(out), decoder((0.5 * W).astype(np.float32))
    lit = want > 0.05
    ratio = got[lit] / want[lit]
    assert ratio.max() / ratio.min() - 1 < 2.5e-2
    with h5py.File(out) as f_:
        assert f_.attrs["normalisation_white_mode"] == "lens"


def test_lens_mode_refuses_a_white_image_without_a_sub_image_pattern():
    flat = np.full((200, 200), 0.8, np.float32)
    flat += np.random.default_rng(0).normal(0, 0.01, flat.shape).astype(np.float32)
    with pytest.raises(ValueError, match="no sub-image pattern"):
        Normalisation(white=flat, white_source="w")
    Normalisation(white=flat, white_source="w", white_mode="pixel")  # any image divides


def test_lit_level_ignores_a_few_hot_pixels():
    w = np.full((100, 100), 0.7, np.float32)
    w[:, :20] = 0.0  # the gaps between sub-images
    w.flat[::211] = 1.0  # 48 hot pixels: 0.5 % of the sensor
    assert lit_level(w) == pytest.approx(0.7)


def test_natural_order():
    names = ["frame10.tif", "frame2.tif", "Frame1.tif", "frame2b.tif", "frame02.tif", "b/x.tif"]
    assert sorted(names, key=natural_key) == [
        "b/x.tif",
        "Frame1.tif",
        "frame02.tif",
        "frame2.tif",
        "frame2b.tif",
        "frame10.tif",
    ]  # fmt: skip  (paths compare as text first: "b/" < "f"; 02 = 2, tie broken by the text)


# --------------------------------------------------------------------------------------------
# through lftrain decode: the same views as the HDF5 float image, to within the quantisation


@pytest.mark.parametrize("fmt", ["tif", "png"])
@pytest.mark.parametrize("bits", [8, 16])
def test_decode_tiff_png_matches_the_hdf5_image_to_half_a_count(tmp_path, decoder, fmt, bits):
    """A raw image r in [0, 1] saved as round(r (2^B - 1)) is off by at most half a count,
    0.5 / (2^B - 1), per pixel; a view is a bilinear combination of pixels (weights >= 0,
    summing to 1), so it is off by at most that too (plus float32 rounding, < 1e-6)."""
    r = raw_image(3)
    full = 2**bits - 1
    q = np.round(r.astype(np.float64) * full).astype(np.uint8 if bits == 8 else np.uint16)
    src = tmp_path / f"raw.{fmt}"
    if fmt == "tif":
        tifffile.imwrite(src, q)
    else:
        write_png(src, q)
    rc, out = decode(tmp_path, src)
    assert rc == 0
    rc, ref = decode(tmp_path, write_h5(tmp_path / "raw.h5", r), name="ref.h5")
    assert rc == 0
    got, want = views_of(out), views_of(ref)
    np.testing.assert_array_equal(want, decoder(r))  # the HDF5 path is today's decoder
    err = np.abs(got.astype(np.float64) - want)
    assert err.max() <= 0.5 / full + 1e-6
    assert err.max() > 0.05 / full  # the quantisation shows: the comparison can fail
    with h5py.File(out) as f:
        assert f.attrs["input"] == str(src)


def test_decode_bit_depth_12_in_16_bit_words(tmp_path):
    r = raw_image(4)
    q = np.round(r.astype(np.float64) * 4095).astype(np.uint16)
    tifffile.imwrite(tmp_path / "raw.tif", q)
    rc, out = decode(tmp_path, tmp_path / "raw.tif", "--bit-depth", "12")
    assert rc == 0
    rc, ref = decode(tmp_path, write_h5(tmp_path / "raw.h5", r), name="ref.h5")
    err = np.abs(views_of(out).astype(np.float64) - views_of(ref))
    assert err.max() <= 0.5 / 4095 + 1e-6
    with h5py.File(out) as f:
        assert f.attrs["normalisation_bit_depth"] == 12
    # without it the 12-bit data reads 4095 / 65535 = 1/16.0037 as bright
    rc, dim = decode(tmp_path, tmp_path / "raw.tif", name="dim.h5")
    np.testing.assert_allclose(views_of(dim), views_of(out) * 4095 / 65535, rtol=1e-5, atol=1e-7)


def test_an_hdf5_raw_of_camera_counts_is_normalised_like_a_tiff(tmp_path):
    r = raw_image(7)
    q = np.round(r.astype(np.float64) * 4095).astype(np.uint16)
    with h5py.File(tmp_path / "counts.h5", "w") as f:
        f["raw"] = q
    tifffile.imwrite(tmp_path / "counts.tif", q)
    rc, a = decode(tmp_path, tmp_path / "counts.h5", "--bit-depth", "12", name="a.h5")
    assert rc == 0
    rc, b = decode(tmp_path, tmp_path / "counts.tif", "--bit-depth", "12", name="b.h5")
    np.testing.assert_array_equal(views_of(a), views_of(b))
    assert views_of(a).max() <= 1.0


def test_decode_with_dark_and_white_frames(tmp_path, decoder):
    """16-bit TIFFs of image, dark and white; the views are those of the known corrected image
    (to within the quantisation of the three frames, amplified by 1 / w <= 2)."""
    rng = np.random.default_rng(5)
    g = np.where(rng.random(SHAPE) < 0.2, 0.5, 1.0)  # a vignetted fifth of the pixels
    g[:, :3] = 0.0  # an unlit border
    scene = 0.3 + 0.4 * rng.random(SHAPE)
    dark = 0.01 + 0.01 * rng.random(SHAPE)
    frames = {"raw": scene * g + dark, "dark": dark, "white": 0.9 * g + dark}
    q = {k: np.round(v * 65535).astype(np.uint16) for k, v in frames.items()}
    for k, v in q.items():
        tifffile.imwrite(tmp_path / f"{k}.tif", v)
    rc, out = decode(tmp_path, tmp_path / "raw.tif", "--dark", tmp_path / "dark.tif",
                     "--white", tmp_path / "white.tif", "--white-mode", "pixel")  # fmt: skip
    assert rc == 0
    want = decoder(np.where(g > 0, scene, 0.0).astype(np.float32))
    # each frame is off by half a count; (r - d) / ((w - d) / L) with w - d >= 0.45: the error
    # is at most (1 + 1) * 0.5 / 65535 / 0.45 * (scene <= 0.7 ... ) < 4 counts, bounded by 1e-4
    assert np.abs(views_of(out) - want).max() < 1e-4
    with h5py.File(out) as f:
        assert f.attrs["normalisation_white"] == str(tmp_path / "white.tif")


# --------------------------------------------------------------------------------------------
# refusals: exit 2, the file named, nothing written


def _refusals(tmp_path):
    cases = []
    rgb = tmp_path / "rgb.tif"
    tifffile.imwrite(rgb, np.zeros((*SHAPE, 3), np.uint8), photometric="rgb")
    cases.append(([rgb], ["rgb.tif", "colour"]))
    rgba = tmp_path / "rgba.png"
    Image.fromarray(np.zeros((*SHAPE, 4), np.uint8), "RGBA").save(rgba)
    cases.append(([rgba], ["rgba.png", "RGBA colour"]))
    la = tmp_path / "la.png"
    Image.fromarray(np.zeros((*SHAPE, 2), np.uint8), "LA").save(la)
    cases.append(([la], ["la.png", "grey + alpha"]))
    two = tmp_path / "two.tif"
    tifffile.imwrite(
        two, np.zeros((*SHAPE, 2), np.uint16), photometric="minisblack", planarconfig="contig"
    )
    cases.append(([two], ["two.tif", "multi-channel"]))
    stack = tmp_path / "stack.tif"
    tifffile.imwrite(stack, np.zeros((2, *SHAPE), np.uint16))
    cases.append(([stack], ["stack.tif", "stack"]))
    small = tmp_path / "small.png"
    write_png(small, np.zeros((100, 120), np.uint16))
    cases.append(([small], ["small.png", "100 x 120", "201 x 201"]))
    nan = tmp_path / "nan.tif"
    f = np.zeros(SHAPE, np.float32)
    f[7, 9] = np.nan
    tifffile.imwrite(nan, f)
    cases.append(([nan], ["nan.tif", "NaN", "row 7, col 9"]))
    signed = tmp_path / "signed.tif"
    tifffile.imwrite(signed, np.zeros(SHAPE, np.int16))
    cases.append(([signed], ["signed.tif", "signed"]))
    junk = tmp_path / "junk.tif"
    junk.write_bytes(b"II*\x00" + b"\xff" * 20)
    cases.append(([junk], ["junk.tif", "cannot read as TIFF"]))
    good = tmp_path / "good.tif"
    tifffile.imwrite(good, np.zeros(SHAPE, np.uint16))
    dark = tmp_path / "dark.tif"
    tifffile.imwrite(dark, np.zeros((50, 50), np.uint16))
    cases.append(([good, "--dark", dark], ["dark.tif", "--dark", "50 x 50", "201 x 201"]))
    cases.append(([good, "--dark", tmp_path / "none.tif"], ["none.tif", "--dark"]))
    cases.append(([good, "--white", rgb], ["rgb.tif", "--white", "colour"]))
    black = tmp_path / "black.tif"
    tifffile.imwrite(black, np.zeros(SHAPE, np.uint16))
    cases.append(([good, "--white", black], ["black.tif", "no lit pixels"]))
    cases.append(([good, "--white-floor", "0.2"], ["--white-floor", "--white only"]))
    cases.append(([good, "--bit-depth", "0"], ["--bit-depth"]))
    h5 = write_h5(tmp_path / "r.h5", np.zeros(SHAPE, np.float32))
    cases.append(([h5, "--bit-depth", "12"], ["r.h5", "--bit-depth", "HDF5"]))
    cases.append(([good, "--sample", "1"], ["good.tif", "shards only"]))
    return cases


def test_bad_images_exit_2_naming_the_file_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "out" / "v.h5"
    for (src, *extra), words in _refusals(tmp_path):
        rc = run_cli(main, ["decode", "--input", str(src), "--config", TINY, "--out", str(out),
                            *map(str, extra)])  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 2, (src, extra, err)
        for w in words:
            assert w in err, (src, extra, w, err)
        assert "Traceback" not in err
        assert not out.exists() and not out.parent.exists()


def test_bare_png_and_vti_go_beside_the_output(tmp_path, tiny_model):
    q = np.round(raw_image(6).astype(np.float64) * 65535).astype(np.uint16)
    tifffile.imwrite(tmp_path / "raw.tif", q)
    rc, out = decode(tmp_path, tmp_path / "raw.tif", "--png")
    assert rc == 0 and (tmp_path / "v.png").stat().st_size > 1000
    vol = tmp_path / "vol.h5"
    argv = ["reconstruct", "--run", tiny_model, "--input", tmp_path / "raw.tif", "--out", vol,
            "--vti", "--device", "cpu"]  # fmt: skip
    assert run_cli(main, [str(a) for a in argv]) == 0
    assert (tmp_path / "vol.vti").stat().st_size > 0
    with h5py.File(vol) as f:
        assert f["volume"].shape == (71, 5, 5) and f.attrs["input"] == str(tmp_path / "raw.tif")


def test_reconstruct_refuses_a_colour_image_too(tmp_path, capsys, tiny_model):
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.zeros((*SHAPE, 3), np.uint8), "RGB").save(rgb)
    out = tmp_path / "vol.h5"
    rc = run_cli(main, ["reconstruct", "--run", str(tiny_model), "--input", str(rgb),
                        "--out", str(out), "--device", "cpu"])  # fmt: skip
    assert rc == 2 and "rgb.png" in capsys.readouterr().err and not out.exists()


def test_calibrate_takes_a_16_bit_tiff_white_image(tmp_path):
    """The white image as a camera would write it gives the calibration of the float image:
    each pixel is off by at most half a count, 0.5 / 65535 = 7.6e-6 of the lit level, which
    moves an intensity-weighted centre by at most 7.6e-6 x the sub-image radius (9.1 px) / the
    mean lit share (0.78) = 9e-5 px; 1e-3 px leaves room for the fit's non-linearity."""
    from lfsim.cli import main as lfsim_main
    from lftrain.data.calibrate import load_calibration

    white = tmp_path / "white.h5"
    assert run_cli(lfsim_main, ["white", "--config", TINY, "--out", str(white)]) == 0
    with h5py.File(white) as f:
        w = f["raw"][()]
    tifffile.imwrite(
        tmp_path / "white.tif", np.round(w.astype(np.float64) * 65535).astype(np.uint16)
    )
    grids = []
    for src in (white, tmp_path / "white.tif"):
        cal = tmp_path / f"{src.suffix[1:]}.json"
        argv = ["calibrate", "--input", str(src), "--config", TINY, "--out", str(cal)]
        assert run_cli(main, argv) == 0, src
        grids.append(load_calibration(cal))
    a, b = grids
    assert abs(a.pitch_px[0] - b.pitch_px[0]) < 1e-3 and abs(a.pitch_px[1] - b.pitch_px[1]) < 1e-3
    assert max(abs(x - y) for x, y in zip(a.centre_px, b.centre_px, strict=True)) < 1e-3
