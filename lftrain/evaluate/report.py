"""``lftrain evaluate``'s report: the rows of :mod:`lftrain.evaluate.protocol` -> means per
condition and method, the renderer comparison and Table 3's costs (``report.json``), and the
same as Markdown (``report.md``)."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lfsim.common.io import write_bytes
from lfsim.common.sysinfo import machine_name
from lftrain.data.targets import TRUTHS
from lftrain.evaluate.positions import position_errors
from lftrain.evaluate.protocol import (
    LOCALIZERS,
    METHODS,
    METRICS,
    POSITION_METRICS,
    truth_key,
    truth_label,
)
from lftrain.lfdnn.checkpoint import training_seconds
from lftrain.methods.registry import LABELS

#: depth bins of the position curves (71 voxels at the paper's depth: ~7 voxels a bin)
DEPTH_BINS = 10

__all__ = ["build_report", "markdown", "write_reports", "mean"]


#: ring edges of field radius (mm) of the noise-free position errors (issue 22: the perspective
#: of a wide field shows as a radial bias growing outwards)
RINGS_MM = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)  # the paper volume's corners are 9.97 mm out


def mean(rows: list[dict], key: str) -> float:
    vals = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def _positions(matches: dict, grid) -> dict:
    """Pooled position errors (:func:`lftrain.evaluate.positions.position_errors`): per condition,
    method and localiser; and, for the noise-free images pooled, against depth per method."""
    nz = grid.counts[2]
    table = []
    for (kind, value, m, loc), ms in sorted(matches.items(), key=lambda kv: str(kv[0])):
        e = position_errors(ms, grid.voxel, nz).to_dict()
        e.pop("by_depth")
        e.pop("by_radius")
        table.append({"condition": kind, "value": value, "method": m, "localizer": loc, **e})
    pooled, depth, rings = [], {}, {}
    methods = sorted({k[2] for k in matches}, key=METHODS.index)
    for m in methods:
        for loc in LOCALIZERS:
            ms = [x for (kind, _, mm, ll), v in matches.items() if kind == "C" and mm == m
                  and ll == loc for x in v]  # fmt: skip
            if not ms:
                continue
            e = position_errors(
                ms, grid.voxel, nz, DEPTH_BINS, RINGS_MM, (grid.counts[1], grid.counts[0])
            ).to_dict()
            if loc == LOCALIZERS[0]:
                depth[m] = e["by_depth"]
                rings[m] = e["by_radius"]
            e.pop("by_depth")
            e.pop("by_radius")
            pooled.append({"method": m, "localizer": loc, **e})
    return {"table": table, "noise_free": pooled, "by_depth": depth, "by_radius": rings}


def build_report(s, cfg, W, op, run, data, rows, cross, curve, wall, matches=None, grid=None,
                 record=None) -> dict:  # fmt: skip
    """The report (report.json's content) of :func:`lftrain.evaluate.protocol.run_protocol`'s
    rows: means per condition and method (Q against every truth of
    :data:`lftrain.data.targets.TRUTHS`, the paper's detection metrics, position errors), the
    renderer comparison, Table 3's costs."""
    qkeys = [truth_key(sp, sg) for sp, sg in TRUTHS]

    groups: dict[tuple, list] = defaultdict(list)
    for r in rows:
        groups[(r["condition"], r["value"], r["method"])].append(r)
    table = []
    for (kind, value, m), rs in sorted(groups.items()):
        entry = {"condition": kind, "value": value, "method": m, "samples": len(rs)}
        for k in (*METRICS, *qkeys, *POSITION_METRICS, "elongation_ratio", "residual", "seconds"):
            entry[k] = mean(rs, k)
        table.append(entry)
    cross_table = []
    cg: dict[tuple, list] = defaultdict(list)
    for r in cross:
        cg[(r["renderer"],)].append(r)
    for (name,), rs in sorted(cg.items()):
        cross_table.append(
            {
                "renderer": name,
                "samples": len(rs),
                **{
                    k: mean(rs, k)
                    for k in (*METRICS, "residual", "image_l1_vs_stored", "volume_q_vs_stored")
                },
            }
        )
    per_image = {m: mean([r for r in rows if r["method"] == m], "seconds") for m in s.methods}
    pr = mean([r for r in rows if r["method"] == "pr-mart"], "seconds_pre_recognition")
    iters = {
        m: mean([r for r in rows if r["method"] == m], "seconds_iterations")
        for m in ("mart", "pr-mart")
    }

    train_s = training_seconds(run)  # the run's log.csv has each epoch's seconds
    w_s = W.build_seconds
    timing = {
        "weight_matrix_s": w_s,
        "operator_setup_s": op.setup_seconds,
        "pre_recognition_s": pr,
        "mart_iterations_s": iters,
        "training_s": train_s,
        "seconds_per_image": per_image,
        "total_100_pairs_s": {
            m: (train_s if m == "lf-dnn" else w_s + op.setup_seconds) + 200 * per_image[m]
            for m in s.methods
        },
        "training_note": "sum of the epochs' seconds in the run's log.csv (0 without one)",
    }
    return {
        "machine": machine_name(),
        "run": str(run),
        "data": str(data),
        "config": cfg.name,
        "settings": {
            **{k: v for k, v in asdict(s).items() if k not in ("mart", "pr_mart")},
            "mart": s.mart.to_dict(),
            "pr_mart": s.pr_mart.to_dict(),
        },
        "weights": W.stats(),
        "run_target": record.target.name if record is not None else None,
        "truths": [
            {"key": truth_key(sp, sg), "label": truth_label(sp, sg), "headline": i == 0}
            for i, (sp, sg) in enumerate(TRUTHS)
        ],
        "results": table,
        "positions": _positions(matches, grid) if matches else None,
        "cross_renderer": cross_table,
        "timing": timing,
        "quality_vs_time": curve,
        "samples": rows,
        "wall_seconds": wall,
    }


def _fmt(v: float, nd: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def markdown(rep: dict) -> str:
    """report.md: the report's tables as Markdown."""
    L = [f"# lftrain evaluate: {rep['config']} ({rep['machine']})", ""]
    L += [f"Run `{rep['run']}`, data `{rep['data']}`; means over the samples of each row.", ""]
    truths = rep.get("truths") or []
    if truths:
        L += ["Q is against the same truth for every method: " + truths[0]["label"] + " (the "
              "headline; the run was trained against `" + str(rep.get("run_target")) + "`). "
              "Q against the other truths of the fixed set follows in its own table.", ""]  # fmt: skip
    for kind, title in (
        ("C", "Against concentration C (ppm), noise-free"),
        ("mu", "Against noise mu"),
    ):
        L += [f"## {title}", "", "| " + ("C" if kind == "C" else "mu") + " | method | n | Q | recall "
              "| ghost rate | precision | ghosts/true | z extent (mm) | residual | s/image |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rep["results"]:
            if r["condition"] != kind:
                continue
            L.append(
                f"| {r['value']:g} | {LABELS[r['method']]} | {r['samples']} | {_fmt(r['q'])} | "
                f"{_fmt(r['recall'], 2)} | {_fmt(r['ghost_rate'], 2)} | {_fmt(r['precision'], 2)} | "
                f"{_fmt(r['ghosts_per_true'], 2)} | {_fmt(r['elongation_z_mm'], 2)} | "
                f"{_fmt(r['residual'], 3)} | {_fmt(r['seconds'], 2)} |"
            )
        L.append("")
    if len(truths) > 1:
        L += ["## Q against each truth", "",
              "| condition | method | " + " | ".join(t["label"] for t in truths) + " |",
              "|---|---|" + "---|" * len(truths)]  # fmt: skip
        for r in rep["results"]:
            cond = ("C " if r["condition"] == "C" else "mu ") + f"{r['value']:g}"
            L.append(f"| {cond} | {LABELS[r['method']]} | "
                     + " | ".join(_fmt(r.get(t["key"])) for t in truths) + " |")  # fmt: skip
        L.append("")
    pos = rep.get("positions")
    if pos:
        L += ["## Particle positions", "",
              "Detections (regional maxima) localised to sub-voxel precision and matched one to "
              "one to the true particles by optimal assignment within a radius (Euclidean, "
              "voxels; lftrain.evaluate.positions). Errors are detection - truth of the pairs within 2 "
              "voxels; lateral pools x and y. Noise-free images pooled:", "",
              "| method | localiser | recall 1 vox | recall 2 vox | precision 1 | precision 2 | "
              "lateral bias / RMS (vox) | axial bias / RMS (vox) | lateral RMS (um) | axial RMS (um) |",
              "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for e in pos["noise_free"]:
            L.append(
                f"| {LABELS[e['method']]} | {e['localizer']} | {_fmt(e['recall'].get('1'), 2)} | "
                f"{_fmt(e['recall'].get('2'), 2)} | {_fmt(e['precision'].get('1'), 2)} | "
                f"{_fmt(e['precision'].get('2'), 2)} | {_fmt(e['lateral_bias_vox'], 3)} / "
                f"{_fmt(e['lateral_rms_vox'], 3)} | {_fmt(e['axial_bias_vox'], 3)} / "
                f"{_fmt(e['axial_rms_vox'], 3)} | {_fmt(e['lateral_rms_um'], 1)} | "
                f"{_fmt(e['axial_rms_um'], 1)} |"
            )
        if pos.get("by_radius"):
            L += ["", "By field radius (noise-free, first localiser; radial bias: the lateral "
                  "error along the outward radius times the sign of z, negative for a network "
                  "that places particles under their chief ray):", "",
                  "| method | ring (mm) | true | recall 1 vox | radial bias (vox) | lateral bias / RMS (vox) | axial RMS (vox) |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
            for m, ring_rows in pos["by_radius"].items():
                for e in ring_rows:
                    L.append(
                        f"| {LABELS[m]} | {e['r_lo_mm']:g}-{e['r_hi_mm']:g} | {e['true']} | "
                        f"{_fmt(e['recall'].get('1'), 2)} | {_fmt(e['radial_bias_vox'], 3)} | "
                        f"{_fmt(e['lateral_bias_vox'], 3)} / {_fmt(e['lateral_rms_vox'], 3)} | "
                        f"{_fmt(e['axial_rms_vox'], 3)} |"
                    )
        L += ["", "Under noise (first localiser):", "",
              "| mu | method | recall 1 vox | recall 2 vox | precision 1 | axial RMS (vox) | lateral RMS (vox) |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
        for e in pos["table"]:
            if e["condition"] != "mu" or e["localizer"] != LOCALIZERS[0]:
                continue
            L.append(
                f"| {e['value']:g} | {LABELS[e['method']]} | {_fmt(e['recall'].get('1'), 2)} | "
                f"{_fmt(e['recall'].get('2'), 2)} | {_fmt(e['precision'].get('1'), 2)} | "
                f"{_fmt(e['axial_rms_vox'], 3)} | {_fmt(e['lateral_rms_vox'], 3)} |"
            )
        L += ["", "Against depth: `positions_depth.png` (recall within 1 voxel and axial RMS of "
              "the noise-free images per depth bin; z = 0 is the focal plane).", ""]  # fmt: skip
    if rep["cross_renderer"]:
        L += ["## LF-DNN across renderers (noise-free test samples)", "",
              "| renderer | n | Q | recall | ghost rate | precision | residual |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rep["cross_renderer"]:
            L.append(
                f"| {r['renderer']} | {r['samples']} | {_fmt(r['q'])} | {_fmt(r['recall'], 2)} | "
                f"{_fmt(r['ghost_rate'], 2)} | {_fmt(r['precision'], 2)} | {_fmt(r['residual'])} |"
            )
        other = [
            r for r in rep["cross_renderer"] if math.isfinite(r.get("volume_q_vs_stored", math.nan))
        ]
        if other:
            o = other[0]
            L += ["", f"The {o['renderer']} images differ from the stored ones by "
                  f"{100 * o['image_l1_vs_stored']:.1f} % L1 (mean), and the network's volumes "
                  f"from its volumes of the stored images by Q {o['volume_q_vs_stored']:.5f}."]  # fmt: skip
        L.append("")
    t = rep["timing"]
    ms = [m for m in METHODS if m in t["seconds_per_image"]]
    L += ["## Computational cost (Table 3)", "", "| | " + " | ".join(LABELS[m] for m in ms) + " |",
          "|---|" + "---|" * len(ms)]  # fmt: skip

    def row(name: str, vals: list[str]) -> None:
        L.append(f"| {name} | " + " | ".join(vals) + " |")

    row(
        "Weight matrix", [_fmt(t["weight_matrix_s"], 1) + " s" if m != "lf-dnn" else "-" for m in ms]
    )
    row(
        "Pre-recognition",
        [_fmt(t["pre_recognition_s"], 2) + " s" if m == "pr-mart" else "-" for m in ms],
    )
    row(
        "MART iterations",
        [_fmt(t["mart_iterations_s"][m], 2) + " s" if m != "lf-dnn" else "-" for m in ms],
    )
    row(
        "Model training",
        [_fmt(t["training_s"] / 3600, 2) + " h" if m == "lf-dnn" else "-" for m in ms],
    )
    row("Reconstruction / image", [_fmt(t["seconds_per_image"][m], 2) + " s" for m in ms])
    row("Total for 100 image pairs", [_fmt(t["total_100_pairs_s"][m] / 3600, 3) + " h" for m in ms])
    w = rep["weights"]
    L += ["", f"Weight matrix: {w['basis']} basis, supersample {w['supersample']}, "
          f"{w['voxels']:,} voxels, {w['nnz']:,} non-zeros "
          f"({w['nnz_per_voxel']:.0f} per voxel), {w['bytes'] / 1e9:.2f} GB as MART holds it"
          + (f"; loaded from `{w['loaded_from']}` (its build time is the one recorded in the file)."
             if w.get("loaded_from") else "."), ""]  # fmt: skip
    L += ["Figures: `fig11.png` (the panels of paper Fig. 11), `slices.png` (x-z maximum "
          "projections, Fig. 3/10), `quality_time.png`.", ""]  # fmt: skip
    return "\n".join(L)


def write_reports(out: Path, report: dict) -> None:
    """Write ``out/report.json`` and ``out/report.md``, each atomically."""
    for name, text in (("report.json", json.dumps(report, indent=1, default=float)),
                       ("report.md", markdown(report))):  # fmt: skip
        write_bytes(out / name, text.encode("utf-8"), what="report")
