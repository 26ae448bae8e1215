"""Issue 13 item 5, end to end: a misaligned camera reconstructed by the model of the aligned one.

For each field (``lfsim.fields.particles.generate_particles`` of the small camera, seeds 910001 ...):

1. the exact raw image (``lfsim.renderers.analytic.render_image``) of the **aligned** small camera
   (configs/small.toml) and of the same camera with its MLA rotated and shifted
   (``[mla] rotation_deg``, ``offset_um``), both normalised to [0, 1] as ``lfsim render`` does;
2. the misaligned camera's grid: calibrated from its exact white image (``lfsim.tools.white``,
   ``lftrain.data.calibrate.calibrate_white`` from the nominal grid of the aligned config), or its
   true grid (``--grid true``: ``SubimageGrid.from_camera``);
3. reconstruction with the shipped model trained on the aligned camera (models/small,
   ``lftrain.lfdnn.reconstruct.LFDNNReconstructor`` with that grid as the calibration), in the MLA's
   frame and in the world's (``volume_to_world``);
4. scores against the truth of the same particles (Gaussian sigma 0.75 voxel, the model's
   target): Q (``lftrain.evaluate.metrics.quality``, paper Eq. 5) and particle positions
   (``lftrain.evaluate.positions``: detection, gauss3 localisation, matching within 2 voxels; recall at
   2 and 1 voxel, lateral/axial RMS, and the mean x, y, z error = bias).

Rows (frames named): ``aligned`` (the aligned camera; the reference), ``world`` (the misaligned
camera's volume turned into the world's frame, against the world truth), ``world positions``
(detections in the MLA-frame volume, positions converted exactly: ``positions_to_world``),
``mla vs mla truth`` (the MLA-frame volume against the truth voxelised in the MLA frame: the
network alone), and two controls: ``mla, no conversion`` (the MLA-frame volume scored against
the world truth) and ``aligned grid`` (the misaligned image decoded with the aligned camera's
grid, as before issue 13). ``truth resampled`` is the truth voxelised in the MLA frame and put
through ``volume_to_world``: the ceiling that the resampling itself leaves for Q.

Run: ``.venv/bin/python -m benchmarks.misaligned [--fields N] [--grid calibrated|true]
[--rotation-deg T] [--offset-um X Y] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SEED0 = 910001  # fields no training saw (tests/lftrain/test_shipped_model.py uses 910001-2)


def _scores(vol, truth, table, vox, found=None) -> dict:
    from lftrain.evaluate.metrics import detect, quality
    from lftrain.evaluate.positions import localize, match_sample, true_positions

    out = {"q": quality(vol, truth) if truth is not None else float("nan")}
    if found is None:
        peaks, labels, _ = detect(vol)
        found = localize(vol, peaks, "gauss3", labels)
    out["match"] = match_sample(found, true_positions(table, vox.size, vox.voxel), (2.0, 1.0))
    return out


def _pool(rows: list[dict], vox) -> dict:
    from lftrain.evaluate.positions import position_errors

    qs = [r["q"] for r in rows]
    res = {"fields": len(rows), "q": float(np.mean(qs))}
    if all("match" in r for r in rows):
        ms = [r["match"] for r in rows]
        e = position_errors(ms, vox.voxel, vox.counts[2])
        err = np.concatenate([m.errors for m in ms])
        err = err[np.isfinite(err).all(axis=1)]
        res.update(
            particles=e.true,
            recall_2vox=e.recall["2"],
            recall_1vox=e.recall["1"],
            lateral_rms_vox=e.lateral_rms_vox,
            axial_rms_vox=e.axial_rms_vox,
            bias_x_vox=float(err[:, 2].mean()),
            bias_y_vox=float(err[:, 1].mean()),
            bias_z_vox=float(err[:, 0].mean()),
        )
    return res


def measure(
    fields: int = 6,
    concentration_ppm: float = 0.2,
    rotation_deg: float = 1.0,
    offset_um: tuple[float, float] = (40.0, -30.0),
    grid: str = "calibrated",
    model: str | Path = ROOT / "models" / "small",
) -> dict:
    """The rows of the module docstring, pooled over ``fields`` fields; plus the grid used and
    its centre error against the truth at every lens."""
    from lfsim.camera.grids import VoxelGrid
    from lfsim.camera.load import load_config
    from lfsim.camera.optics import Camera
    from lfsim.fields.particles import generate_particles
    from lfsim.renderers.analytic import render_image
    from lfsim.renderers.render import normalise
    from lftrain.data.decode import SubimageGrid
    from lftrain.data.targets import voxelize
    from lftrain.evaluate.metrics import detect, quality
    from lftrain.evaluate.positions import localize
    from lftrain.lfdnn.checkpoint import load_run_checkpoint
    from lftrain.lfdnn.reconstruct import LFDNNReconstructor, positions_to_world, volume_to_world

    cfg = load_config(ROOT / "configs" / "small.toml")
    mis = dataclasses.replace(
        cfg, mla=dataclasses.replace(cfg.mla, rotation_deg=rotation_deg, offset_um=offset_um)
    )
    cam, cam_mis = Camera.from_config(cfg), Camera.from_config(mis)
    vox = VoxelGrid.from_config(cfg)
    truth_grid = SubimageGrid.from_camera(cam_mis)
    info: dict = {"grid": grid}
    if grid == "calibrated":
        from lfsim.tools.white import white_image
        from lftrain.data.calibrate import calibrate_white

        t0 = time.perf_counter()
        white, _ = white_image(cam_mis)
        g = calibrate_white(white, SubimageGrid.from_camera(cam)).grid
        info["calibrate_s"] = time.perf_counter() - t0
    elif grid == "true":
        g = truth_grid
    else:
        raise ValueError(f"grid must be 'calibrated' or 'true' (got {grid!r})")
    err = np.abs(g.lens_centres_px() - truth_grid.lens_centres_px())
    info.update(
        rotation_deg=g.rotation_deg,
        centre_px=list(g.centre_px),
        centre_error_max_px=float(err.max()),
        centre_error_max_in_crop_px=float(err[4:-4, 4:-4].max()),  # small: crop lenses 4 ... 28
    )
    ck = load_run_checkpoint(model)
    net_aligned = LFDNNReconstructor(ck, device="cpu")
    net_mla = LFDNNReconstructor(ck, g, device="cpu", frame="mla")
    frame = net_mla.mla_frame
    info["mla_frame"] = dataclasses.asdict(frame)
    names = ("aligned", "world", "world positions", "mla vs mla truth", "mla, no conversion",
             "aligned grid", "truth resampled")  # fmt: skip
    rows: dict[str, list[dict]] = {k: [] for k in names}
    t0 = time.perf_counter()
    for i in range(fields):
        table = generate_particles(cfg, concentration_ppm, SEED0 + i)
        truth = voxelize(table, vox, spread="gaussian", sigma_vox=0.75).volume
        truth_mla = voxelize(frame.particles_to_mla(table), vox, spread="gaussian", sigma_vox=0.75)
        raw, _ = normalise(render_image(cam, table)[0])
        raw_mis, _ = normalise(render_image(cam_mis, table)[0])
        vol_mla = np.maximum(net_mla(raw_mis).volume, 0)
        vol_world = volume_to_world(vol_mla, frame, vox)
        rows["aligned"].append(_scores(np.maximum(net_aligned(raw).volume, 0), truth, table, vox))
        rows["world"].append(_scores(vol_world, truth, table, vox))
        s_mla = _scores(vol_mla, truth_mla.volume, frame.particles_to_mla(table), vox)
        rows["mla vs mla truth"].append(s_mla)
        # the MLA-frame detections, their positions converted exactly (continuous voxel
        # indices (iz, iy, ix) -> mm -> world -> indices)
        peaks, labels, _ = detect(vol_mla)
        f_world = positions_to_world(localize(vol_mla, peaks, "gauss3", labels), frame, vox)
        rows["world positions"].append(
            {"q": float("nan"), **_scores(None, None, table, vox, found=f_world)}
        )
        rows["mla, no conversion"].append(_scores(vol_mla, truth, table, vox))
        rows["aligned grid"].append(
            _scores(np.maximum(net_aligned(raw_mis).volume, 0), truth, table, vox)
        )
        rows["truth resampled"].append(
            {"q": quality(volume_to_world(truth_mla.volume, frame, vox), truth)}
        )
    info["seconds"] = time.perf_counter() - t0
    frames = {
        "aligned": "world (aligned camera)",
        "world": "world",
        "world positions": "world (positions)",
        "mla vs mla truth": "MLA vs MLA",
        "mla, no conversion": "MLA vs world",
        "aligned grid": "- (wrong grid)",
        "truth resampled": "world",
    }
    out = {k: {"frame": frames[k], **_pool(v, vox)} for k, v in rows.items()}
    return {"settings": {"fields": fields, "concentration_ppm": concentration_ppm,
                         "rotation_deg": rotation_deg, "offset_um": list(offset_um)},
            "grid": info, "rows": out}  # fmt: skip


def main(argv=None) -> int:
    from lfsim.common.sysinfo import machine_name

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--fields", type=int, default=6, help="particle fields (default 6)")
    ap.add_argument("--concentration-ppm", type=float, default=0.2, help="default 0.2")
    ap.add_argument("--rotation-deg", type=float, default=1.0, help="MLA rotation (default 1)")
    ap.add_argument("--offset-um", type=float, nargs=2, default=(40.0, -30.0), metavar=("X", "Y"),
                    help="MLA offset, um (default 40 -30)")  # fmt: skip
    ap.add_argument("--grid", choices=("calibrated", "true"), default="calibrated")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    res = measure(args.fields, args.concentration_ppm, args.rotation_deg, tuple(args.offset_um),
                  args.grid)  # fmt: skip
    load1 = os.getloadavg()
    res["machine"], res["load_average"] = machine_name(), [load0, load1]
    s, g = res["settings"], res["grid"]
    print(
        f"misaligned small camera (rotation {s['rotation_deg']:g} deg, offset {s['offset_um']} um), "
        f"{s['fields']} fields at {s['concentration_ppm']:g} ppm, models/small; {res['machine']}, "
        f"load average {load0[0]:.2f} -> {load1[0]:.2f}"
    )
    print(
        f"grid: {g['grid']} (rotation {g['rotation_deg']:.4f} deg; centres off the truth by "
        f"{g['centre_error_max_px']:.2e} px at worst, {g['centre_error_max_in_crop_px']:.2e} px "
        f"in the crop); MLA frame {g['mla_frame']}; {g['seconds']:.1f} s"
    )
    print(f"   {'row':<20} {'frame':<24} {'Q':>6} {'rec@2':>6} {'rec@1':>6} {'lat rms':>8} "
          f"{'ax rms':>7} {'bias x':>7} {'bias y':>7} {'bias z':>7}  (voxels)")  # fmt: skip
    for k, r in res["rows"].items():
        cells = [f"{r['q']:6.3f}"]
        for key in ("recall_2vox", "recall_1vox"):
            cells.append(f"{r[key]:6.3f}" if key in r else f"{'':6}")
        for key, w in (("lateral_rms_vox", 8), ("axial_rms_vox", 7), ("bias_x_vox", 7),
                       ("bias_y_vox", 7), ("bias_z_vox", 7)):  # fmt: skip
            sign = "+" if key.startswith("bias") else ""
            cells.append(f"{r[key]:{sign}{w}.3f}" if key in r else " " * w)
        print(f"   {k:<20} {r['frame']:<24} " + " ".join(cells))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
