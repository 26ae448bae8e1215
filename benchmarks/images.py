"""``python -m benchmarks.images``: what reading raw images as cameras write them costs, at paper
scale (3001^2), beside lfsim's HDF5 and the decode itself (docs/images.md).

One synthetic 16-bit image (a white image's sub-image pattern times sparse particle blobs, plus
2 counts of read noise, so the compressors see camera-like data) is written as HDF5 float32
(gzip, as ``lfsim white`` does), 16-bit TIFF (none, LZW, zlib) and 16-bit PNG. Each is read
through :func:`lftrain.data.images.load_raw` (decoded and normalised to [0, 1]), interleaved in every
repeat so that load changes hit all alike; medians and the ratio to the HDF5 read of the same
repeat are printed. Also: the SHA-256 a series records per source, the dark + white correction
(:class:`lftrain.data.images.Normalisation`), and one numpy decode of the image.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _image(rows: int = 3001):
    import numpy as np

    from lfsim.camera.load import load_config
    from lfsim.common.resources import config_path
    from lfsim.tools.white import white_image

    cfg = load_config(config_path("paper"))
    from lfsim.camera.optics import Camera

    white, _ = white_image(Camera.from_config(cfg))
    rng = np.random.default_rng(0)
    blobs = np.zeros_like(white)
    for r, c in rng.integers(0, rows, (20000, 2)):  # ~1 ppm worth of particle images
        blobs[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3] += rng.random()
    img = np.clip(white * blobs / max(blobs.max(), 1e-9) * 8, 0, 1)
    q = np.clip(np.round(img * 65535 + rng.normal(0, 2, img.shape)), 0, 65535).astype(np.uint16)
    return cfg, white.astype(np.float32), q


def tiff_against_hdf5_q(count: int = 2, bits: int = 12) -> list[dict]:
    """The shipped small-camera model (``models/small``) on exact analytic renders, once from
    the float32 image and once from that image quantised to ``bits`` in a 16-bit LZW TIFF
    (``--bit-depth``): Q (paper Eq. 5) between the two volumes and their largest difference.
    The quantisation is at most half a count, 0.5 / (2^bits - 1) of the brightest pixel."""
    import numpy as np
    import tifffile

    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.common.resources import config_path
    from lfsim.fields.particles import generate_particles
    from lfsim.renderers.analytic import render_image
    from lfsim.renderers.render import normalise
    from lftrain.data.images import Normalisation, load_raw
    from lftrain.evaluate.metrics import quality
    from lftrain.lfdnn.checkpoint import load_run_checkpoint
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor

    root = Path(__file__).resolve().parents[1]
    ck = load_run_checkpoint(root / "models" / "small")
    cfg = load_config(config_path("small"))
    cam = Camera.from_config(cfg)
    rec = LFDNNReconstructor(ck, device="cpu")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(count):
            table = generate_particles(cfg, 0.5, 100 + i)
            raw, _ = normalise(render_image(cam, table)[0])
            path = Path(tmp) / f"frame{i}.tif"
            q = np.round(raw.astype(np.float64) * (2**bits - 1)).astype(np.uint16)
            tifffile.imwrite(path, q, compression="lzw")
            a = rec(raw).volume
            b = rec(load_raw(path, norm=Normalisation(bit_depth=bits)).raw).volume
            rows.append({"Q": quality(b, a), "max_abs_diff": float(np.abs(a - b).max()),
                         "max": float(a.max())})  # fmt: skip
    return rows


def white_q(count: int = 4, falloff: float = 0.3) -> dict[str, list[float]]:
    """What --white does to the shipped small-camera model's reconstructions: Q (paper Eq. 5)
    against the true volume (the run's own target model) of exact analytic renders
    (C = 0.5 ppm), for the image as rendered; with a radial fall-off ``1 - falloff (r /
    r_corner)^2`` left uncorrected; corrected with the white image of that camera (lfsim's exact
    white image times the same fall-off) in lens mode; and in pixel mode (a flat field, which
    does not depend on the fall-off: it divides it out with the sub-image profile)."""
    import numpy as np

    from lfsim.camera.grids import VoxelGrid
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.common.resources import config_path
    from lfsim.fields.particles import generate_particles
    from lfsim.renderers.analytic import render_image
    from lfsim.renderers.render import normalise
    from lfsim.tools.white import white_image
    from lftrain.data.images import Normalisation
    from lftrain.evaluate.metrics import quality
    from lftrain.lfdnn.checkpoint import load_run_checkpoint
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor

    root = Path(__file__).resolve().parents[1]
    ck = load_run_checkpoint(root / "models" / "small")
    cfg = load_config(config_path("small"))
    cam = Camera.from_config(cfg)
    rec = LFDNNReconstructor(ck, device="cpu")
    grid = VoxelGrid.from_config(cfg)
    white, _ = white_image(cam)
    rows, cols = white.shape
    y, x = np.mgrid[0:rows, 0:cols]
    r2 = ((x - (cols - 1) / 2) ** 2 + (y - (rows - 1) / 2) ** 2) / (((cols - 1) / 2) ** 2 * 2)
    fall = (1 - falloff * r2).astype(np.float32)
    vignetted_white = (white * fall).astype(np.float32)
    lens = Normalisation(white=vignetted_white, white_source="white")
    pixel = Normalisation(white=vignetted_white, white_source="white", white_mode="pixel")
    out: dict[str, list[float]] = {
        "as rendered": [], "fall-off, uncorrected": [], "fall-off, --white (lens)": [],
        "fall-off, --white-mode pixel": [],
    }  # fmt: skip
    for i in range(count):
        table = generate_particles(cfg, 0.5, 200 + i)
        raw, _ = normalise(render_image(cam, table)[0])
        truth = ck["run"].target.voxelize(table, grid).volume
        seen = raw * fall
        images = (raw, seen, lens.apply(seen, "raw"), pixel.apply(seen, "raw"))
        for key, img in zip(out, images, strict=True):
            out[key].append(quality(rec(img).volume, truth))
    return out


def main(argv: list[str] | None = None) -> int:
    import hashlib

    import h5py
    import numpy as np
    import tifffile
    from PIL import Image

    from lfsim.camera.optics import Camera
    from lfsim.common.sysinfo import machine_name
    from lftrain.data.decode import SubimageGrid, decoder_for, volume_crop
    from lftrain.data.images import Normalisation, load_raw

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats (default 5)")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    cfg, white, q = _image()
    tmp = Path(tempfile.mkdtemp(prefix="lftrain-images-bench-"))
    files = {}
    files["HDF5 float32 (gzip 4)"] = tmp / "raw.h5"
    with h5py.File(files["HDF5 float32 (gzip 4)"], "w") as f:
        f.create_dataset("raw", data=q / np.float32(65535), compression="gzip", compression_opts=4)
    for name, kw in (
        ("none", {}),
        ("LZW", {"compression": "lzw"}),
        ("zlib", {"compression": "zlib"}),
    ):
        files[f"TIFF 16-bit, {name}"] = tmp / f"raw-{name}.tif"
        tifffile.imwrite(files[f"TIFF 16-bit, {name}"], q, **kw)
    files["PNG 16-bit"] = tmp / "raw.png"
    Image.fromarray(q).save(files["PNG 16-bit"])
    dark = np.full(q.shape, 2 / 65535, np.float32)
    prepare = []
    for _ in range(4):  # the first (scipy's import, page faults) is a warm-up
        t0 = time.perf_counter()
        norm = Normalisation(dark=dark, white=white, dark_source="dark", white_source="white")
        prepare.append(time.perf_counter() - t0)
    prepare_s = statistics.median(prepare[1:])
    grid = SubimageGrid.from_camera(Camera.from_config(cfg))
    dec = decoder_for(grid, volume_crop(cfg))
    raw0 = load_raw(files["TIFF 16-bit, none"]).raw
    dec(raw0)  # warm-up: the taps are built once
    times: dict[str, list[float]] = {k: [] for k in files}
    extra: dict[str, list[float]] = {"sha256 of the LZW TIFF's bytes": [], "dark + white": [],
                                     "decode (numpy)": []}  # fmt: skip
    for _ in range(args.repeats + 1):  # the first round is a warm-up
        for k, path in files.items():
            t0 = time.perf_counter()
            load_raw(path)
            times[k].append(time.perf_counter() - t0)
        data = files["TIFF 16-bit, LZW"].read_bytes()
        t0 = time.perf_counter()
        hashlib.sha256(data).hexdigest()
        extra["sha256 of the LZW TIFF's bytes"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        norm.apply(raw0, "bench")
        extra["dark + white"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        dec(raw0)
        extra["decode (numpy)"].append(time.perf_counter() - t0)
    load1 = os.getloadavg()
    base = [t for t in times["HDF5 float32 (gzip 4)"][1:]]
    print(f"lftrain raw-image reading, paper scale {q.shape[0]}^2, {machine_name()}")
    print(f"median of {args.repeats} (interleaved, after one warm-up round); load average "
          f"{load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} CPUs")  # fmt: skip
    print(f"   {'read + normalise':<34} {'MB':>6} {'ms':>8} {'vs HDF5 (same repeat)':>22}")
    for k, path in files.items():
        t = times[k][1:]
        ratio = statistics.median(a / b for a, b in zip(t, base, strict=True))
        print(f"   {k:<34} {path.stat().st_size / 1e6:6.1f} {1e3 * statistics.median(t):8.1f} "
              f"{ratio:22.2f}")  # fmt: skip
    for k, t in extra.items():
        print(f"   {k:<34} {'':>6} {1e3 * statistics.median(t[1:]):8.1f}")
    print(f"   {'white prepared (lens mode), once':<34} {'':>6} {1e3 * prepare_s:8.1f}"
          f"   (sub-image period found: {norm.white_period_px:.3f} px)")  # fmt: skip
    for p in files.values():
        p.unlink()
    tmp.rmdir()
    print("\nmodels/small on exact renders (C = 0.5 ppm): the float32 image against the same image"
          " as a 12-bit LZW TIFF read with --bit-depth 12")  # fmt: skip
    for i, r in enumerate(tiff_against_hdf5_q()):
        print(f"   image {i}: Q = {r['Q']:.8f}, largest voxel difference {r['max_abs_diff']:.2e} "
              f"(volume max {r['max']:.3f})")  # fmt: skip
    q = white_q()
    print("\nmodels/small, Q against the true volume of 4 exact renders (C = 0.5 ppm); the "
          "fall-off is 30 % at the sensor's corners")  # fmt: skip
    for key, values in q.items():
        print(f"   {key:<30} mean Q {statistics.mean(values):.4f}   per image "
              + " ".join(f"{v:.4f}" for v in values))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
