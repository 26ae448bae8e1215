"""Figures (matplotlib, headless): a montage of decoded views, the training curve."""

from __future__ import annotations

import os

import numpy as np

from lfsim.common.plots import pyplot, save_figure

__all__ = ["save_montage", "save_training_curve"]


def save_montage(
    path: str | os.PathLike[str],
    views: np.ndarray,
    view_index: np.ndarray,
    views_per_axis: int,
    *,
    title: str = "",
    gap: int = 2,
) -> None:
    """Save the views as one picture, view (jx, jy) at tile column jx, tile row jy, into the
    file ``path`` (atomically) or an open binary file.

    Args:
        views: (V, ny, nx) sub-aperture stack.
        view_index: (V, 2) (jx, jy) of each view (:attr:`lftrain.data.decode.Decoder.view_index`).
        views_per_axis: n_p, tiles per side; tiles without a view stay dark.
        title: a caption above the montage.
        gap: pixels between tiles.
    """
    views = np.asarray(views, dtype=np.float32)
    n_v, ny, nx = views.shape
    n = int(views_per_axis)
    step_y, step_x = ny + gap, nx + gap
    mont = np.full((n * step_y - gap, n * step_x - gap), np.nan, dtype=np.float32)
    for img, (jx, jy) in zip(views, view_index, strict=True):
        mont[jy * step_y : jy * step_y + ny, jx * step_x : jx * step_x + nx] = img
    finite = mont[np.isfinite(mont)]
    top = float(np.percentile(finite, 99.9)) if finite.size else 1.0
    top = top if top > 0 else (float(finite.max()) if finite.size and finite.max() > 0 else 1.0)
    plt = pyplot()
    inches = max(4.0, min(16.0, mont.shape[1] / 150))
    fig, ax = plt.subplots(figsize=(inches, inches * mont.shape[0] / mont.shape[1] + 0.4), dpi=150)
    cmap = plt.get_cmap("gray").with_extremes(bad="#202040")  # tiles without a view
    ax.imshow(np.ma.masked_invalid(mont), cmap=cmap, vmin=0, vmax=top, interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(
        f"{title}\n{n_v} views (tile column jx = u, row jy = v), {ny} x {nx} lenses each",
        fontsize=8,
    )
    save_figure(fig, path)


def save_training_curve(path: str | os.PathLike[str], history: list[dict]) -> None:
    """The hybrid loss (train, validation) and the validation Q against the epoch
    (:func:`lftrain.lfdnn.fit.fit`'s ``curve.png``); ``history``: log.csv's rows."""
    plt = pyplot()
    ep = [r["epoch"] for r in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5), dpi=100)
    a.plot(ep, [r["train_loss"] for r in history], "o-", label="train")
    a.plot(ep, [r["val_loss"] for r in history], "s-", label="validation")
    a.set_xlabel("epoch")
    a.set_ylabel("hybrid loss (Eq. 6)")
    a.set_yscale("log")
    a.legend()
    b.plot(ep, [r["val_q"] for r in history], "s-", color="C2")
    b.set_xlabel("epoch")
    b.set_ylabel("validation Q (Eq. 5)")
    b.set_ylim(0, 1)
    for ax in (a, b):
        ax.grid(True, alpha=0.3)
    save_figure(fig, path, what="curve")
