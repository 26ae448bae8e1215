"""``lftrain piv`` against OpenPIV's 3-D correlator on the same volume pairs (issue 26, item 4).

OpenPIV (``openpiv.pyprocess3D.extended_search_area_piv3D``, a single FFT pass with a 3-point
Gaussian peak fit) is an optional benchmark dependency (``pip install openpiv``, the extra
``bench`` of pyproject.toml); the library never imports it, and this section says so and stops
when it is missing. In one process, on pinned synthetic pairs of the paper's grid (141 x 141 x 71
voxels, Gaussian particles of sigma 1 voxel, ~10 per 16^3 window; :mod:`lftrain.piv.synthetic`):

* accuracy: the RMS error of the worst component (voxels) over every vector, for a uniform
  sub-voxel shift, a sine shear (x-displacement 1.5 sin(2 pi y / 64)) and a uniform shift of
  5.3 / 3.6 / 2.2 voxels. lftrain: 16^3 windows, 50 % overlap, 3 passes (the defaults). OpenPIV:
  16^3 windows, overlap 8, search 16^3 and 32^3;
* time (medians after a warm-up): OpenPIV's single pass; lftrain's correlation in the library
  (3 passes, cubic and linear deformation); the whole ``python -m lftrain piv`` command on the
  pair written as VOLUME.h5 files (start-up, reading, 3 passes, writing FIELD.h5), and its
  start-up alone (``lftrain piv --help``);
* the ratios from the same run: the command's time over OpenPIV's single pass (32^3 search), and
  OpenPIV's RMS over lftrain's (issue 26: <= 2 and >= 4).

OpenPIV's output axes are not this project's: the component and sign of each of its arrays are
found on the large uniform shift (three distinct components) and checked to be a permutation.
"""

from __future__ import annotations

import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lfsim.common.io import hdf5_bytes, write_bytes
from lftrain.piv.core import PIVSettings, correlate_volumes
from lftrain.piv.synthetic import synthetic_pair, uniform

PAPER_SHAPE = (71, 141, 141)
ROOT = Path(__file__).resolve().parents[1]
#: issue 26's targets: the whole command within 2x OpenPIV's single pass, at 4x its accuracy
TARGET_TIME_RATIO = 2.0
TARGET_ACCURACY_RATIO = 4.0
WINDOW, OPENPIV_OVERLAP = 16, 8


def _shear(pts: np.ndarray) -> np.ndarray:
    d = np.zeros_like(pts, dtype=np.float64)
    d[:, 0] = 1.5 * np.sin(2 * np.pi * pts[:, 1] / 64.0)
    return d


CASES = {
    "uniform sub-voxel shift": uniform((0.3, -0.2, 0.15)),
    "sine wave, shear": _shear,
    "uniform 5.3 / 3.6 / 2.2 voxels": uniform((5.3, 3.6, 2.2)),
}


def available() -> bool:
    return importlib.util.find_spec("openpiv") is not None


