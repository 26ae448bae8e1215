"""Learning curves with positions (issue 11): validation Q, recall and position errors of a
training run's checkpoints against the training samples they had seen.

``lftrain fit`` logs only the validation loss and Q per epoch. This benchmark scores saved
checkpoints (``epoch-NN.pt`` copies of ``RUN/last.pt``, or ``last.pt`` / ``best.pt``) on a set
of fresh fields rendered by the exact analytic tracer, from a stream no training or
validation uses (``--seed``, the VALIDATION stream), noise-free, equal numbers per
concentration: Q against the Gaussian sigma = 0.75 voxel truth (the headline truth of
``lftrain evaluate``), the paper's recall and ghost rate (Eq. 10-11), recall within 1 and 2
voxels of the one-to-one matching, and the axial and lateral RMS of the pairs within 2 voxels
(``gauss3`` localiser; :mod:`lftrain.evaluate.positions`), as ``lftrain evaluate`` reports them. The
first row, ``truth``, scores the truth volume itself through the same detector, localiser and
matching: the ceiling of these metrics for a perfect reconstruction (particles closer than
the truth's Gaussians resolve merge into one detection). The network sees the views exactly as in
training (:class:`lftrain.data.synthetic.FieldStream`, the run's decoder settings).

Run: ``.venv/bin/python -m benchmarks.curve --snapshots runs/small-300k-snap [--fields 100]``
(several ``--snapshots`` folders or checkpoint files may be given, with ``--labels``); writes
``curve.csv``, ``curve_by_c.csv`` (the truth and each run's last checkpoint per concentration)
and ``curve.png`` in ``--out`` (default ``out/curve``). The samples seen of a
checkpoint are ``epoch x data.samples_per_epoch`` of its run record.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import time
from pathlib import Path

import numpy as np
import torch

from lfsim.common.sysinfo import machine_name
from lftrain.data.synthetic import VALIDATION, FieldStream
from lftrain.data.targets import TargetSettings
from lftrain.evaluate.metrics import detect, quality, score
from lftrain.evaluate.positions import localize, match_sample, position_errors, true_positions
from lftrain.lfdnn.checkpoint import RECORD_KEY, load_checkpoint, model_from_checkpoint

#: the headline truth of lftrain evaluate
HEADLINE = TargetSettings("gaussian", 0.75)
#: matching radii (voxels); the errors are those of the pairs within the first, as in evaluate
RADII = (2.0, 1.0)


def checkpoints(paths: list[str]) -> list[Path]:
    """The checkpoint files of folders (``*.pt``, ordered by the epoch in their name) or files."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(p.glob("*.pt"), key=lambda f: (_epoch_of(f.name), f.name))
            if not files:
                raise SystemExit(f"--snapshots {p}: no *.pt files")
            out += files
        elif p.is_file():
            out.append(p)
        else:
            raise SystemExit(f"--snapshots {p}: no such file or folder")
    return out


def _epoch_of(name: str) -> int:
    m = re.search(r"(\d+)", name)
    return int(m.group(1)) if m else 10**9


def fields_for(ck: dict, n: int, seed: int) -> tuple[FieldStream, list[dict]]:
    """n noise-free fields of the (seed, VALIDATION) stream, decoded as the run decodes."""
    rec = ck[RECORD_KEY]
    d = rec.decoder
    stream = FieldStream(rec.config, n, seed=seed, stream=VALIDATION, noise_mu=None, fixed=True,
                         with_table=True, target=HEADLINE, views=d.views,
                         orientation=d.orientation, interpolation=d.interpolation)  # fmt: skip
    return stream, [stream[i] for i in range(n)]


def evaluate_checkpoint(ck: dict, stream: FieldStream, items: list[dict]) -> dict[str, float]:
    """The metrics of one checkpoint on the fields (module docstring)."""
    model = model_from_checkpoint(ck)
    vols = []
    with torch.no_grad():
        for i in range(0, len(items), 16):
            x = torch.stack([it["views"] for it in items[i : i + 16]])
            vols += list(model(x).clamp(min=0).numpy())
    return metrics(vols, stream, items)


def metrics(vols: list[np.ndarray], stream: FieldStream, items: list[dict]) -> dict[str, float]:
    """The metrics of volumes (nz, ny, nx) reconstructed from the fields ``items`` (their
    ``table`` and their ``target``, the headline truth)."""
    return scores(vols, stream.voxels, [it["table"].numpy() for it in items],
                  [it["target"].numpy() for it in items])  # fmt: skip


