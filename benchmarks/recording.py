"""``python -m benchmarks.recording``: a real camera's PIV recording made from the exact analytic
renderer, walked from the raw frames to the fields (docs/recording-to-fields.md), and the time
a series of pairs takes.

:func:`write_recording` renders image pairs of a known flow (``lfsim render --flow``) and writes
them as a camera would: 16-bit TIFFs holding 12-bit counts (``rec/run_0001_a.tif``,
``rec/run_0001_b.tif``, ...), with a dark level and fixed-pattern noise added
(``dark.tif``: the same without light), and a smooth fall-off across the field (vignetting,
1 - a r^2) that only the white image (``white.tif``: ``lfsim white``'s exact image under the
same fall-off) tells. The walk-through (:func:`walk`) then runs the commands of the page:
``lftrain calibrate`` on white.tif, ``lftrain piv`` on the frames (dark, white, calibration,
the shipped LF-DNN), and makes the page's figures from what they wrote (statistics.h5 and the
NetCDF through xarray when it is installed). ``--paper N`` times N pairs of the paper's camera
(3001^2 frames, ``models/paper``) through the same command.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"
#: the walk-through's flow: the small camera's cylinder wake of docs/piv.md at U = 50 mm/s
FLOW = "cylinder:d_mm=0.5,u_mm_s=50,y0_mm=-1.25"
DT = 0.003


def _cli(main, argv: list[str]) -> None:
    print("$ python -m", main.__module__.split(".")[0], shlex.join(argv), flush=True)
    rc = main(argv)
    if rc:
        raise SystemExit(f"{argv[0]} exited {rc}")


def write_recording(
    folder: str | os.PathLike[str],
    config: str = "small",
    pairs: int = 4,
    flow: str = FLOW,
    dt: float = DT,
    concentration: float = 0.6,
    seed: int = 2,
    bits: int = 12,
    dark_counts: float = 64.0,
    falloff: float = 0.3,
) -> dict[str, Path]:
    """The recording in ``folder`` (module docstring): returns {"pairs": the pair shards, "rec":
    the frames' folder, "dark", "white": the TIFFs}. Frame counts are
    ``round(0.9 (2^bits - 1 - dark) * raw * f + dark)``, f the fall-off; raw is lfsim's image
    (its brightest pixel 1), so the brightest particle image is 90 % of the range."""
    import tifffile

    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.cli import main as lfsim_main
    from lfsim.common.resources import config_path
    from lfsim.data.shards import read_pair
    from lfsim.tools.white import white_image

    folder = Path(folder)
    shards = folder / "pairs"
    argv = ["render", "--config", config, "--renderer", "analytic", "--count", str(pairs),
            "--flow", flow, "--dt", str(dt), "--concentration", str(concentration),
            "--seed", str(seed), "--quiet", "--out", str(shards)]  # fmt: skip
    _cli(lfsim_main, argv)
    cam = Camera.from_config(load_config(config_path(config)))
    white, _ = white_image(cam)
    n_rows, n_cols = white.shape
    y, x = np.mgrid[0:n_rows, 0:n_cols]
    r2 = ((x - (n_cols - 1) / 2) ** 2 + (y - (n_rows - 1) / 2) ** 2) / (((n_rows - 1) / 2) ** 2 * 2)
    fall = 1.0 - falloff * r2
    full = 2**bits - 1
    rng = np.random.default_rng(seed)
    dark = dark_counts + rng.normal(0.0, 4.0, white.shape)  # a level and fixed-pattern noise
    gain = 0.9 * (full - dark_counts - 20)

    def counts(img: np.ndarray) -> np.ndarray:
        read = rng.normal(0.0, 1.5, img.shape)  # read noise, counts
        return np.clip(np.round(gain * img * fall + dark + read), 0, full).astype(np.uint16)

    rec = folder / "rec"
    rec.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(folder / "dark.tif", counts(np.zeros_like(white)))
    tifffile.imwrite(folder / "white.tif", counts(white / white.max()))
    for pid in range(pairs):
        p = read_pair(shards, pid)
        for frame in ("a", "b"):
            tifffile.imwrite(rec / f"run_{pid + 1:04d}_{frame}.tif", counts(p[f"raw_{frame}"]))
    return {"pairs": shards, "rec": rec, "dark": folder / "dark.tif", "white": folder / "white.tif"}


def piv_argv(rec: dict[str, Path], out: Path, run: str, dt: float, extra=()) -> list[str]:
    """``lftrain piv`` on the recording's frames with its dark and white (12-bit counts)."""
    return ["piv", "--frames-a", str(rec["rec"] / "*_a.tif"),
            "--frames-b", str(rec["rec"] / "*_b.tif"), "--bit-depth", "12",
            "--dark", str(rec["dark"]), "--white", str(rec["white"]), "--run", run,
            "--dt", str(dt), "--device", "cpu", "--out", str(out), *extra]  # fmt: skip


def walk(folder: Path, pairs: int, figures: Path | None) -> dict:
    """The page's walk-through on the small camera; returns its figures (and writes the PNGs
    into ``figures`` when given)."""
    from lftrain.cli import main as lftrain_main

    rec = write_recording(folder, "small", pairs)
    cal = folder / "cal.json"
    _cli(lftrain_main, ["calibrate", "--input", str(rec["white"]), "--config", "small",
                        "--out", str(cal)])  # fmt: skip
    out = folder / "fields"
    t0 = time.perf_counter()
    _cli(lftrain_main, piv_argv(rec, out, str(ROOT / "models" / "small"), DT,
                                ["--calibration", str(cal), "--window", "8,8,16",
                                 "--format", "netcdf,tecplot", "--vti"]))  # fmt: skip
    seconds = time.perf_counter() - t0
    result = {"pairs": pairs, "seconds": seconds, "flow": FLOW, "dt_s": DT}
    result.update(_statistics(out / "statistics.h5"))
    if figures is not None:
        _figures(rec, out, figures)
    return result


def _statistics(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        count = f["valid_count"][()]
        v = f["v_mean_mm_s"][()]
        rms = [float(np.nanmean(f[f"{c}_rms_mm_s"][()])) for c in "uvw"]
        n = int(f.attrs["pairs"])
        x, y = f["x_mm"][()], f["y_mm"][()]
    # the free stream beside the wake (the outer columns) and the wake's centreline, downstream
    return {
        "valid_share": float(count.sum() / (count.size * n)),
        "v_free_mm_s": float(np.nanmean(v[:, :, [0, -1]])),
        "v_centre_mm_s": float(np.nanmean(v[:, y > 0.5][:, :, np.argmin(np.abs(x))])),
        "rms_mm_s": rms,
        "grid": list(count.shape),
    }


def _figures(rec: dict[str, Path], out: Path, figures: Path) -> None:
    import h5py
    import tifffile

    from lfsim.common.plots import pyplot, save_figure
    from lftrain.data.images import Normalisation, load_frame, load_raw

    plt = pyplot()
    figures.mkdir(parents=True, exist_ok=True)
    a = sorted(rec["rec"].glob("*_a.tif"))[0]
    norm = Normalisation(
        bit_depth=12, dark=load_frame(rec["dark"], "--dark", 12),
        white=load_frame(rec["white"], "--white", 12), dark_source="dark", white_source="white",
    )  # fmt: skip
    raw = tifffile.imread(a)
    corrected = load_raw(a, None, norm).raw
    fig, axes = plt.subplots(1, 2, figsize=(7.0, 3.3), dpi=80)
    for ax, img, title in ((axes[0], raw, f"{a.name} (12-bit counts)"),
                           (axes[1], corrected, "after dark and white")):  # fmt: skip
        im = ax.imshow(img, cmap="gray", interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, shrink=0.8)
    save_figure(fig, figures / "recording_frame.png")

    with h5py.File(out / "statistics.h5", "r") as f:
        x, y, z = f["x_mm"][()], f["y_mm"][()], f["z_mm"][()]
        k = len(z) // 2
        u, v = f["u_mean_mm_s"][k], f["v_mean_mm_s"][k]
        vrms = f["v_rms_mm_s"][k]
        count = f["valid_count"][k]
        n = int(f.attrs["pairs"])
    fig, axes = plt.subplots(1, 3, figsize=(10.0, 3.4), dpi=80)
    ext = [x[0], x[-1], y[0], y[-1]]
    X, Y = np.meshgrid(x, y)
    for ax, data, label in ((axes[0], v, "mean v (mm/s)"), (axes[1], vrms, "rms v' (mm/s)"),
                            (axes[2], count, f"valid vectors (of {n})")):  # fmt: skip
        im = ax.imshow(data, origin="lower", extent=ext, cmap="viridis", aspect="equal")
        fig.colorbar(im, ax=ax, shrink=0.85, label=label)
        ax.set_xlabel("x (mm)")
    axes[0].quiver(X, Y, u, v, color="white", pivot="mid", width=0.008)
    axes[0].set_ylabel("y (mm)")
    fig.suptitle(f"statistics.h5, z = {z[k]:.2f} mm", fontsize=10)
    save_figure(fig, figures / "recording_statistics.png")

    try:
        import xarray as xr
    except ImportError:
        print("xarray is not installed: no recording_xarray.png", file=sys.stderr)
        return
    with xr.open_dataset(out / "statistics.nc") as ds:
        profile = ds["v_mean_mm_s"].sel(y=ds.y[ds.y > 0.5]).mean(["z", "y"])
        fig, ax = plt.subplots(figsize=(4.5, 3.2), dpi=80)
        profile.plot(ax=ax, marker="o")
        ax.set_title("xarray: v across the wake (mean over z, y > 0.5 mm)", fontsize=9)
        save_figure(fig, figures / "recording_xarray.png")


def paper_timing(folder: Path, pairs: int, threads: int) -> dict:
    """``pairs`` pairs of the paper's camera as 12-bit TIFF frames through ``lftrain piv`` with
    models/paper: wall time of the whole command, the correlation's share (each field's
    ``seconds``), and the rest (reading, normalising, decoding, the network) per pair."""
    import h5py

    from lftrain.cli import main as lftrain_main

    rec = write_recording(folder, "paper", pairs, "uniform:u_mm_s=100,v_mm_s=-50,w_mm_s=50",
                          0.002, concentration=0.5, seed=8)  # fmt: skip
    out = folder / "fields"
    t0 = time.perf_counter()
    _cli(lftrain_main, piv_argv(rec, out, str(ROOT / "models" / "paper"), 0.002,
                                ["--torch-threads", str(threads)]))  # fmt: skip
    wall = time.perf_counter() - t0
    corr, done = [], []
    for p in sorted(out.glob("run_*.h5")):
        with h5py.File(p, "r") as f:
            corr.append(float(f.attrs["seconds"]))
        done.append(p.stat().st_mtime)
    # once set up (the network loaded, the white image's fall-off), a pair every this many s:
    # the time between consecutive fields
    steady = float(np.median(np.diff(done))) if len(done) > 1 else wall / pairs
    return {
        "pairs": pairs,
        "torch_threads": threads,
        "wall_s": wall,
        "per_pair_s": wall / pairs,
        "steady_per_pair_s": steady,
        "setup_and_first_pair_s": wall - steady * (pairs - 1),
        "correlation_per_pair_s": float(np.mean(corr)),
        "projected_100_pairs_min": (wall + steady * (100 - pairs)) / 60,
        "load_average": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.recording", description=__doc__)
    p.add_argument("--pairs", type=int, default=4, help="pairs of the walk-through (default 4)")
    p.add_argument("--figures", default=str(FIGURES), help="where the PNGs go ('' for none)")
    p.add_argument("--paper", type=int, default=0, metavar="N",
                   help="instead: time N pairs of the paper camera with models/paper")  # fmt: skip
    p.add_argument("--threads", type=int, default=2, help="--torch-threads of --paper (2)")
    p.add_argument("--keep", metavar="DIR", help="work in DIR (kept) instead of a temp folder")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep or tmp)
        if args.paper:
            result = paper_timing(folder, args.paper, args.threads)
        else:
            result = walk(folder, args.pairs, Path(args.figures) if args.figures else None)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
