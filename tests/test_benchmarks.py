"""benchmarks.curve on the shipped model: the truth row is the ceiling it says it is."""

from __future__ import annotations

import csv

import pytest

from benchmarks import curve


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_curve_scores_truth_and_checkpoint(tmp_path):
    out = tmp_path / "curve"
    assert curve.main(["--snapshots", "models/small/best.pt", "--labels", "shipped",
                       "--fields", "10", "--out", str(out)]) == 0  # fmt: skip
    rows = list(csv.DictReader(open(out / "curve.csv")))
    assert [r["run"] for r in rows] == ["truth", "shipped"]
    truth, model = rows
    # the truth volume scored against itself: Q is exactly 1, every detection is a particle
    assert float(truth["q_g075"]) == pytest.approx(1.0, abs=1e-9)
    assert float(truth["precision_1vox"]) > 0.99
    # isolated Gaussians of sigma 0.75 voxel are localised far inside a voxel
    assert float(truth["axial_rms_vox"]) < 0.3 and float(truth["lateral_rms_vox"]) < 0.3
    assert 0.3 < float(model["q_g075"]) < 1.0
    assert int(model["seen"]) == 300_000  # 30 epochs x 10,000 (models/small's card)
    by_c = list(csv.DictReader(open(out / "curve_by_c.csv")))
    assert {r["run"] for r in by_c} == {"truth", "shipped"}
    assert sum(int(r["fields"]) for r in by_c if r["run"] == "truth") == 10
    assert (out / "curve.png").stat().st_size > 1000