def scores(vols, grid, tables, truths) -> dict[str, float]:
    """The metrics (module docstring) of volumes against particle tables (rows x, y, z mm, ...)
    and truth volumes, on the voxel grid ``grid`` (:class:`lfsim.camera.grids.VoxelGrid`)."""
    rows, matches = [], []
    for vol, parts, tgt in zip(vols, tables, truths, strict=True):
        det = detect(vol)
        sc = score(vol, tgt, parts, grid.size, grid.voxel, detection=det)
        rows.append({"q": quality(vol, tgt), "recall_eq10": sc.recall, "ghost_rate": sc.ghost_rate})
        found = localize(vol, det[0], "gauss3", det[1])
        tp = true_positions(parts, grid.size, grid.voxel)
        matches.append(match_sample(found, tp, RADII))
    pe = position_errors(matches, grid.voxel, grid.shape[0])
    per_image_r1 = [
        float(m.true_hit[1.0].mean()) if m.true_hit[1.0].size else np.nan for m in matches
    ]
    return {
        "q_g075": float(np.mean([r["q"] for r in rows])),
        "recall_eq10": float(np.nanmean([r["recall_eq10"] for r in rows])),
        "ghost_rate": float(np.nanmean([r["ghost_rate"] for r in rows])),
        "recall_1vox": float(np.nanmean(per_image_r1)),
        "recall_1vox_pooled": pe.recall["1"],
        "recall_2vox_pooled": pe.recall["2"],
        "precision_1vox": pe.precision["1"],
        "axial_rms_vox": pe.axial_rms_vox,
        "lateral_rms_vox": pe.lateral_rms_vox,
    }


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rows of equal keys as a CSV file with a header (the keys of the first row)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def per_concentration(label, name, vols, stream, items) -> list[dict]:
    """:func:`metrics` of the fields of each concentration apart."""
    out = []
    for c in sorted({round(float(it["concentration_ppm"]), 6) for it in items}):
        sel = [k for k, it in enumerate(items) if round(float(it["concentration_ppm"]), 6) == c]
        m = metrics([vols[k] for k in sel], stream, [items[k] for k in sel])
        out.append({"run": label, "checkpoint": name, "concentration_ppm": c, "fields": len(sel),
                    **{k: round(v, 4) for k, v in m.items()}})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.curve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--snapshots", nargs="+", required=True, help="folders of *.pt or files")
    ap.add_argument("--labels", nargs="*", default=None, help="one per --snapshots entry")
    ap.add_argument("--fields", type=int, default=100, help="fresh fields (default 100)")
    ap.add_argument("--seed", type=int, default=20261216, help="the fields' stream seed")
    ap.add_argument("--out", default="out/curve")
    a = ap.parse_args(argv)
    if a.fields < 1:
        ap.error("--fields must be >= 1")
    labels = a.labels or [Path(s).name for s in a.snapshots]
    if len(labels) != len(a.snapshots):
        ap.error("--labels: one per --snapshots entry")
    print(f"machine: {machine_name()}; {a.fields} fields of stream seed {a.seed}")
    rows, cache, by_c, last = [], {}, [], {}
    for label, snap in zip(labels, a.snapshots, strict=True):
        for path in checkpoints([snap]):
            ck = load_checkpoint(path)
            rec = ck[RECORD_KEY]
            key = (rec.camera_toml, rec.decoder)
            if key not in cache:
                t0 = time.perf_counter()
                cache[key] = fields_for(ck, a.fields, a.seed)
                print(f"rendered {a.fields} fields in {time.perf_counter() - t0:.1f} s", flush=True)
                stream, items = cache[key]
                vols = [it["target"].numpy() for it in items]
                m = metrics(vols, stream, items)
                row = {"run": "truth", "checkpoint": "-", "epoch": 0, "seen": 0,
                       **{k: round(v, 4) for k, v in m.items()}, "seconds": 0.0}  # fmt: skip
                print(json.dumps(row), flush=True)
                rows.append(row)
                by_c += per_concentration("truth", "-", vols, stream, items)
            epoch = int(ck.get("epoch", 0))
            per_epoch = int(rec.fit.samples_per_epoch)
            t0 = time.perf_counter()
            m = evaluate_checkpoint(ck, *cache[key])
            row = {"run": label, "checkpoint": path.name, "epoch": epoch,
                   "seen": epoch * per_epoch, **{k: round(v, 4) for k, v in m.items()},
                   "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
            print(json.dumps(row), flush=True)
            rows.append(row)
            last[label] = (path, ck)
    for label, (path, ck) in last.items():  # the last checkpoint of each run, per concentration
        stream, items = cache[(ck[RECORD_KEY].camera_toml, ck[RECORD_KEY].decoder)]
        model = model_from_checkpoint(ck)
        with torch.no_grad():
            vols = [model(it["views"][None]).clamp(min=0)[0].numpy() for it in items]
        by_c += per_concentration(label, path.name, vols, stream, items)
    for r in by_c:
        print(json.dumps(r), flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "curve.csv", rows)
    write_csv(out / "curve_by_c.csv", by_c)
    plot(rows, out / "curve.png")
    print(f"wrote {out / 'curve.csv'}, {out / 'curve_by_c.csv'} and {out / 'curve.png'}")
    return 0


def plot(rows: list[dict], path: Path) -> None:
    """Q, recall and RMS errors against samples seen, one line per run."""
    from lfsim.common.plots import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    panels = (
        (("q_g075", "Q (Gaussian 0.75 truth)"),),
        (("recall_1vox", "recall ≤ 1 vox"), ("recall_2vox_pooled", "recall ≤ 2 vox (pooled)"),
         ("recall_eq10", "recall (Eq. 10)")),
        (("axial_rms_vox", "axial RMS"), ("lateral_rms_vox", "lateral RMS")),
    )  # fmt: skip
    runs = [r for r in dict.fromkeys(r["run"] for r in rows) if r != "truth"]
    truth = next((r for r in rows if r["run"] == "truth"), None)
    for ax, panel in zip(axes, panels, strict=True):
        for k, (key, name) in enumerate(panel):
            colour = f"C{k}"
            for j, run in enumerate(runs):
                pts = sorted((r["seen"], r[key]) for r in rows if r["run"] == run)
                ax.plot(*zip(*pts, strict=True), "o-" if j == 0 else "s--", ms=3, color=colour,
                        alpha=1.0 if j == 0 else 0.6, label=f"{name} ({run})")  # fmt: skip
            if truth is not None:
                ax.axhline(
                    truth[key], color=colour, ls=":", lw=1, label=f"{name} of the truth volume"
                )
        ax.set_xlabel("training samples seen")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("validation")
    axes[2].set_ylabel("voxels")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
