"""lfsim.common.finite.nonfinite: the one wording of "NaN or infinite" every reader uses."""

import numpy as np
import pytest

from lfsim.common.finite import nonfinite


def test_finite_arrays_and_integers_pass():
    assert nonfinite(np.zeros((3, 4), np.float32)) is None
    assert nonfinite(np.arange(5)) is None  # integers cannot be NaN
    assert nonfinite([]) is None


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_counts_and_locates_the_first_bad_value(bad):
    a = np.ones((5, 7), np.float64)
    a[3, 6] = bad
    a[4, 0] = bad
    assert nonfinite(a, "pixels") == "2 of 35 pixels are NaN or infinite (the first at row 3, col 6)"


def test_other_ranks_say_the_index():
    v = np.zeros((2, 3, 4), np.float32)
    v[1, 2, 3] = np.nan
    assert nonfinite(v, "voxels") == "1 of 24 voxels are NaN or infinite (the first at index (1, 2, 3))"
    assert nonfinite(np.array([0.0, np.inf])) == "1 of 2 values are NaN or infinite (the first at index 1)"
    assert nonfinite(np.float32("nan")) == "1 of 1 values are NaN or infinite"


def test_no_reader_words_it_on_its_own():
    """The message lives in one place: no other module builds a 'NaN or infinite' or 'NaN/Inf'
    message from np.isfinite itself."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    offenders = []
    for pkg in ("lfsim", "lftrain"):
        for f in (root / pkg).rglob("*.py"):
            if f.name == "finite.py":
                continue
            text = f.read_text()
            for i, line in enumerate(text.splitlines(), 1):
                if ("NaN/Inf values" in line or "NaN or infinite pixels" in line
                        or "NaN or infinite voxels" in line or "(~np.isfinite(" in line):  # fmt: skip
                    offenders.append(f"{f.relative_to(root)}:{i}")
    assert not offenders, offenders
