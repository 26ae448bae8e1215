"""The 3-D correlator (lftrain.piv) against known truth, and its speed (docs/piv.md).

Prints (pinned seeds; synthetic Gaussian particles integrated over voxels, lftrain.piv.synthetic):

1. uniform shifts of n + f voxels, f from -0.5 to 0.5, along (1, -1, 1), for sigma = 0.5, 0.75,
   1, 1.5 voxel at ~10 particles per 16^3 window: bias and RMS per component, against the
   targets (sigma = 1: RMS <= 0.05 voxel, |bias| <= 0.02 voxel, issue 12);
2. peak locking: volumes whose displacement 1 + f ramps f from 0 to 1 across the volume, so
   that every window has its own sub-voxel part: the histogram of the measured sub-voxel parts
   against the true ones, and the mean error by f (the S-curve), 3 passes against a single pass;
3. flows: solid-body rotation (about z and about x), a Lamb-Oseen vortex (axis y) and ABC fields
   of wavelength 32 ... 128 voxels: RMS error per component and the amplitude ratio (the
   regression slope of measured on true), beside sinc(W / lambda), the response of one pass of
   a W-voxel top-hat window;
4. speed: one paper-scale pair (141 x 141 x 71 voxels, 16^3 windows, 50 % overlap, 3 passes) and
   a single-pass FFT correlation of the same pair in the same process (medians after a
   warm-up), the peak memory (tracemalloc peak during a 3-pass call, and the process's maximum
   RSS), the load average before and after (this machine is shared: figures under load are not
   its speed).

5. small: the small camera's grid (25 x 25 x 71 voxels): uniform shifts for windows 8^3,
   8 x 8 x 16, 12 x 12 x 24 and 16^3, sigma 0.75 and 1 voxel, C = 0.1 ... 1 ppm (the window of
   ``lftrain evaluate --flows``).

6. threads (only when asked): MART on one small-camera image with 1 and 2 torch threads (the
   default of ``lftrain evaluate --flows --torch-threads``).

7. uncertainty: the coverage of the per-vector uncertainty (lftrain.piv.uncertainty): the share
   of vectors whose true error lies within +-1 sigma, per component, on uniform, Lamb-Oseen and
   cylinder-wake pairs (48^3, 16^3 windows, 3 passes) at mu = 0 and 0.05 (noise on the volumes),
   on the report seeds 2000-2007 (the lag box LAGS and FILTER_KAPPA were chosen on seeds
   1000-1003); of sigma (the random error) and of sqrt(sigma^2 + b^2) with b the window's
   filtering bias (lftrain.piv.uncertainty.filtering_bias, a diagnostic not in sigma) at
   kappa = FILTER_KAPPA and at 1 (the one-pass top-hat).

8. ensemble: 20 pairs of one steady flow at 0.1 ppm on the small camera's grid (8 x 8 x 16
   windows, 1.4 particles per window): the RMS error of the ensemble correlation against the
   mean of the 20 single-pair fields' RMS, and against the RMS of their averaged field.

9. openpiv (by default, where ``openpiv`` is installed: ``pip install openpiv``, the extra
   ``bench``): lftrain piv against OpenPIV's 3-D single pass on the same paper-grid pairs, the
   accuracy, the library's and the whole command's time and its start-up, and the ratios from
   the same run (:mod:`benchmarks.piv_openpiv`).

10. predictor (only when asked): the predictor filter (PIVSettings.predictor_filter: none,
   [1, 2, 1] / 4, Gaussian) on noisy uniform pairs at 2, 3 and 5 passes (RMS, coverage of
   sigma) and on the ABC flows and a small vortex core at 3 passes (the slope).

Run: ``.venv/bin/python -m benchmarks.piv [--quick]
[--only shifts,locking,flows,speed,small,threads,uncertainty,ensemble,predictor,openpiv]
[--repeats N] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import time
import tracemalloc
from pathlib import Path

import numpy as np

from benchmarks import piv_openpiv
from benchmarks.baseline import module_at
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.common.io import write_bytes
from lfsim.common.sysinfo import machine_name
from lfsim.fields.particles import generate_particles
from lfsim.renderers.render import normalise, render_analytic
from lftrain.methods.weights import build_weights
from lftrain.piv.core import PIVSettings, correlate_ensemble, correlate_volumes
from lftrain.piv.synthetic import (
    abc_flow,
    cylinder_wake,
    lamb_oseen,
    solid_body_rotation,
    synthetic_pair,
    uniform,
)
from lftrain.piv.uncertainty import FILTER_KAPPA, filtering_bias

#: issue 12's targets for the correlator alone (16^3, sigma = 1 voxel, ~10 particles / window)
TARGET_RMS_VOX = 0.05
TARGET_BIAS_VOX = 0.02
#: issue 12's speed targets (paper-scale pair, 3 passes, this 2-core CPU)
TARGET_SECONDS = 2.0
TARGET_PEAK_GB = 2.0
PAPER_SHAPE = (71, 141, 141)


def _truth(disp_fn, result) -> np.ndarray:
    """The true displacement (u, v, w) at the window centres of a pass result."""
    g = result.grid
    zc, yc, xc = np.meshgrid(*(g.centres(a) for a in range(3)), indexing="ij")
    pts = np.stack([xc.ravel(), yc.ravel(), zc.ravel()], axis=1)
    return np.asarray(disp_fn(pts)).T.reshape(3, *g.shape)


def _measured(result) -> np.ndarray:
    return result.disp_zyx[::-1]  # (u, v, w)


# ---- 1. uniform shifts -----------------------------------------------------------------------


def _rms_and_slope(disp_fn, result) -> tuple[np.ndarray, np.ndarray]:
    """(3,) RMS error and (3,) slope of measured on true (least squares through 0; NaN for a
    component whose truth is 0 everywhere) of (u, v, w) at the window centres of a pass."""
    t, d = _truth(disp_fn, result).reshape(3, -1), _measured(result).reshape(3, -1)
    rms = np.sqrt(((d - t) ** 2).mean(axis=1))
    den = (t**2).sum(axis=1)
    slope = np.where(den > 1e-9, (d * t).sum(axis=1) / np.where(den > 1e-9, den, 1), np.nan)
    return rms, slope


def uniform_shifts(quick: bool) -> list[dict]:
    shape = (48, 48, 48) if quick else (64, 64, 64)
    sigmas = (1.0,) if quick else (0.5, 0.75, 1.0, 1.5)
    fracs = np.linspace(-0.5, 0.5, 5 if quick else 11)
    n = 2
    direction = np.array([1.0, -1.0, 1.0])
    rows = []
    print(
        f"\n1. uniform shifts of (n + f) (1, -1, 1) voxels, n = {n}, volume {shape[::-1]} (x y z),"
    )
    print("   16^3 windows, 50 % overlap, 3 passes (32^3, 16^3, 16^3), ~10 particles / window")
    print(
        f"   {'sigma':>5} {'f':>6} | {'bias u':>7} {'bias v':>7} {'bias w':>7} | {'rms u':>6} {'rms v':>6} {'rms w':>6} | flagged"
    )
    for sigma in sigmas:
        errs = []
        for i, f in enumerate(fracs):
            shift = (n + f) * direction
            pair = synthetic_pair(
                shape, uniform(shift), sigma_vox=sigma, per_window=10, seed=100 + i
            )
            res = correlate_volumes(pair.a, pair.b, PIVSettings())[-1]
            e = _measured(res) - shift[:, None, None, None]
            errs.append(e.reshape(3, -1))
            bias = e.reshape(3, -1).mean(axis=1)
            rms = np.sqrt((e.reshape(3, -1) ** 2).mean(axis=1))
            flagged = int(np.count_nonzero(res.flags))
            rows.append({"sigma_vox": sigma, "f": float(f), "bias": bias.tolist(), "rms": rms.tolist(),
                         "flagged": flagged, "vectors": int(res.flags.size)})  # fmt: skip
            print(f"   {sigma:5.2f} {f:+6.2f} | {bias[0]:+7.4f} {bias[1]:+7.4f} {bias[2]:+7.4f} | "
                  f"{rms[0]:6.4f} {rms[1]:6.4f} {rms[2]:6.4f} | {flagged}/{res.flags.size}")  # fmt: skip
        allerr = np.concatenate(errs, axis=1)
        rms_all = np.sqrt((allerr**2).mean(axis=1))
        max_bias = np.max(np.abs([r["bias"] for r in rows if r["sigma_vox"] == sigma]), axis=0)
        summary = {
            "sigma_vox": sigma,
            "summary": True,
            "rms": rms_all.tolist(),
            "max_abs_bias": max_bias.tolist(),
        }
        rows.append(summary)
        line = f"   sigma {sigma:g}: RMS over all f (u, v, w) = {', '.join(f'{v:.4f}' for v in rms_all)}; max |bias| = {', '.join(f'{v:.4f}' for v in max_bias)}"
        if sigma == 1.0:
            ok_rms = bool(np.all(rms_all <= TARGET_RMS_VOX))
            ok_bias = bool(np.all(max_bias <= TARGET_BIAS_VOX))
            summary.update(target_rms_met=ok_rms, target_bias_met=ok_bias)
            line += (f"\n   target (sigma 1): RMS <= {TARGET_RMS_VOX}: {'MET' if ok_rms else 'NOT MET'}; "
                     f"|bias| <= {TARGET_BIAS_VOX}: {'MET' if ok_bias else 'NOT MET'}")  # fmt: skip
        print(line)
    return rows


# ---- 2. peak locking -------------------------------------------------------------------------


def _ramps(shape_zyx):
    """u, v, w = 1 + f with f a linear ramp from -0.25 to 1.25 across the volume (the window
    centres then cover every sub-voxel part), along a different diagonal per component: every
    window has its own sub-voxel part, and the gradient (< 0.02 voxel per voxel) is linear,
    which a symmetric window measures without bias."""
    nz, ny, nx = shape_zyx
    dirs = np.array([[1.0, 2.0, 4.0], [4.0, 1.0, 2.0], [2.0, 4.0, 1.0]])  # (component, x y z)
    span = dirs @ np.array([nx - 1, ny - 1, nz - 1], dtype=np.float64)

    def d(p: np.ndarray) -> np.ndarray:
        return 0.75 + 1.5 * (p @ dirs.T) / span

    return d


def peak_locking(quick: bool) -> dict:
    volumes = 2 if quick else 6
    shape = (48, 48, 48) if quick else (64, 64, 64)
    fn = _ramps(shape)
    true, meas = [], {"3 passes": [], "1 pass": []}
    for i in range(volumes):
        pair = synthetic_pair(shape, fn, sigma_vox=1.0, per_window=10, seed=500 + i)
        for key, s in (("3 passes", PIVSettings()), ("1 pass", PIVSettings(passes=1))):
            res = correlate_volumes(pair.a, pair.b, s)[-1]
            meas[key].append(_measured(res).ravel())
        true.append(_truth(fn, res).ravel())
    t = np.concatenate(true)
    bins = np.linspace(0.0, 1.0, 11)
    print(
        f"\n2. peak locking: {volumes} volumes {shape[::-1]}, u, v, w = 1 + f with f ramping from -0.25"
    )
    print(
        "   to 1.25 across the volume (a different diagonal per component; sigma 1 voxel, ~10 / window):"
    )
    print(
        "   histogram of the sub-voxel parts, 10 bins over [0, 1), 1 = as many as the true values have;"
    )
    print("   and the mean error in each bin of the true f (the peak-locking S-curve), voxels:")
    ht, _ = np.histogram(np.mod(t, 1.0), bins=bins)
    out: dict = {"values": int(t.size), "true_hist": ht.tolist()}
    for key, parts in meas.items():
        m = np.concatenate(parts)
        hm, _ = np.histogram(np.mod(m, 1.0), bins=bins)
        rel = hm / np.maximum(ht, 1)
        k = np.clip(np.digitize(np.mod(t, 1.0), bins) - 1, 0, 9)
        err = m - t
        curve = np.array([err[k == j].mean() if np.any(k == j) else np.nan for j in range(10)])
        out[key] = {"hist_rel": rel.tolist(), "bias_by_f": curve.tolist(),
                    "rms": float(np.sqrt(np.mean(err**2)))}  # fmt: skip
        print(f"   {key:>8} histogram: " + " ".join(f"{v:6.2f}" for v in rel))
        print(f"   {key:>8} bias(f):   " + " ".join(f"{v:+6.3f}" for v in curve)
              + f"   RMS {np.sqrt(np.mean(err**2)):.4f} over {t.size} values")  # fmt: skip
    return out


# ---- 3. flows --------------------------------------------------------------------------------


def flows(quick: bool) -> list[dict]:
    shape = (48, 48, 48) if quick else (64, 64, 64)
    nz, ny, nx = shape
    c = ((nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2)
    r_max = math.hypot(nx / 2, ny / 2)
    cases = [
        (
            "rotation about z (3 voxels at the corners)",
            solid_body_rotation(c, (0, 0, 3.0 / r_max)),
            None,
        ),
        (
            "rotation about x (3 voxels at the corners)",
            solid_body_rotation(c, (3.0 / r_max, 0, 0)),
            None,
        ),
        ("Lamb-Oseen, axis y, 2 voxels peak, core 8", lamb_oseen(c, 1, 2.0, 8.0), None),
        ("Lamb-Oseen, axis y, 2 voxels peak, core 16", lamb_oseen(c, 1, 2.0, 16.0), None),
    ]
    for lam in (32, 48, 64) if quick else (32, 48, 64, 96, 128):
        cases.append((f"ABC, wavelength {lam}, amplitude 0.5", abc_flow(lam, 0.5), lam))
    rows = []
    print(f"\n3. flows, volume {shape[::-1]}, sigma 1 voxel, ~10 particles / window, 16^3, 50 %:")
    print(
        f"   {'flow':<44} {'passes':>6} | {'rms u':>6} {'rms v':>6} {'rms w':>6} | {'slope u':>7} {'slope v':>7} {'slope w':>7} | {'sinc':>5} | flagged"
    )
    for i, (name, fn, lam) in enumerate(cases):
        pair = synthetic_pair(shape, fn, sigma_vox=1.0, per_window=10, seed=300 + i)
        for passes in (3, 1):
            res = correlate_volumes(pair.a, pair.b, PIVSettings(passes=passes))[-1]
            rms, slope = _rms_and_slope(fn, res)
            sinc = float(np.sinc(16 / lam)) if lam else float("nan")
            flagged = int(np.count_nonzero(res.flags))
            rows.append({"flow": name, "passes": passes, "rms": rms.tolist(), "slope": slope.tolist(),
                         "sinc_window": sinc, "flagged": flagged, "vectors": int(res.flags.size)})  # fmt: skip
            sl = " ".join(f"{v:7.3f}" if np.isfinite(v) else f"{'-':>7}" for v in slope)
            print(f"   {name:<44} {passes:>6} | {rms[0]:6.3f} {rms[1]:6.3f} {rms[2]:6.3f} | {sl} | "
                  f"{sinc:5.3f} | {flagged}/{res.flags.size}")  # fmt: skip
    return rows


# ---- 5. the small camera's windows -----------------------------------------------------------

#: the small camera: 25 x 25 x 71 voxels (x y z), 625 particles per ppm (configs/small.toml)
SMALL_SHAPE = (71, 25, 25)
SMALL_PARTICLES_PER_PPM = 625


def small_windows(quick: bool) -> list[dict]:
    """The correlator alone on the small camera's grid: uniform shifts (2 + f)(1, -1, 1)
    voxels, f = -0.4 ... 0.4, for several windows, particle sizes and concentrations (C sets
    the particles per window: 625 per ppm in the 44,375 voxels): which window
    ``lftrain evaluate --flows`` should use there (docs/piv.md)."""
    windows = [(8, 8, 8), (8, 8, 16), (12, 12, 24), (16, 16, 16)]
    sigmas = (0.75,) if quick else (0.75, 1.0)
    cs = (0.5,) if quick else (0.1, 0.3, 0.5, 1.0)
    fracs = np.linspace(-0.4, 0.4, 3 if quick else 5)
    volume = float(np.prod(SMALL_SHAPE))
    direction = np.array([1.0, -1.0, 1.0])
    rows = []
    print("\n5. the small camera's grid, 25 x 25 x 71 voxels: uniform shifts (2 + f)(1, -1, 1),")
    print(f"   f = {', '.join(f'{f:+.1f}' for f in fracs)}; 3 passes (first window twice the last"
          " where it fits), 50 % overlap; RMS over all f (voxels)")  # fmt: skip
    print(f"   {'window':>10} {'vectors':>7} {'sigma':>5} {'C':>4} {'per win':>7} | "
          f"{'rms u':>6} {'rms v':>6} {'rms w':>6} | {'max|bias|':>9} | flagged")  # fmt: skip
    for win in windows:
        for sigma in sigmas:
            for c in cs:
                per_window = c * SMALL_PARTICLES_PER_PPM * float(np.prod(win)) / volume
                errs, biases, flagged, n = [], [], 0, 0
                for i, f in enumerate(fracs):
                    shift = (2 + f) * direction
                    pair = synthetic_pair(SMALL_SHAPE, uniform(shift), sigma_vox=sigma,
                                          per_window=per_window, window_voxels=int(np.prod(win)),
                                          seed=700 + i)  # fmt: skip
                    res = correlate_volumes(pair.a, pair.b, PIVSettings(window=win))[-1]
                    e = (_measured(res) - shift[:, None, None, None]).reshape(3, -1)
                    errs.append(e)
                    biases.append(np.nanmean(e, axis=1))
                    flagged += int(np.count_nonzero(res.flags))
                    n += res.flags.size
                e = np.concatenate(errs, axis=1)
                rms = np.sqrt(np.nanmean(e**2, axis=1))
                mb = float(np.max(np.abs(biases)))
                vec = res.flags.size
                rows.append({"window_xyz": list(win), "sigma_vox": sigma, "c_ppm": c,
                             "per_window": per_window, "vectors": vec, "rms": rms.tolist(),
                             "max_abs_bias": mb, "flagged": flagged, "of": n})  # fmt: skip
                print(f"   {','.join(map(str, win)):>10} {vec:>7} {sigma:5.2f} {c:4.1f} "
                      f"{per_window:7.1f} | {rms[0]:6.3f} {rms[1]:6.3f} {rms[2]:6.3f} | "
                      f"{mb:9.3f} | {flagged}/{n}")  # fmt: skip
    return rows


# ---- 7. uncertainty coverage -------------------------------------------------------------------

#: the seeds the coverage is reported on; the lag box of lftrain.piv.uncertainty.LAGS and its
#: FILTER_KAPPA were chosen on others (1000-1003), so these are a fresh set
COVERAGE_SEEDS = tuple(range(2000, 2008))


def _coverage_cases():
    """(name, displacement, solid (centre, radius) or None) on a 48^3 volume."""
    return [
        ("uniform (2.3, -1.7, 0.6)", uniform((2.3, -1.7, 0.6)), None),
        ("Lamb-Oseen, axis y, peak 2, core 12", lamb_oseen((23.5, 23.5, 23.5), 1, 2.0, 12.0), None),
        ("cylinder wake, d 8, 1.5 voxels/frame", cylinder_wake((23.5, 2.0, 23.5), 8.0, 1.5),
         ((23.5, 2.0), 4.0)),
    ]  # fmt: skip


def coverage(quick: bool) -> list[dict]:
    """Coverage of sigma per component: |error| <= sigma over the vectors with a sigma (not
    replaced; outside the cylinder), pooled over the seeds."""
    shape = (48, 48, 48)
    seeds = COVERAGE_SEEDS[:2] if quick else COVERAGE_SEEDS
    rows = []
    print(f"\n7. uncertainty coverage (|error| <= sigma, %), 48^3, 16^3 windows, 3 passes, sigma 1 voxel,"
          f" 10 particles / window, seeds {seeds[0]}-{seeds[-1]}")  # fmt: skip
    kappas = (FILTER_KAPPA, 1.0)
    print(f"   {'flow':>38} {'mu':>5} {'vectors':>7} | {'cover u, v, w':>16} | "
          + " | ".join(f"{'+ b, k ' + format(k, 'g'):>16}" for k in kappas)
          + f" | {'rms err u, v, w':>22} | {'rms sigma u, v, w':>22}")  # fmt: skip
    for name, fn, solid in _coverage_cases():
        for mu in (0.0, 0.05):
            errs, sigs, biases = [], [], []
            for sd in seeds:
                pair = synthetic_pair(shape, fn, per_window=10, seed=sd, noise_mu=mu)
                res = correlate_volumes(pair.a, pair.b, PIVSettings())[-1]
                err = _measured(res) - _truth(fn, res)
                sig = res.sigma_zyx[::-1]
                g = res.grid
                step = [
                    float(np.diff(g.centres(a)[:2])[0]) if g.shape[a] > 1 else 1.0 for a in range(3)
                ]
                bias = [filtering_bias(res.disp_zyx, step, g.win_zyx, k)[::-1] for k in kappas]
                keep = np.all(np.isfinite(sig), axis=0)
                if solid is not None:
                    yc, xc = np.meshgrid(g.centres(1), g.centres(2), indexing="ij")
                    out = (xc - solid[0][0]) ** 2 + (yc - solid[0][1]) ** 2 >= solid[1] ** 2
                    keep &= out[None]
                errs.append(err[:, keep])
                sigs.append(sig[:, keep])
                biases.append([b[:, keep] for b in bias])
            e, sg = np.concatenate(errs, axis=1), np.concatenate(sigs, axis=1)
            cov = 100.0 * np.mean(np.abs(e) <= sg, axis=1)
            cov_b = [100.0 * np.mean(np.abs(e) <= np.hypot(sg, np.concatenate([b[i] for b in biases], axis=1)), axis=1)
                     for i in range(len(kappas))]  # fmt: skip
            rms_e = np.sqrt(np.mean(e**2, axis=1))
            rms_s = np.sqrt(np.mean(sg**2, axis=1))
            rows.append({"flow": name, "mu": mu, "vectors": int(e.shape[1]), "seeds": list(seeds),
                         "coverage_pct": cov.tolist(), "rms_error": rms_e.tolist(),
                         "rms_sigma": rms_s.tolist(),
                         "coverage_with_filtering_bias_pct": {f"{k:g}": c.tolist() for k, c in zip(kappas, cov_b, strict=True)}})  # fmt: skip
            print(f"   {name:>38} {mu:5.2f} {e.shape[1]:7d} | "
                  + " | ".join(f"{', '.join(f'{v:4.1f}' for v in c):>16}" for c in (cov, *cov_b))
                  + f" | {', '.join(f'{v:.4f}' for v in rms_e):>22} | {', '.join(f'{v:.4f}' for v in rms_s):>22}")  # fmt: skip
    return rows


# ---- 8. ensemble correlation ------------------------------------------------------------------


def predictor_filter(quick: bool) -> dict:
    """Section 10: the predictor filter (PIVSettings.predictor_filter) against none, the same
    pairs: noisy uniform pairs (mu = 0.05, seeds 2000-2007, 48^3) at 2, 3 and 5 passes (RMS u,
    v, w and the coverage of sigma), and the ABC flows and the small Lamb-Oseen core at 3
    passes (RMS and the slope of measured on true, beside sinc(16 / lambda))."""
    kinds = (None, "121", "gauss")
    seeds = range(2000, 2004) if quick else range(2000, 2008)
    shift = (2.3, -1.7, 0.6)
    out: dict = {"noisy_uniform": [], "flows": []}
    print("\n10. predictor filter, noisy uniform pairs (mu 0.05, 48^3, 16^3 windows), "
          f"seeds {seeds.start}-{seeds.stop - 1}: RMS u, v, w (voxels) / coverage of sigma (%)")  # fmt: skip
    pairs = [synthetic_pair((48, 48, 48), uniform(shift), per_window=10, seed=sd, noise_mu=0.05)
             for sd in seeds]  # fmt: skip
    for passes in (2, 3, 5):
        cells = []
        for kind in kinds:
            err, hits, n = [], np.zeros(3), 0
            for pair in pairs:
                res = correlate_volumes(
                    pair.a, pair.b, PIVSettings(passes=passes, predictor_filter=kind)
                )[-1]
                e = _measured(res) - np.asarray(shift)[:, None, None, None]
                keep = res.flags == 0
                sig = res.sigma_zyx[::-1]
                err.append(e[:, keep])
                hits += (np.abs(e[:, keep]) <= sig[:, keep]).sum(axis=1)
                n += int(keep.sum())
            rms = np.sqrt((np.concatenate(err, axis=1) ** 2).mean(axis=1))
            cover = 100 * hits / max(n, 1)
            out["noisy_uniform"].append({"passes": passes, "filter": kind or "none",
                                         "rms": rms.tolist(), "coverage_pct": cover.tolist()})  # fmt: skip
            cells.append(f"{kind or 'none'}: {rms[0]:.3f} {rms[1]:.3f} {rms[2]:.3f} / "
                         f"{cover[0]:.0f} {cover[1]:.0f} {cover[2]:.0f}")  # fmt: skip
        print(f"   {passes} passes | " + " | ".join(cells))
    shape = (48, 48, 48)
    c = tuple((n - 1) / 2 for n in shape[::-1])
    cases = [("Lamb-Oseen, core 8", lamb_oseen(c, 1, 2.0, 8.0), None)]
    cases += [(f"ABC, wavelength {lam}", abc_flow(lam, 0.5), lam) for lam in (32, 48, 64)]
    print("   3 passes, flows (48^3): slope of measured on true u, v, w per filter, sinc(16/lambda)")
    for i, (name, fn, lam) in enumerate(cases):
        pair = synthetic_pair(shape, fn, sigma_vox=1.0, per_window=10, seed=300 + 2 + i)
        cells = []
        for kind in kinds:
            res = correlate_volumes(pair.a, pair.b, PIVSettings(predictor_filter=kind))[-1]
            rms, slope = _rms_and_slope(fn, res)
            out["flows"].append({"flow": name, "filter": kind or "none", "rms": rms.tolist(),
                                 "slope": slope.tolist()})  # fmt: skip
            sl = " ".join(f"{v:.2f}" if np.isfinite(v) else "-" for v in slope)
            cells.append(f"{kind or 'none'}: {sl}")
        sinc = f"{np.sinc(16 / lam):.3f}" if lam else "-"
        print(f"   {name:<22} | " + " | ".join(cells) + f" | sinc {sinc}")
    return out


def ensemble(quick: bool) -> list[dict]:
    """20 pairs at 0.1 ppm on the small camera's grid (sigma 0.75 voxel, the truth volumes'
    particles; 8 x 8 x 16 windows): RMS per component of the ensemble field, of each pair's
    field (their mean) and of the pairs' averaged field, against the truth at the vectors."""
    count = 5 if quick else 20
    c_ppm = 0.1
    win = (8, 8, 16)
    per_window = c_ppm * SMALL_PARTICLES_PER_PPM * float(np.prod(win)) / float(np.prod(SMALL_SHAPE))
    settings = PIVSettings(window=win)
    cases = [("uniform (2, -1, 1)", uniform((2.0, -1.0, 1.0))),
             ("Lamb-Oseen, axis z, peak 1.5, core 10", lamb_oseen((12.0, 12.0, 35.0), 2, 1.5, 10.0))]  # fmt: skip
    rows = []
    print(f"\n8. ensemble correlation: {count} pairs at C = {c_ppm} ppm on the small grid "
          f"(25 x 25 x 71 voxels), windows {','.join(map(str, win))}, {per_window:.2f} particles"
          " / window per pair, sigma 0.75 voxel; RMS per component (voxels, u, v, w)")  # fmt: skip
    for name, fn in cases:
        pairs = [synthetic_pair(SMALL_SHAPE, fn, sigma_vox=0.75, per_window=per_window,
                                window_voxels=int(np.prod(win)), seed=900 + i)
                 for i in range(count)]  # fmt: skip
        t0 = time.perf_counter()
        singles = [correlate_volumes(p.a, p.b, settings)[-1] for p in pairs]
        t1 = time.perf_counter()
        ens = correlate_ensemble([(p.a, p.b) for p in pairs], settings)[-1]
        t2 = time.perf_counter()
        truth = _truth(fn, ens)
        per_pair = np.array([np.sqrt(np.nanmean((_measured(r) - truth) ** 2, axis=(1, 2, 3)))
                             for r in singles])  # fmt: skip
        mean_field = np.nanmean([_measured(r) for r in singles], axis=0)
        rms_avg = np.sqrt(np.nanmean((mean_field - truth) ** 2, axis=(1, 2, 3)))
        rms_ens = np.sqrt(np.nanmean((_measured(ens) - truth) ** 2, axis=(1, 2, 3)))
        gain = per_pair.mean(axis=0) / rms_ens
        flagged = float(np.mean([np.count_nonzero(r.flags) / r.flags.size for r in singles]))
        row = {"flow": name, "pairs": count, "c_ppm": c_ppm, "per_window": per_window,
               "rms_pairs_mean": per_pair.mean(axis=0).tolist(),
               "rms_averaged_field": rms_avg.tolist(), "rms_ensemble": rms_ens.tolist(),
               "gain_over_pairs": gain.tolist(), "target_gain": 2.0,
               "target_met": bool(np.all(gain >= 2.0)),
               "flagged_pairs_pct": 100 * flagged,
               "flagged_ensemble_pct": 100 * np.count_nonzero(ens.flags) / ens.flags.size,
               "seconds_pairs": t1 - t0, "seconds_ensemble": t2 - t1}  # fmt: skip
        rows.append(row)
        print(f"   {name}: pairs (mean of RMS) {', '.join(f'{v:.3f}' for v in row['rms_pairs_mean'])}"
              f" ({row['flagged_pairs_pct']:.1f} % flagged); averaged field "
              f"{', '.join(f'{v:.3f}' for v in rms_avg)}; ensemble "
              f"{', '.join(f'{v:.3f}' for v in rms_ens)} ({row['flagged_ensemble_pct']:.1f} % "
              f"flagged); gain {', '.join(f'{v:.1f}' for v in gain)} (target >= 2: "
              f"{'MET' if row['target_met'] else 'NOT MET'}); {t1 - t0:.1f} s for the pairs, "
              f"{t2 - t1:.1f} s for the ensemble")  # fmt: skip
    return rows


