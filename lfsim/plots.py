"""Figures (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

from lfsim.io import atomic_output


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (figures are only ever saved to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_psf_png(path: str | Path, psf, title: str = "") -> None:
    """Save a PSF crop as a PNG, axes in sensor pixels (col, row), colour bar in flux/px."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 4.4), dpi=120)
    h, w = psf.image.shape
    if h and w:
        extent = (psf.col0 - 0.5, psf.col0 + w - 0.5, psf.row0 + h - 0.5, psf.row0 - 0.5)
        im = ax.imshow(psf.image, extent=extent, cmap="magma", interpolation="nearest")
        fig.colorbar(im, ax=ax, label="flux per pixel")
    else:
        ax.text(
            0.5, 0.5, "no light on the sensor", ha="center", va="center", transform=ax.transAxes
        )
    ax.set_xlabel("column (px)")
    ax.set_ylabel("row (px)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