def _openpiv(a: np.ndarray, b: np.ndarray, search: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenPIV's single pass on volumes [z, y, x]: its (3, ...) raw outputs (u, v, w as it names
    them) and its (3, ...) window centres (x, y, z voxels), on arrays indexed [x, y, z]."""
    import openpiv.pyprocess3D as p3  # optional: benchmark only

    fa = np.ascontiguousarray(a.transpose(2, 1, 0), dtype=np.float64)
    fb = np.ascontiguousarray(b.transpose(2, 1, 0), dtype=np.float64)
    u, v, w = p3.extended_search_area_piv3D(
        fa, fb, window_size=(WINDOW,) * 3, overlap=(OPENPIV_OVERLAP,) * 3,
        search_area_size=(search,) * 3, subpixel_method="gaussian",
    )  # fmt: skip
    # its window centres: it calls the first input axis y and the second x (our x and y here)
    cx, cy, cz = p3.get_coordinates(fa.shape, (search,) * 3, (WINDOW,) * 3, (OPENPIV_OVERLAP,) * 3)
    return np.stack([u, v, w]).astype(np.float64), np.stack([cy, cx, cz]).astype(np.float64)


def _axes(raw: np.ndarray, shift_xyz) -> list[tuple[int, float]]:
    """For each of x, y, z: (which OpenPIV array, its sign), from a uniform shift whose three
    components differ."""
    means = np.nanmean(raw.reshape(3, -1), axis=1)
    out = []
    for comp in shift_xyz:
        k = int(np.argmin([min(abs(m - comp), abs(m + comp)) for m in means]))
        out.append((k, 1.0 if abs(means[k] - comp) < abs(means[k] + comp) else -1.0))
    if sorted(k for k, _ in out) != [0, 1, 2]:
        raise RuntimeError(f"OpenPIV's axes could not be told apart (means {means})")
    return out


def _worst_rms(measured_xyz: np.ndarray, truth_xyz: np.ndarray) -> float:
    err = measured_xyz - truth_xyz
    return float(max(np.sqrt(np.nanmean(err[c] ** 2)) for c in range(3)))


def _lftrain_rms(pair, fn, settings: PIVSettings) -> float:
    last = correlate_volumes(pair.a, pair.b, settings)[-1]
    g = last.grid
    zc, yc, xc = np.meshgrid(*(g.centres(ax) for ax in range(3)), indexing="ij")
    pts = np.stack([xc.ravel(), yc.ravel(), zc.ravel()], axis=1)
    truth = np.asarray(fn(pts)).T.reshape(3, *g.shape)
    return _worst_rms(last.disp_zyx[::-1], truth)


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _write_volume(path: Path, data: np.ndarray) -> None:
    def fill(f) -> None:
        f.create_dataset("volume", data=data.astype(np.float32))
        f.attrs["origin_mm"] = [0.0, 0.0, 0.0]
        f.attrs["spacing_mm"] = [1.0, 1.0, 1.0]

    write_bytes(path, hdf5_bytes(fill))


def run(repeats: int = 3) -> dict:
    """The comparison (module docstring); prints a table and returns the figures."""
    if not available():
        print("\nopenpiv: not installed (pip install openpiv): the comparison is skipped")
        return {"skipped": "openpiv is not installed"}
    import openpiv  # optional: benchmark only

    print(f"\nlftrain piv against OpenPIV {openpiv.__version__} (3-D, single pass), "
          f"{PAPER_SHAPE[2]} x {PAPER_SHAPE[1]} x {PAPER_SHAPE[0]} voxels")  # fmt: skip
    pairs = {name: synthetic_pair(PAPER_SHAPE, fn, sigma_vox=1.0, per_window=10, seed=7 + i)
             for i, (name, fn) in enumerate(CASES.items())}  # fmt: skip
    big = "uniform 5.3 / 3.6 / 2.2 voxels"
    axes = {s: _axes(_openpiv(pairs[big].a, pairs[big].b, s)[0], (5.3, 3.6, 2.2)) for s in (16, 32)}
    rows = {}
    print(f"   {'case':32s} {'lftrain':>9s} {'OpenPIV 16':>11s} {'OpenPIV 32':>11s}  (worst component's RMS, voxels)")  # fmt: skip
    for name, fn in CASES.items():
        pair = pairs[name]
        row = {"lftrain": _lftrain_rms(pair, fn, PIVSettings())}
        for s in (16, 32):
            raw, centres = _openpiv(pair.a, pair.b, s)
            xyz = np.stack([sign * raw[k] for k, sign in axes[s]])
            truth = np.asarray(fn(centres.reshape(3, -1).T)).T.reshape(xyz.shape)
            row[f"openpiv_{s}"] = _worst_rms(xyz, truth)
        rows[name] = row
        print(f"   {name:32s} {row['lftrain']:9.3f} {row['openpiv_16']:11.3f} {row['openpiv_32']:11.3f}")  # fmt: skip

    pair = pairs[big]
    times = {
        "openpiv_16": _median_time(lambda: _openpiv(pair.a, pair.b, 16), repeats),
        "openpiv_32": _median_time(lambda: _openpiv(pair.a, pair.b, 32), repeats),
        "lftrain_3_passes_cubic": _median_time(
            lambda: correlate_volumes(pair.a, pair.b, PIVSettings()), repeats),
        "lftrain_3_passes_linear": _median_time(
            lambda: correlate_volumes(pair.a, pair.b, PIVSettings(interpolation="linear")),
            repeats),
    }  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        va, vb, out = Path(tmp) / "a.h5", Path(tmp) / "b.h5", Path(tmp) / "field.h5"
        _write_volume(va, pair.a)
        _write_volume(vb, pair.b)

        def command(*extra: str) -> None:
            subprocess.run([sys.executable, "-m", "lftrain", "piv", *extra], cwd=ROOT,
                           check=True, capture_output=True)  # fmt: skip
            out.unlink(missing_ok=True)

        times["command_startup_help"] = _median_time(lambda: command("--help"), repeats)
        times["command_3_passes"] = _median_time(
            lambda: command("--a", str(va), "--b", str(vb), "--out", str(out)), repeats)
        times["command_3_passes_linear"] = _median_time(
            lambda: command("--a", str(va), "--b", str(vb), "--out", str(out),
                            "--interpolation", "linear"), repeats)  # fmt: skip
    worst = {k: max(r[k] for r in rows.values()) for k in ("lftrain", "openpiv_16", "openpiv_32")}
    ratios = {
        "command_over_openpiv_32": times["command_3_passes"] / times["openpiv_32"],
        "command_over_openpiv_16": times["command_3_passes"] / times["openpiv_16"],
        "openpiv_32_rms_over_lftrain": worst["openpiv_32"] / worst["lftrain"],
        "openpiv_16_rms_over_lftrain": worst["openpiv_16"] / worst["lftrain"],
    }
    print(f"   time, median of {repeats} after a warm-up (s):")
    for k, v in times.items():
        print(f"     {k:28s} {v:7.3f}")
    print(f"   the command over OpenPIV's single pass: {ratios['command_over_openpiv_32']:.1f}x "
          f"(32^3 search; target <= {TARGET_TIME_RATIO:g}), {ratios['command_over_openpiv_16']:.1f}x "
          f"(16^3 search)")  # fmt: skip
    print(f"   OpenPIV's worst RMS over lftrain's: {ratios['openpiv_32_rms_over_lftrain']:.1f}x "
          f"(32^3 search; target >= {TARGET_ACCURACY_RATIO:g}), "
          f"{ratios['openpiv_16_rms_over_lftrain']:.1f}x (16^3)")  # fmt: skip
    print(f"   start-up (lftrain piv --help): {times['command_startup_help']:.2f} s (target <= 0.5)")
    return {"openpiv": openpiv.__version__, "rms": rows, "seconds": times, "ratios": ratios,
            "repeats": repeats}  # fmt: skip


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
