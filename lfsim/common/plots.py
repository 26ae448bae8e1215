"""Figures (matplotlib, headless): PSF and white-image pictures; :func:`pyplot` and
:func:`save_figure` for every other module that draws."""

from __future__ import annotations

import io
import os
from pathlib import Path

from lfsim.common.io import output_file


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (figures are only ever saved to files)."""
    import matplotlib  # heavy: matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy: matplotlib

    return plt


def save_figure(fig, path: str | os.PathLike[str] | io.IOBase, what: str = "--png") -> None:
    """Lay ``fig`` out, save it as a PNG into the file ``path`` (atomically:
    :func:`lfsim.common.io.output_file`, which names it ``what`` in its messages) or into an
    open binary file, and close it."""
    try:
        fig.tight_layout()
        if isinstance(path, io.IOBase):  # an open file (a temporary one of output_file)
            fig.savefig(path, format="png")
        else:
            with output_file(path, what=what) as tmp:
                fig.savefig(tmp, format="png")
    finally:
        pyplot().close(fig)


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
    save_figure(fig, path)


def save_white_png(path: str | Path, raw) -> None:
    """A white image beside a zoom on its centre (at most 100 x 100 px), axes in pixels."""
    plt = pyplot()
    rows, cols = raw.shape
    n = min(rows, cols, 100)
    r0, c0 = (rows - n) // 2, (cols - n) // 2
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.4), dpi=120)
    axes[0].imshow(raw, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    axes[0].set_title("white image", fontsize=9)
    axes[1].imshow(
        raw[r0 : r0 + n, c0 : c0 + n],
        cmap="gray",
        vmin=0,
        vmax=1,
        interpolation="nearest",
        extent=(c0 - 0.5, c0 + n - 0.5, r0 + n - 0.5, r0 - 0.5),
    )
    axes[1].set_title(f"centre, {n} x {n} px", fontsize=9)
    for ax in axes:
        ax.set_xlabel("column (px)")
        ax.set_ylabel("row (px)")
    save_figure(fig, path)
