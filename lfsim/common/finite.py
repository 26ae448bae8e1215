"""The one test of "are these numbers usable?" for arrays: images, volumes, particle tables,
weights. Every reader and method that refuses NaN or infinite values words it the same way,
through :func:`nonfinite`, and raises its own error type (InputError, CorruptShardError,
BadInput, ValueError) with its own prefix naming the file, sample or argument."""

from __future__ import annotations

from typing import Any

import numpy as np


def _where(index: tuple[int, ...]) -> str:
    if len(index) == 2:
        return f"row {index[0]}, col {index[1]}"
    if len(index) == 1:
        return f"index {index[0]}"
    return "index (" + ", ".join(str(i) for i in index) + ")"


def nonfinite(values: Any, unit: str = "values") -> str | None:
    """None when every element of ``values`` is finite, else why not, e.g.
    ``"3 of 40401 pixels are NaN or infinite (the first at row 100, col 7)"``.

    Args:
        values: an array-like of any shape (numbers; a torch tensor on the CPU works too).
        unit: what the elements are called in the message ("pixels", "voxels", "values").
    Cost: one ``np.isfinite`` pass (about 2.5 ms for a 3001^2 float32 image on 2 cores); the
    counting runs only when something is wrong.
    """
    a = np.asarray(values)
    if a.dtype.kind not in "fc":  # integers and booleans are always finite
        return None
    ok = np.isfinite(a)
    if ok.all():
        return None
    bad = ~ok
    first = tuple(int(i) for i in np.argwhere(bad)[0]) if a.ndim else ()
    where = f" (the first at {_where(first)})" if first else ""
    return f"{int(bad.sum())} of {a.size} {unit} are NaN or infinite{where}"
