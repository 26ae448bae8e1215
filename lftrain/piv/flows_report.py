"""``lftrain evaluate --flows``: the report (report.json, report.md) and the tables (pairs.csv,
summary.csv, mean_fields.h5) of :func:`lftrain.piv.flows_protocol.run_flows_protocol`'s result
(the columns: :mod:`lftrain.piv.flows_protocol`'s docstring)."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from dataclasses import asdict

import numpy as np

from lfsim.common.io import hdf5_bytes, write_bytes
from lfsim.common.sysinfo import machine_name
from lftrain.methods.registry import LABELS
from lftrain.piv.flows_protocol import FlowEvalSettings, FlowResult, density_warnings

__all__ = [
    "PAIR_COLUMNS",
    "SUMMARY_COLUMNS",
    "build_report",
    "write_tables",
    "write_reports",
    "markdown",
]

PAIR_COLUMNS = (
    "input", "path", "pair_id", "flow", "dt_s", "renderer", "concentration_ppm", "mu", "method",
    "vectors", "finite", "bias_u_vox", "bias_v_vox", "bias_w_vox", "rms_u_vox", "rms_v_vox",
    "rms_w_vox", "flagged_pct", "valid_pct", "outliers_before_pct", "outliers_after_pct",
    "streamwise", "v_ref_vox", "eps_pct", "sigma_vectors", "cover_u_pct", "cover_v_pct",
    "cover_w_pct", "sigma_rms_u_vox", "sigma_rms_v_vox", "sigma_rms_w_vox",
    "rms_sigma_set_u_vox", "rms_sigma_set_v_vox", "rms_sigma_set_w_vox",
    "particles_per_window", "particles_per_window_true", "seconds_reconstruct", "seconds_piv",
)  # fmt: skip
SUMMARY_COLUMNS = (
    "group", "kind", "input", "flow", "dt_s", "renderer", "concentration_ppm", "mu", "method",
    "pairs", "vectors", "bias_u_vox", "bias_v_vox", "bias_w_vox", "rms_u_vox", "rms_v_vox",
    "rms_w_vox", "flagged_pct", "valid_pct", "outliers_before_pct", "outliers_after_pct",
    "streamwise", "eps_pct", "eps_mean_pct", "rms_mean_u_vox", "rms_mean_v_vox",
    "rms_mean_w_vox", "sigma_vectors", "cover_u_pct", "cover_v_pct", "cover_w_pct",
    "sigma_rms_u_vox", "sigma_rms_v_vox", "sigma_rms_w_vox", "rms_sigma_set_u_vox",
    "rms_sigma_set_v_vox", "rms_sigma_set_w_vox", "particles_per_window",
    "particles_per_window_true", "seconds_reconstruct", "seconds_piv",
)  # fmt: skip


def build_report(s: FlowEvalSettings, res: FlowResult, t_start: float, load0) -> dict:
    """The report dict (report.json but for ``figures``): the inputs, camera, settings, times,
    machine and the summary rows; ``t_start`` (perf_counter) and ``load0`` (load average) as
    the evaluation began."""
    ins, truths, grid = res.ins, res.truths, res.grid
    return {
        "command": "lftrain evaluate --flows",
        "inputs": [
            {
                "index": pi.index,
                "path": pi.path,
                "flow": pi.flow_text,
                "dt_s": pi.dt_s,
                "renderer": pi.renderer,
                "noise_baked": pi.noise,
                "pairs": len(pi.pairs),
                "concentrations_ppm": sorted({c for _, _, c in pi.pairs}),
                "streamwise": "uvw"[truths[pi.index][3]],
                "v_ref_vox": truths[pi.index][4],
                "max_true_vox": float(np.max(np.abs(truths[pi.index][1]))),
                "noise_pairs": res.noise_sets.get(pi.index, []),
            }
            for pi in ins
        ],  # fmt: skip
        "camera": res.cfg.name,  # type: ignore[attr-defined]
        "grid_voxels_xyz": list(grid.shape[::-1]),
        "voxel_mm": float(grid.voxel),
        "vectors_xyz": list(res.g.shape[::-1]),  # type: ignore[attr-defined]
        "settings": {
            **{k: v for k, v in asdict(s).items() if k != "piv"},
            "piv": {k: v for k, v in asdict(s.piv).items()},
            "piv_schedule_xyz": [list(w) for w in s.piv.schedule(grid.shape)],
        },
        "setup_s": dict(res.rec.setup_s),
        "stage_s": dict(res.stage_s),
        "seconds": time.perf_counter() - t_start,
        "load_before": list(load0),
        "load_after": list(os.getloadavg()),
        "machine": machine_name(),
        "summary": res.summary,
        "warnings": density_warnings(res.rows, s),
    }


def _put(stage, name: str, data: bytes) -> None:
    write_bytes(stage / name, data, what="--out")


def _csv_bytes(rows: list[dict], columns) -> bytes:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue().encode("utf-8")


def write_tables(stage, res: FlowResult) -> None:
    """pairs.csv, summary.csv and mean_fields.h5 into the folder ``stage``."""
    _put(stage, "pairs.csv", _csv_bytes(res.rows, PAIR_COLUMNS))
    _put(stage, "summary.csv", _csv_bytes(res.summary, SUMMARY_COLUMNS))
    truths, centres_mm = res.truths, res.centres_mm

    def fill(f) -> None:
        f.attrs["layout"] = ("group NN: the mean (u, v, w) voxels per frame of every method over "
                             "the group's pairs, [component, iz, iy, ix] (METHOD_vox), and the analytic truth (analytic_vox)")  # fmt: skip
        for k, name in enumerate("xyz"):
            f.create_dataset(f"{name}_mm", data=np.asarray(centres_mm[k]))
        for e in res.means:
            grp = f.create_group(f"group-{e['group']:02d}")
            grp.attrs["input"] = e["input"]
            grp.attrs["concentration_ppm"] = e["concentration_ppm"]
            grp.create_dataset("analytic_vox", data=truths[e["input"]][1].astype(np.float32))
            grp.create_dataset("solid", data=~truths[e["input"]][2])
            for m, v in e["methods"].items():
                grp.create_dataset(f"{m}_vox", data=np.asarray(v, dtype=np.float32))

    _put(stage, "mean_fields.h5", hdf5_bytes(fill))


def write_reports(stage, report: dict) -> None:
    """report.json and report.md into the folder ``stage``."""
    _put(stage, "report.json", json.dumps(report, indent=1, default=float).encode("utf-8"))
    _put(stage, "report.md", markdown(report).encode("utf-8"))


def markdown(report: dict) -> str:
    """report.md: the inputs, the tables per group and method, the stage times."""
    L = [f"# lftrain evaluate --flows ({report['machine']})", ""]
    L += [f"Camera `{report['camera']}`, {' x '.join(map(str, report['grid_voxels_xyz']))} voxels "
          f"(x y z) of {report['voxel_mm']:g} mm; windows "
          f"{' -> '.join(','.join(map(str, w)) for w in report['settings']['piv_schedule_xyz'])} "
          f"(x,y,z), overlap {report['settings']['piv']['overlap']:g}, "
          f"{' x '.join(map(str, report['vectors_xyz']))} vectors. Errors in voxels per frame "
          "against the analytic flow at the vector positions; outliers: more than "
          f"{report['settings']['outlier_vox']:g} voxel off.", ""]  # fmt: skip
    L += ["| input | flow | dt (s) | renderer | pairs | C (ppm) | streamwise | v_ref (voxels) | max true (voxels) |",
          "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for i in report["inputs"]:
        L.append(f"| {i['index']}: `{i['path']}` | `{i['flow']}` | {i['dt_s']:g} | {i['renderer']} | "
                 f"{i['pairs']} | {', '.join(f'{c:g}' for c in i['concentrations_ppm'])} | "
                 f"{i['streamwise']} | {i['v_ref_vox']:.3f} | {i['max_true_vox']:.2f} |")  # fmt: skip
    L.append("")
    head = ("| group | C | µ | method | pairs | bias u, v, w | RMS u, v, w | flagged % | "
            "outliers before / after % | ε (%) | ε mean field (%) |")  # fmt: skip
    for kind, title in (("C", "Against C (noise-free)"), ("mu", "Against noise µ")):
        rs = [r for r in report["summary"] if r["kind"] == kind]
        if not rs:
            continue
        L += [f"## {title}", "", head, "|" + "---|" * 11]
        for r in rs:
            L.append(
                f"| {r['group']} (in {r['input']}) | {r['concentration_ppm']:g} | {r['mu']:g} | "
                f"{LABELS[r['method']]} | {r['pairs']} | "
                + ", ".join(f"{r[f'bias_{c}_vox']:+.3f}" for c in "uvw") + " | "
                + ", ".join(f"{r[f'rms_{c}_vox']:.3f}" for c in "uvw")
                + f" | {r['flagged_pct']:.1f} | {r['outliers_before_pct']:.1f} / "
                f"{r['outliers_after_pct']:.1f} | {r['eps_pct']:.2f} | "
                + (f"{r['eps_mean_pct']:.2f} |" if math.isfinite(r["eps_mean_pct"]) else "– |")
            )  # fmt: skip
        L.append("")
    L += ["## Uncertainty and seeding", "",
          "Coverage: the share of the vectors with a sigma (not replaced) whose true error lies "
          "within ±1 sigma (Wieneke 2015, lftrain.piv.uncertainty; 68 % for a calibrated "
          "Gaussian error). Particles per window: by the particle table (true) and as the "
          "correlator's volumes show them (local maxima).", "",
          "| group | C | µ | method | vectors with σ | RMS σ u, v, w | RMS error u, v, w | "
          "coverage u, v, w (%) | particles / window (true; in volume) |",
          "|" + "---|" * 9]  # fmt: skip
    for r in report["summary"]:
        L.append(
            f"| {r['group']} (in {r['input']}) | {r['concentration_ppm']:g} | {r['mu']:g} | "
            f"{LABELS[r['method']]} | {r['sigma_vectors']} | "
            + ", ".join(f"{r[f'sigma_rms_{c}_vox']:.3f}" for c in "uvw") + " | "
            + ", ".join(f"{r[f'rms_sigma_set_{c}_vox']:.3f}" for c in "uvw") + " | "
            + ", ".join(f"{r[f'cover_{c}_pct']:.0f}" for c in "uvw")
            + f" | {r['particles_per_window_true']:.1f}; {r['particles_per_window']:.1f} |"
        )  # fmt: skip
    L.append("")
    if report.get("warnings"):
        L += ["## Warnings", ""] + [f"* {w}" for w in report["warnings"]] + [""]
    L += ["## Time", "", "| stage | seconds |", "|---|---:|"]
    for k, v in {**{f"setup {k}": v for k, v in report["setup_s"].items()},
                 **report["stage_s"]}.items():  # fmt: skip
        L.append(f"| {k} | {v:.1f} |")
    L += [f"| total | {report['seconds']:.1f} |", "",
          f"Load average {report['load_before'][0]:.2f} before, {report['load_after'][0]:.2f} "
          "after.", "", "Figures: " + ", ".join(f"`{f}`" for f in report.get("figures", [])), ""]  # fmt: skip
    return "\n".join(L)