# ---- 6. torch threads for the reconstructions of lftrain evaluate --flows ----------------------


def torch_threads(repeats: int) -> dict:
    """MART (5 iterations) on one small-camera image with 1 and with 2 torch threads,
    alternating in this process: why ``lftrain evaluate --flows --torch-threads`` defaults to 1
    (wall and CPU medians, the load average)."""
    # heavy: torch
    import torch

    from lftrain.methods.mart import MartOperator, MartSettings

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "small.toml")
    parts = generate_particles(cfg, 0.5, 3)
    raw, _ = normalise(render_analytic(Camera.from_config(cfg), parts).image)
    op = MartOperator(build_weights(cfg, memory_check=False), "cpu")
    before = torch.get_num_threads()
    load0 = os.getloadavg()
    t: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    for n in (1, 2):  # warm-up
        torch.set_num_threads(n)
        op.reconstruct(raw, MartSettings())
    for _ in range(repeats):
        for n in (1, 2):
            torch.set_num_threads(n)
            w, c = time.perf_counter(), time.process_time()
            op.reconstruct(raw, MartSettings())
            t[n].append((time.perf_counter() - w, time.process_time() - c))
    torch.set_num_threads(before)
    load1 = os.getloadavg()
    out = {f"threads_{n}": {"wall_s": statistics.median(x[0] for x in v),
                            "cpu_s": statistics.median(x[1] for x in v)}
           for n, v in t.items()}  # fmt: skip
    out.update(load_before=list(load0), load_after=list(load1), repeats=repeats)
    print(f"\n6. MART (5 iterations) on one small-camera image, median of {repeats}, alternating:")
    for n in (1, 2):
        o = out[f"threads_{n}"]
        print(f"   {n} torch thread(s): {o['wall_s']:.2f} s wall, {o['cpu_s']:.2f} s CPU")
    print(f"   load average {load0[0]:.2f} before, {load1[0]:.2f} after, on {os.cpu_count()} CPUs")
    return out


