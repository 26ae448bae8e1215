"""Calibration from white images of misaligned cameras with a real camera's faults (issue 13).

For each case a white image is rendered exactly (:func:`lfsim.tools.white.white_image` of a camera
whose MLA is rotated and shifted), spoiled by :func:`faulty_white` (vignetting, noise,
quantisation, hot and dead pixels, dark lenses), and calibrated twice from the *nominal*
(aligned) camera's grid, as a user with the drawings would: by :func:`lftrain.data.calibrate.calibrate_white`
and by the version-1 method (``git show 3573a47:lftrain/calibrate.py``, loaded as a temporary
module; it is skipped when git or that commit is missing). Printed per case: the largest and rms
distance of the model's sub-image centres from the truth (:func:`lfsim.camera.grids.lens_centres_px`)
over the fully lit lenses (disc wholly on the sensor, not dark), the median time per
calibration, the residual-field decision, and the same error with the residual field forced off
and on. The targets (issue 13): every fully lit lens within 0.05 px in every case, the aligned
exact case within 0.002 px.

Run: ``.venv/bin/python -m benchmarks.calibrate [--camera paper|small|both] [--repeats N]
[--json FILE]``. The machine's load average is printed before and after: under load the wall
times are not the machine's speed (the errors do not depend on it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.baseline import module_at
from lfsim.camera.config import Config
from lfsim.camera.grids import lens_centres_px
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.common.sysinfo import machine_name
from lfsim.tools.white import white_image

ROOT = Path(__file__).resolve().parents[1]

__all__ = [
    "faulty_white",
    "barrel_centres",
    "off_nominal",
    "misaligned",
    "fully_lit",
    "CASES",
    "main",
]


# ---- the faults ------------------------------------------------------------------------------


def faulty_white(
    raw: np.ndarray,
    *,
    centres_px: np.ndarray | None = None,
    radius_px: float = 0.0,
    falloff: float = 0.0,
    noise: float = 0.0,
    photons: float | None = None,
    bits: int | None = None,
    hot: float = 0.0,
    dead: float = 0.0,
    dark_lenses: int = 0,
    black_level: float = 0.0,
    blur_px: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """A real camera's white image made from an exact one (seeded, reproducible).

    Args:
        raw: (rows, cols) exact white image, 1 = a fully lit pixel.
        centres_px: (ny, nx, 2) true sub-image centres (col, row) px; needed for ``dark_lenses``.
        radius_px: the sub-image radius (px); a dark lens is dimmed within radius + 1.5 px.
        falloff: radial vignetting: ``V(r) = 1 - falloff (r / r_corner)^2``, r from the sensor's
            centre, r_corner its half-diagonal (0.5: the corners get half the light).
        noise: Gaussian noise, sigma as a fraction of a fully lit pixel (0.01 = 1 %).
        photons: shot noise: electrons of a fully lit pixel (Poisson), None for none.
        bits: quantisation to ``2^bits - 1`` levels at a fully lit pixel (after a black level).
        hot, dead: fractions of pixels stuck at full scale / at 0 (after quantisation).
        dark_lenses: that many lenses, drawn among those whose disc lies wholly on the sensor
            away from the border, dimmed to 2 % (dust, a dead lenslet).
        black_level: added to every pixel, as a fraction of a fully lit pixel.
        blur_px: a Gaussian blur of the sub-images (sigma, px; a soft rim from microlens
            diffraction or defocus), applied first. Outside issue 13's list of faults.

    Returns:
        (image, dark): float64 (rows, cols): the image in digital numbers when ``bits`` is given,
        else in fractions of a fully lit pixel; and the (kx, ky) of the dark lenses.
    """
    rng = np.random.default_rng(seed)
    img = np.asarray(raw, dtype=np.float64).copy()
    rows, cols = img.shape
    if blur_px:
        from scipy.ndimage import gaussian_filter

        img = gaussian_filter(img, blur_px)
    dark: list[tuple[int, int]] = []
    if dark_lenses:
        if centres_px is None:
            raise ValueError("dark_lenses needs centres_px")
        ny, nx = centres_px.shape[:2]
        inner = fully_lit(centres_px, radius_px + 20, (cols, rows))
        cand = np.argwhere(inner)
        pick = cand[rng.choice(len(cand), size=dark_lenses, replace=False)]
        yy, xx = np.mgrid[0:rows, 0:cols]
        for ky, kx in pick:
            cx, cy = centres_px[ky, kx]
            r0, r1 = int(cy - radius_px - 3), int(cy + radius_px + 4)
            c0, c1 = int(cx - radius_px - 3), int(cx + radius_px + 4)
            sub = np.hypot(xx[r0:r1, c0:c1] - cx, yy[r0:r1, c0:c1] - cy) <= radius_px + 1.5
            img[r0:r1, c0:c1][sub] *= 0.02
            dark.append((int(kx), int(ky)))
    if falloff:
        yy, xx = np.mgrid[0:rows, 0:cols]
        r2 = (xx - (cols - 1) / 2) ** 2 + (yy - (rows - 1) / 2) ** 2
        img *= 1.0 - falloff * r2 / (((cols - 1) / 2) ** 2 + ((rows - 1) / 2) ** 2)
    if photons:
        img = rng.poisson(img * photons) / photons
    if noise:
        img = img + rng.normal(0.0, noise, img.shape)
    img = img + black_level
    if bits:
        top = 2**bits - 1
        img = np.clip(np.rint(img * top), 0, top)
    else:
        top = 1.0
        img = np.clip(img, 0.0, None)
    if hot or dead:
        n = img.size
        flat = img.reshape(-1)
        flat[rng.choice(n, size=int(round(hot * n)), replace=False)] = top
        flat[rng.choice(n, size=int(round(dead * n)), replace=False)] = 0.0
    return img, dark


def fully_lit(centres_px: np.ndarray, radius_px: float, pixels: tuple[int, int]) -> np.ndarray:
    """(ny, nx) bool: the disc of ``radius_px`` about each centre lies wholly on the sensor."""
    cols, rows = pixels
    x, y = centres_px[..., 0], centres_px[..., 1]
    return (
        (x - radius_px >= -0.5)
        & (x + radius_px <= cols - 0.5)
        & (y - radius_px >= -0.5)
        & (y + radius_px <= rows - 0.5)
    )


def barrel_centres(
    centres_px: np.ndarray, corner_px: float, radius_px: float, pixels: tuple[int, int]
) -> np.ndarray:
    """A synthetic barrel distortion of the sub-image lattice: every centre c moves towards the
    sensor's centre o by ``k |c - o|^2 (c - o)``, k such that the farthest fully lit lens moves
    by ``corner_px``. The camera model has no such term (its sub-image centres are the chief
    rays through the lens centres); it stands for what a real MLA may add (pitch errors, a bowed
    array) to test whether the residual field finds it."""
    cols, rows = pixels
    o = np.array([(cols - 1) / 2, (rows - 1) / 2])
    d = centres_px - o
    r = np.hypot(d[..., 0], d[..., 1])
    r_max = float(r[fully_lit(centres_px, radius_px, pixels)].max())
    k = corner_px / r_max**3
    return centres_px - k * (r**2)[..., None] * d


def off_nominal(grid):
    """A nominal grid a calibration starts from when the drawings are a little off: ``grid``
    (a :class:`lftrain.data.decode.SubimageGrid`) with its pitch 2 % too long in x and 1.5 %
    too short in y, its centre 4 px off in x and -3 px in y, an 18 px sub-image diameter and the
    number of views left to the calibration."""
    return dataclasses.replace(
        grid,
        pitch_px=(grid.pitch_px[0] * 1.02, grid.pitch_px[1] * 0.985),
        centre_px=(grid.centre_px[0] + 4.0, grid.centre_px[1] - 3.0),
        diameter_px=18.0,
        views_per_axis=0,
    )


def misaligned(cfg: Config, rotation_deg: float, offset_px: tuple[float, float]) -> Config:
    """``cfg`` with its MLA rotated and shifted so that the sub-images move by ``offset_px``
    (the MLA offset is ``offset_px`` pixels times s_i / (s_i + s_mu))."""
    cam = Camera.from_config(cfg)
    g = (cam.image_distance + cam.mla_distance) / cam.image_distance
    off_um = tuple(float(v) * cfg.sensor.pixel_um / g for v in offset_px)
    mla = dataclasses.replace(cfg.mla, rotation_deg=float(rotation_deg), offset_um=off_um)
    return dataclasses.replace(cfg, mla=mla)


# ---- the cases -------------------------------------------------------------------------------

#: (name, rotation_deg, offset in pitches or px, faults); offsets given as ("pitch", x, y) are
#: fractions of the sub-image pitch, else px
CASES: list[tuple[str, float, tuple, dict]] = [
    ("aligned, exact", 0.0, (0.0, 0.0), {}),
    ("0.2 deg, (2.7, -4.1) px", 0.2, (2.7, -4.1), {}),
    (
        "-0.5 deg, (-6.3, 3.2) px, 30 % fall-off, 1 % noise, 12-bit",
        -0.5,
        (-6.3, 3.2),
        {"falloff": 0.3, "noise": 0.01, "bits": 12},
    ),
    (
        "+2 deg, (+0.45, -0.45) pitch, 50 % fall-off, 2 % noise + shot, 8-bit, hot/dead, 5 dark",
        2.0,
        ("pitch", 0.45, -0.45),
        {
            "falloff": 0.5,
            "noise": 0.02,
            "photons": 2000,
            "bits": 8,
            "hot": 1e-4,
            "dead": 1e-4,
            "dark_lenses": 5,
        },
    ),
    (
        "-2 deg, (-0.45, +0.45) pitch, 50 % fall-off, 2 % noise, 8-bit, hot/dead, 5 dark",
        -2.0,
        ("pitch", -0.45, 0.45),
        {"falloff": 0.5, "noise": 0.02, "bits": 8, "hot": 1e-4, "dead": 1e-4, "dark_lenses": 5},
    ),
    (
        "aligned, 0.5 px barrel at the corners (synthetic), exact",
        0.0,
        (0.0, 0.0),
        {"barrel_px": 0.5},
    ),
    (
        "0.5 deg, (3, -2) px, 0.5 px barrel, 30 % fall-off, 1 % noise, 12-bit",
        0.5,
        (3.0, -2.0),
        {"barrel_px": 0.5, "falloff": 0.3, "noise": 0.01, "bits": 12},
    ),
    (
        "1.2 deg, (5.0, 7.5) px, 20 % fall-off, shot noise, black level, 16-bit",
        1.2,
        (5.0, 7.5),
        {"falloff": 0.2, "photons": 20000, "bits": 16, "black_level": 0.01},
    ),
]


#: cases outside issue 13's list of faults, measured with ``--extra`` (no target)
EXTRA_CASES: list[tuple[str, float, tuple, dict]] = [
    (
        f"1 deg, (4, -3) px, blur {b} px, 30 % fall-off, 1 % noise, 12-bit",
        1.0,
        (4.0, -3.0),
        {"blur_px": b, "falloff": 0.3, "noise": 0.01, "bits": 12},
    )
    for b in (0.5, 1.0, 2.0)
]


def case_image(cfg: Config, case, seed: int = 1):
    """(image, truth (ny, nx, 2), fully lit (ny, nx), camera) of one case: the image in digital
    numbers when the case quantises, else 1 = a fully lit pixel."""
    _, rot, off, faults = case
    cam0 = Camera.from_config(cfg)
    if off and off[0] == "pitch":
        p = cam0.subimage_pitch / cam0.pixel
        off = (off[1] * p, off[2] * p)
    mcfg = misaligned(cfg, rot, off)
    cam = Camera.from_config(mcfg)
    faults = dict(faults)
    truth = lens_centres_px(mcfg)
    rho = cam.subimage_diameter / cam.pixel / 2
    barrel = faults.pop("barrel_px", 0.0)
    if barrel:
        truth = barrel_centres(truth, barrel, rho, cam.pixels)
        raw, _ = white_image(cam, centres_px=truth)
    else:
        raw, _ = white_image(cam)
    img, dark = faulty_white(raw, centres_px=truth, radius_px=rho, seed=seed, **faults)
    lit = fully_lit(truth, rho, cam.pixels)
    for kx, ky in dark:
        lit[ky, kx] = False
    return img, truth, lit, cam


def old_method():
    """The version-1 ``calibrate_white`` (git 3573a47, :func:`benchmarks.baseline.module_at`),
    or None when git cannot give it."""
    mod = module_at("3573a47", "lftrain/calibrate.py")
    return None if isinstance(mod, str) else mod.calibrate_white


def errors(model: np.ndarray, truth: np.ndarray, lit: np.ndarray) -> tuple[float, float]:
    e = np.hypot(*(model - truth)[lit].T)
    return float(e.max()), float(np.sqrt(np.mean(e**2)))


def run_cases(camera: str, repeats: int, v1, cases=CASES) -> list[dict]:
    from lftrain.data.calibrate import CalibrationError, calibrate_white
    from lftrain.data.decode import SubimageGrid

    cfg = load_config(ROOT / "configs" / f"{camera}.toml")
    nominal = SubimageGrid.from_camera(Camera.from_config(cfg))
    rows = []
    for case in cases:
        img, truth, lit, _ = case_image(cfg, case)
        times = []
        try:
            for _ in range(repeats):
                t0 = time.perf_counter()
                cal = calibrate_white(img, nominal)
                times.append(time.perf_counter() - t0)
        except CalibrationError as exc:  # an extra case may be refused: say so
            print(f"{camera:6s} {case[0][:60]:60s} refused: {str(exc)[:150]}", flush=True)
            rows.append({"camera": camera, "case": case[0], "refused": str(exc)})
            continue
        mx, rms = errors(cal.grid.lens_centres_px(), truth, lit)
        row = {
            "camera": camera,
            "case": case[0],
            "max_px": mx,
            "rms_px": rms,
            "time_s": statistics.median(times),
            "rotation_deg": cal.grid.rotation_deg,
            "field_kept": cal.residual_field is not None,
            "template": cal.coarse.get("template"),
            "lenses_used": cal.lenses_used,
            "excluded": cal.excluded(),
            "fully_lit": int(lit.sum()),
        }
        for mode in ("off", "on"):
            c2 = calibrate_white(img, nominal, residual_field=mode)
            row[f"max_px_field_{mode}"] = errors(c2.grid.lens_centres_px(), truth, lit)[0]
        if v1 is not None:
            t0 = time.perf_counter()
            try:
                # v1 wants a fully lit pixel ~1 (its diameter is the light per lens)
                old = v1(img / (2 ** case[3].get("bits", 0) - 1 or 1), nominal)
                row["v1_max_px"], row["v1_rms_px"] = errors(old.grid.lens_centres_px(), truth, lit)
            except (CalibrationError, ValueError, Exception) as exc:  # the old method may fail
                row["v1_max_px"] = row["v1_rms_px"] = float("nan")
                row["v1_error"] = str(exc)[:120]
            row["v1_time_s"] = time.perf_counter() - t0
        rows.append(row)
        print(_format(row), flush=True)
    return rows


def _format(r: dict) -> str:
    v1 = f" | v1 {r['v1_max_px']:9.3g} {r['v1_rms_px']:9.3g}" if "v1_max_px" in r else ""
    return (
        f"{r['camera']:6s} {r['case'][:60]:60s} max {r['max_px']:8.2e} rms {r['rms_px']:8.2e} px "
        f"{r['time_s']:6.1f} s rot {r['rotation_deg']:+.4f} field "
        f"{'kept' if r['field_kept'] else 'no  '} (off {r['max_px_field_off']:8.2e}, on "
        f"{r['max_px_field_on']:8.2e}) used {r['lenses_used']}/{r['fully_lit']}{v1}"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.calibrate", description=__doc__)
    ap.add_argument("--camera", choices=("paper", "small", "both"), default="both")
    ap.add_argument("--repeats", type=int, default=1, help="calibrations timed per case")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    ap.add_argument(
        "--extra",
        action="store_true",
        help="also the cases outside issue 13's faults (blurred sub-images), without a target",
    )
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    print(f"machine: {machine_name()}, {os.cpu_count()} CPUs, load average {load0[0]:.2f}")
    v1 = old_method()
    if v1 is None:
        print("(the version-1 method is not available: git show 3573a47 failed)")
    cams = ("small", "paper") if args.camera == "both" else (args.camera,)
    rows = []
    for cam in cams:
        rows += run_cases(cam, args.repeats, v1)
    extra = []
    if args.extra:
        print("outside issue 13's faults (no target):")
        for cam in cams:
            extra += run_cases(cam, args.repeats, v1, EXTRA_CASES)
    load1 = os.getloadavg()
    ok = all(r["max_px"] <= 0.05 for r in rows) and all(
        r["max_px"] <= 0.002 for r in rows if r["case"] == "aligned, exact"
    )
    print(
        f"targets (every fully lit lens within 0.05 px; aligned exact within 0.002 px): "
        f"{'met' if ok else 'NOT met'}; load average {load0[0]:.2f} before, {load1[0]:.2f} after "
        f"on {os.cpu_count()} CPUs"
    )
    if args.json:
        doc = {"rows": rows, "extra": extra, "load": [load0, load1]}
        Path(args.json).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
