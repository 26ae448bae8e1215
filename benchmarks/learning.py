"""What limits the LF-DNN's quality (issue 11): short trainings on fields rendered on the fly
(:class:`lftrain.data.synthetic.FieldStream`), each for a fixed wall time, printing the validation Q
against the Gaussian sigma = 0.75 voxel truth (the headline truth of ``lftrain evaluate``) and
against the trilinear truth, recall within 1 and 2 voxels, ghost rate and the axial and lateral
RMS (:func:`benchmarks.curve.scores`) as samples are seen, for a list of variants: the target model
(trilinear or Gaussian), the symmetries that reuse a render, the model width and depth, the loss
weight rule. Validation: the same 48 fixed fields (their own stream) for every variant.

Run: ``.venv/bin/python -m benchmarks.learning [--minutes 12] [--variants tri,g075,g075s4]``;
it writes ``learning.csv`` and ``learning.png`` in ``--out`` (default ``out/learning``).
Variants (name: settings): see :data:`VARIANTS`. Adam at 1e-3, batch 16, one DataLoader worker,
one torch thread for the step (so that two variants could share this 2-core machine); a curve
point every minute of wall time.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from benchmarks.curve import scores, write_csv
from lfsim.camera.load import load_config
from lfsim.common.resources import config_path
from lfsim.common.sysinfo import machine_name
from lftrain.data.synthetic import VALIDATION, FieldStream
from lftrain.data.targets import TargetSettings, voxelize
from lftrain.evaluate.metrics import quality
from lftrain.lfdnn.loss import hybrid_loss
from lftrain.lfdnn.model import LFDNN, ModelSpec

#: the position metrics of benchmarks.curve logged beside Q
POSITION_KEYS = (
    "recall_1vox",
    "recall_2vox_pooled",
    "ghost_rate",
    "axial_rms_vox",
    "lateral_rms_vox",
)

#: name -> (target, symmetries, width, enc, dec, nonzero_threshold, nonzero_weight)
VARIANTS = {
    "tri": (TargetSettings("trilinear"), 1, 64, 2, 2, 0.0, 0.0),
    "g075": (TargetSettings("gaussian", 0.75), 1, 64, 2, 2, 0.01, 0.0),
    "g075s4": (TargetSettings("gaussian", 0.75), 4, 64, 2, 2, 0.01, 0.0),
    "g075-w1": (TargetSettings("gaussian", 0.75), 4, 64, 2, 2, 0.01, 1.0),
    "g075-wide": (TargetSettings("gaussian", 0.75), 4, 128, 2, 2, 0.01, 0.0),
    "g075-deep": (TargetSettings("gaussian", 0.75), 4, 64, 4, 4, 0.01, 0.0),
    "g075-tiny": (TargetSettings("gaussian", 0.75), 4, 16, 1, 1, 0.01, 0.0),
    "g100": (TargetSettings("gaussian", 1.0), 4, 64, 2, 2, 0.01, 0.0),
    "g050": (TargetSettings("gaussian", 0.5), 4, 64, 2, 2, 0.01, 0.0),
}


def run_variant(name: str, cfg, minutes: float, val_n: int, seed: int) -> list[dict]:
    target, sym, width, enc, dec, thr, w = VARIANTS[name]
    torch.manual_seed(0)
    train = FieldStream(cfg, 10**8, seed=seed, target=target, symmetries=sym)
    val = FieldStream(cfg, val_n, seed=seed, stream=VALIDATION, noise_mu=None, fixed=True,
                      with_table=True, target=target)  # fmt: skip
    items = [val[i] for i in range(val_n)]
    tables = [it["table"].numpy() for it in items]
    vx = torch.stack([it["views"] for it in items])
    truths = {
        "g075": [voxelize(it["table"].numpy(), val.voxels, spread="gaussian", sigma_vox=0.75).volume
                 for it in items],
        "tri": [voxelize(it["table"].numpy(), val.voxels).volume for it in items],
    }  # fmt: skip
    model = LFDNN(vx.shape[1], truths["tri"][0].shape[0], ModelSpec(width, enc, dec))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loader = DataLoader(train, batch_size=16, num_workers=1, shuffle=False,
                        multiprocessing_context="spawn", persistent_workers=True)  # fmt: skip

    def score() -> dict[str, float]:
        model.eval()
        with torch.no_grad():
            out = torch.cat([model(vx[i : i + 16]) for i in range(0, len(vx), 16)])
        model.train()
        out = list(out.clamp(min=0).numpy())
        m = scores(out, val.voxels, tables, truths["g075"])
        m["tri"] = float(np.mean([quality(o, t) for o, t in zip(out, truths["tri"], strict=True)]))
        return {"g075": m["q_g075"], **m}

    rows, seen, t0, last = [], 0, time.perf_counter(), time.perf_counter()
    for batch in loader:
        x, y, c = batch["views"], batch["target"], batch["concentration_ppm"]
        loss = hybrid_loss(model(x), y, c, 2.0, thr, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        seen += len(x)
        now = time.perf_counter()
        if now - last >= 60 or now - t0 >= minutes * 60:
            q = score()
            last = now
            row = {"variant": name, "seen": seen, "minutes": round((now - t0) / 60, 2),
                   "loss": round(float(loss.detach()), 4), "val_q_g075": round(q["g075"], 4),
                   "val_q_tri": round(q["tri"], 4), "samples_per_s": round(seen / (now - t0), 1),
                   **{k: round(q[k], 4) for k in POSITION_KEYS}}  # fmt: skip
            print(json.dumps(row), flush=True)
            rows.append(row)
            if now - t0 >= minutes * 60:
                break
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.learning", description=__doc__)
    ap.add_argument("--camera", default="small")
    ap.add_argument("--minutes", type=float, default=12.0)
    ap.add_argument("--variants", default="tri,g075,g075s4")
    ap.add_argument("--val", type=int, default=48)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", default="out/learning")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = load_config(config_path(a.camera))
    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {unknown} (have {', '.join(VARIANTS)})")
    print(f"machine: {machine_name()}; camera {a.camera}; {a.minutes:g} min per variant")
    rows = [r for v in names for r in run_variant(v, cfg, a.minutes, a.val, a.seed)]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "learning.csv", rows)
    from lfsim.common.plots import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for v in names:
        pts = [(r["seen"], r["val_q_g075"]) for r in rows if r["variant"] == v]
        ax.plot(*zip(*pts, strict=True), "o-", label=v)
    ax.set_xlabel("training samples seen")
    ax.set_ylabel("validation Q (Gaussian 0.75 truth)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "learning.png", dpi=110)
    print(f"wrote {out / 'learning.csv'} and {out / 'learning.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