# ---- 4. speed --------------------------------------------------------------------------------


def _core_at(rev: str):
    """``lftrain/piv/core.py`` as it was at git revision ``rev`` (the baseline of ``--against``,
    :func:`benchmarks.baseline.module_at`); exits 2 saying why when git cannot give it."""
    mod = module_at(rev, "lftrain/piv/core.py")
    if isinstance(mod, str):
        raise SystemExit(f"benchmarks.piv --against {rev}: {mod}")
    return mod


def against(rev: str, repeats: int) -> dict:
    """The 3-pass paper-scale call of this tree against the one of git revision ``rev``, run
    alternately in this process (the same load for both): medians and their ratio, wall and
    CPU, and the largest difference between the two fields."""
    base = _core_at(rev)
    pair = synthetic_pair(PAPER_SHAPE, abc_flow(64.0, 1.0), sigma_vox=1.0, per_window=10, seed=1)
    load0 = os.getloadavg()
    new = correlate_volumes(pair.a, pair.b, PIVSettings())[-1]
    old = base.correlate_volumes(pair.a, pair.b, base.PIVSettings())[-1]
    diff = float(np.nanmax(np.abs(new.disp_zyx - old.disp_zyx)))
    t: dict[str, list[float]] = {"this": [], "base": [], "this_cpu": [], "base_cpu": []}
    for _ in range(repeats):
        for key, fn, st in (("base", base.correlate_volumes, base.PIVSettings()),
                            ("this", correlate_volumes, PIVSettings())):  # fmt: skip
            w, c = time.perf_counter(), time.process_time()
            fn(pair.a, pair.b, st)
            t[key].append(time.perf_counter() - w)
            t[f"{key}_cpu"].append(time.process_time() - c)
    load1 = os.getloadavg()
    med = {k: statistics.median(v) for k, v in t.items()}
    out = {"rev": rev, "repeats": repeats, "median": med, "max_field_difference_vox": diff,
           "wall_ratio": med["this"] / med["base"], "cpu_ratio": med["this_cpu"] / med["base_cpu"],
           "load_before": list(load0), "load_after": list(load1)}  # fmt: skip
    print(f"\n4b. this tree against {rev}, 3 passes on the paper-scale pair, alternating, "
          f"median of {repeats}:")  # fmt: skip
    print(f"   {rev}: {med['base']:.3f} s wall, {med['base_cpu']:.3f} s CPU; this tree: "
          f"{med['this']:.3f} s wall, {med['this_cpu']:.3f} s CPU; ratio {out['wall_ratio']:.3f} "
          f"wall, {out['cpu_ratio']:.3f} CPU; fields differ by at most {diff:.2g} voxel")  # fmt: skip
    print(f"   load average {load0[0]:.2f} before, {load1[0]:.2f} after, on {os.cpu_count()} CPUs")
    return out


