"""``lftrain evaluate``'s figures from the report (:mod:`lftrain.evaluate.report`):
``fig11.png``, ``slices.png``, ``quality_time.png``, ``positions_depth.png``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lfsim.common.io import output_file
from lfsim.common.plots import pyplot
from lftrain.evaluate.protocol import METHODS
from lftrain.methods.registry import LABELS

__all__ = ["save_figures"]


def _save(fig, path: Path) -> None:
    """One figure through :func:`lfsim.common.io.output_file` (atomic; an OSError names the file)."""
    with output_file(path, what="figure") as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def save_figures(out: Path, rep: dict, example, grid) -> None:
    """fig11.png (the panels of paper Fig. 11 from the report's rows), slices.png (x-z maximum
    projections of ``example`` = (C, id, target, {method: volume}), on ``grid``) and
    quality_time.png (the report's quality-against-time curve)."""
    from matplotlib.ticker import NullFormatter  # heavy: matplotlib

    plt = pyplot()

    res = rep["results"]
    methods = [m for m in METHODS if any(r["method"] == m for r in res)]
    fig, axes = plt.subplots(3, 2, figsize=(9, 10))
    for col, kind in enumerate(("C", "mu")):
        for row_, (key, name) in enumerate(
            (("q", "Q"), ("recall", "Recall"), ("ghost_rate", "Ghost rate"))
        ):
            ax = axes[row_, col]
            for m in methods:
                pts = sorted(
                    (r["value"], r[key]) for r in res if r["condition"] == kind and r["method"] == m
                )
                if pts:
                    ax.plot(*zip(*pts, strict=True), "o-", label=LABELS[m])
            ax.set_xlabel("C (ppm), noise-free" if kind == "C" else "noise mu (C = 0.5 ppm)")
            if kind == "mu":
                ax.set_xscale("log")
            ax.set_ylabel(name)
            ax.set_title(f"({'abcdef'[row_ * 2 + col]})")
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.tight_layout()
    _save(fig, out / "fig11.png")
    plt.close(fig)

    if example is not None:
        c, i, tgt, vols = example
        panels = [("ground truth", tgt)] + [(LABELS[m], v) for m, v in vols.items()]
        fig, axes = plt.subplots(1, len(panels), figsize=(2.2 * len(panels), 6), squeeze=False)
        sx, sy, sz = grid.size
        for ax, (name, v) in zip(axes[0], panels, strict=True):
            mip = np.max(np.maximum(v, 0), axis=1)  # (nz, nx): max over y
            ax.imshow(mip / max(float(mip.max()), 1e-30), cmap="magma", origin="lower",
                      extent=(-sx / 2, sx / 2, -sz / 2, sz / 2), aspect="auto")  # fmt: skip
            ax.set_title(name)
            ax.set_xlabel("x (mm)")
        axes[0, 0].set_ylabel("z (mm)")
        fig.suptitle(f"x-z maximum projection over y, sample {i}, C = {c:g} ppm")
        fig.tight_layout()
        _save(fig, out / "slices.png")
        plt.close(fig)

    curve = rep["quality_vs_time"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in ("mart", "pr-mart"):
        pts = curve.get(m) or []
        if pts:
            ax.plot(
                [p["seconds"] for p in pts],
                [p["q"] for p in pts],
                "o-",
                label=f"{LABELS[m]} (1..{len(pts)} it.)",
            )
    if curve.get("lf-dnn"):
        ax.plot([curve["lf-dnn"]["seconds"]], [curve["lf-dnn"]["q"]], "*", ms=14, label="LF-DNN")
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("seconds per image")
    ax.set_ylabel("Q")
    ax.set_title(
        f"quality against time, sample {curve['id']}, C = {curve['concentration_ppm']:g} ppm"
    )
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    _save(fig, out / "quality_time.png")
    plt.close(fig)

    pos = rep.get("positions")
    if pos and pos.get("by_depth"):
        fig, axes = plt.subplots(1, 3, figsize=(13, 4))
        for m, rows in pos["by_depth"].items():
            z = [r["z_mm"] for r in rows]
            axes[0].plot(z, [r["recall"].get("1", np.nan) for r in rows], "o-", label=LABELS[m])
            axes[1].plot(z, [r["axial_rms_vox"] for r in rows], "o-", label=LABELS[m])
            axes[2].plot(z, [r["lateral_rms_vox"] for r in rows], "o-", label=LABELS[m])
        for ax, name in zip(
            axes, ("recall within 1 voxel", "axial RMS (voxels)", "lateral RMS (voxels)"),
            strict=True,
        ):
            ax.axvline(0.0, color="0.6", lw=0.8, ls="--")  # the focal plane
            ax.set_xlabel("z (mm), 0 = focal plane")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.suptitle("particle positions against depth (noise-free samples pooled)")
        fig.tight_layout()
        _save(fig, out / "positions_depth.png")
        plt.close(fig)