def speed(repeats: int) -> dict:
    t0 = time.perf_counter()
    fn = abc_flow(64.0, 1.0)  # up to 2 voxels
    pair = synthetic_pair(PAPER_SHAPE, fn, sigma_vox=1.0, per_window=10, seed=1)
    gen = time.perf_counter() - t0
    load0 = os.getloadavg()

    def timed(settings: PIVSettings) -> tuple[float, float, list]:
        """Median wall time and median CPU time (all threads of the process) of a call."""
        correlate_volumes(pair.a, pair.b, settings)  # warm-up
        times, cpu, res = [], [], None
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            res = correlate_volumes(pair.a, pair.b, settings)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        return statistics.median(times), statistics.median(cpu), res

    t3, c3, res3 = timed(PIVSettings())
    t1, c1, _ = timed(PIVSettings(passes=1))
    tracemalloc.start()
    correlate_volumes(pair.a, pair.b, PIVSettings())
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux
    load1 = os.getloadavg()
    per_pass = [round(p.seconds, 3) for p in res3]
    out = {
        "shape_zyx": list(PAPER_SHAPE),
        "vectors": int(res3[-1].flags.size),
        "seconds_3_passes": t3,
        "seconds_per_pass": per_pass,
        "seconds_1_pass": t1,
        "cpu_seconds_3_passes": c3,
        "cpu_seconds_1_pass": c1,
        "tracemalloc_peak_gb": peak / 1e9,
        "max_rss_gb": rss_gb,
        "load_before": list(load0),
        "load_after": list(load1),
        "cpus": os.cpu_count(),
        "repeats": repeats,
        "target_seconds_met": t3 <= TARGET_SECONDS,
        "target_memory_met": max(peak / 1e9, rss_gb) <= TARGET_PEAK_GB,
    }
    gz, gy, gx = res3[-1].flags.shape
    print(
        f"\n4. speed: a paper-scale pair, 141 x 141 x 71 voxels (made in {gen:.1f} s), {gx} x {gy} x {gz} vectors,"
    )
    print(f"   median of {repeats} after a warm-up:")
    print(f"   3 passes (32^3, 16^3, 16^3; cubic deformation): {t3:.3f} s wall, {c3:.3f} s CPU "
          f"(last run's passes: {per_pass} s)")  # fmt: skip
    print(f"   1 pass (16^3 FFT, no deformation):              {t1:.3f} s wall, {c1:.3f} s CPU")
    print(f"   peak memory: {peak / 1e9:.3f} GB allocated by the 3-pass call (tracemalloc), "
          f"process max RSS {rss_gb:.3f} GB")  # fmt: skip
    print(f"   target <= {TARGET_SECONDS} s: {'MET' if out['target_seconds_met'] else 'NOT MET'}; "
          f"<= {TARGET_PEAK_GB} GB: {'MET' if out['target_memory_met'] else 'NOT MET'}")  # fmt: skip
    print(
        f"   load average {load0[0]:.2f} before, {load1[0]:.2f} after, on {os.cpu_count()} CPUs"
        + (
            "  -- a loaded machine: these timings are not its speed"
            if max(load0[0], load1[0]) > 0.5
            else ""
        )
    )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.piv", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer and smaller cases")
    p.add_argument("--only", default="shifts,locking,flows,speed,small,openpiv",
                   help="comma list of shifts, locking, flows, speed, small, threads, "
                   "uncertainty, ensemble, predictor, openpiv (default: the first five and openpiv)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs of the speed benchmark")
    p.add_argument("--json", metavar="FILE", help="also the figures as JSON")
    p.add_argument("--against", metavar="REV",
                   help="with speed: also time lftrain/piv/core.py of git revision REV, "
                   "alternating with this tree's, in this process")  # fmt: skip
    args = p.parse_args(argv)
    only = {s.strip() for s in args.only.split(",")}
    print(f"benchmarks.piv on {machine_name()}, {time.strftime('%Y-%m-%d %H:%M')}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")  # fmt: skip
    out: dict = {"machine": machine_name(), "date": time.strftime("%Y-%m-%d %H:%M")}
    if "shifts" in only:
        out["uniform_shifts"] = uniform_shifts(args.quick)
    if "locking" in only:
        out["peak_locking"] = peak_locking(args.quick)
    if "flows" in only:
        out["flows"] = flows(args.quick)
    if "speed" in only:
        out["speed"] = speed(args.repeats)
        if args.against:
            out["against"] = against(args.against, args.repeats)
    if "small" in only:
        out["small_windows"] = small_windows(args.quick)
    if "threads" in only:
        out["torch_threads"] = torch_threads(args.repeats)
    if "uncertainty" in only:
        out["uncertainty"] = coverage(args.quick)
    if "ensemble" in only:
        out["ensemble"] = ensemble(args.quick)
    if "predictor" in only:
        out["predictor_filter"] = predictor_filter(args.quick)
    if "openpiv" in only:  # OpenPIV's 3-D correlator where it is installed (the extra 'bench')
        out["openpiv"] = piv_openpiv.run(args.repeats)
    if args.json:
        write_bytes(args.json, json.dumps(out, indent=1).encode(), what="--json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
