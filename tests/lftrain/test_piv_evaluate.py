"""``lftrain evaluate --flows``: the end-to-end velocimetry report (lftrain.piv.evaluate).

The accuracy case uses the small camera (25 x 25 x 71 voxels) through the truth volumes: the
tiny camera's 5 voxels across take only 4-voxel windows and one vector across, and the truth
method needs no reconstruction, so the small camera costs about as little. Its particles move
exactly (1, -0.5, 2) voxels (a uniform flow of (50, -25, 100) mm/s over 2 ms at 0.1 mm voxels).
At 1 ppm an 8 x 8 x 16 window holds ~14 particles; docs/piv.md measured the truth-volume RMS
at 0.03-0.04 voxel per component on such pairs, the issue's end-to-end target is 0.1 voxel:
the test holds the target. A sign or axis error, a truth taken at the wrong place or in mm
instead of voxels is off by a voxel or more.
"""

from __future__ import annotations

import csv
import json
import re

import h5py
import numpy as np
import pytest

from lftrain.cli import main
from lftrain.piv.core import FLAG_NO_PEAK, FLAG_OUTLIER
from lftrain.piv.field import read_field
from tests.helpers import run_cli

SHIFT_VOX = (1.0, -0.5, 2.0)  # (50, -25, 100) mm/s x 2 ms / 0.1 mm
FLOW = "uniform:u_mm_s=50,v_mm_s=-25,w_mm_s=100"


def _render(out, config: str, count: int, *extra: str) -> None:
    from lfsim.cli import main as lfsim_main

    argv = ["render", "--config", config, "--count", str(count), "--renderer", "analytic",
            "--quiet", "--out", str(out), *extra]  # fmt: skip
    assert run_cli(lfsim_main, argv) == 0


@pytest.fixture(scope="module")
def small_pairs(tmp_path_factory):
    out = tmp_path_factory.mktemp("small-pairs")
    _render(out, "small", 2, "--flow", FLOW, "--dt", "0.002", "--concentration", "1.0")
    return out


@pytest.fixture(scope="module")
def tiny_pairs(tmp_path_factory):
    """One tiny-camera pair at 4 ppm: 100 particles, ~14 per 4 x 4 x 16 window (at 1 ppm only
    3.6, too few for a correlation peak: a bias of 0.76 voxel in w was measured there)."""
    out = tmp_path_factory.mktemp("tiny-pairs")
    _render(out, "tiny", 1, "--flow", FLOW, "--dt", "0.002", "--concentration", "4.0")
    return out


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_truth_method_end_to_end_report(small_pairs, tmp_path):
    rep = tmp_path / "report"
    argv = ["evaluate", "--flows", str(small_pairs), "--out", str(rep), "--methods", "truth",
            "--window", "8,8,16"]  # fmt: skip
    assert run_cli(main, argv) == 0
    names = {p.name for p in rep.iterdir()}
    assert {"report.json", "report.md", "pairs.csv", "summary.csv", "mean_fields.h5",
            "mean-00.png"} <= names  # fmt: skip
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no stage left
    rows = _rows(rep / "pairs.csv")
    assert [(r["pair_id"], r["method"]) for r in rows] == [("0", "truth"), ("1", "truth")]
    for r in rows:
        assert int(r["vectors"]) == 5 * 5 * 7 and r["streamwise"] == "w"
        for c in "uvw":
            assert float(r[f"rms_{c}_vox"]) <= 0.1, (c, r)
    # the analytic truth at the vectors is the uniform displacement (advected to 1e-4 voxel)
    with h5py.File(rep / "mean_fields.h5") as f:
        truth = f["group-00/analytic_vox"][()]
        for k in range(3):
            np.testing.assert_allclose(truth[k], SHIFT_VOX[k], atol=1e-3)
        assert f["group-00/truth_vox"].shape == (3, 7, 5, 5)


def test_csv_matches_an_independent_computation(small_pairs, tmp_path):
    """pairs.csv against lftrain piv of the same pair and errors computed here from FIELD.h5
    and the known displacement; summary.csv pools the two pairs (equal vector counts: the
    pooled RMS is the root of the mean square of the pairs')."""
    rep = tmp_path / "report"
    argv = ["evaluate", "--flows", str(small_pairs), "--out", str(rep), "--methods", "truth"]
    assert run_cli(main, argv) == 0
    rows = {r["pair_id"]: r for r in _rows(rep / "pairs.csv")}
    for pid in ("0", "1"):
        field = tmp_path / f"field-{pid}.h5"
        argv = ["piv", "--input", str(small_pairs), "--pair", pid, "--method", "truth",
                "--window", "8,8,16", "--out", str(field)]  # fmt: skip
        assert run_cli(main, argv) == 0
        f = read_field(field)
        r = rows[pid]
        for k, c in enumerate("uvw"):
            e = f[f"{c}_vox"].astype(np.float64) - SHIFT_VOX[k]
            assert float(r[f"bias_{c}_vox"]) == pytest.approx(e.mean(), abs=2e-5)
            assert float(r[f"rms_{c}_vox"]) == pytest.approx(np.sqrt((e**2).mean()), abs=2e-5)
        flagged = np.count_nonzero(f["flags"] & (FLAG_OUTLIER | FLAG_NO_PEAK))
        assert float(r["flagged_pct"]) == pytest.approx(100 * flagged / f["flags"].size, abs=1e-3)
        e_w = np.abs(f["w_vox"].astype(np.float64) - SHIFT_VOX[2])
        assert float(r["eps_pct"]) == pytest.approx(100 * e_w.mean() / SHIFT_VOX[2], abs=1e-3)
    (s,) = [r for r in _rows(rep / "summary.csv") if r["kind"] == "C"]
    assert s["pairs"] == "2" and s["vectors"] == str(2 * 175)
    for c in "uvw":
        pooled = np.sqrt(np.mean([float(rows[p][f"rms_{c}_vox"]) ** 2 for p in ("0", "1")]))
        assert float(s[f"rms_{c}_vox"]) == pytest.approx(pooled, rel=1e-4)


def _schema1(tmp_path):
    out = tmp_path / "frames"
    _render(out, "tiny", 1)
    return out


def _zero_dt(tiny_pairs, tmp_path):
    import shutil

    out = tmp_path / "dt0"
    out.mkdir()
    (shard,) = sorted(tiny_pairs.glob("shard-*.h5"))
    shutil.copy(shard, out / shard.name)
    with h5py.File(out / shard.name, "r+") as f:
        f.attrs["dt_s"] = 0.0
    return out


@pytest.mark.parametrize(
    "case, expect",
    [
        ("method", r"--methods: .*foo"),
        ("schema1", r"--flows .*single frames"),
        ("dt", r"dt_s"),
        ("window", r"--window 8,8,16 is larger than the volume .* along x: 8 > 5"),
        ("no-run", r"--methods lf-dnn needs --run"),
        ("overlap", r"--overlap: must be in \[0, 1\)"),
    ],
)
def test_bad_input_exits_2_naming_it_and_writes_nothing(case, expect, tiny_pairs, tmp_path, capsys):
    rep = tmp_path / "report"
    flows, extra = str(tiny_pairs), ["--window", "4,4,16", "--methods", "truth"]
    if case == "method":
        extra = ["--window", "4,4,16", "--methods", "truth,foo"]
    elif case == "schema1":
        flows = str(_schema1(tmp_path))
    elif case == "dt":
        flows = str(_zero_dt(tiny_pairs, tmp_path))
    elif case == "window":
        extra = ["--methods", "truth", "--window", "8,8,16"]
    elif case == "no-run":
        extra = ["--window", "4,4,16", "--methods", "truth,lf-dnn"]
    elif case == "overlap":
        extra += ["--overlap", "1"]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run_cli(main, ["evaluate", "--flows", flows, "--out", str(rep), *extra]) == 2
    err = capsys.readouterr().err
    assert re.search(expect, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no report, no stage


def test_tiny_camera_pair_runs_with_4_voxel_windows(tiny_pairs, tmp_path):
    """The tiny camera (5 x 5 x 71 voxels) takes 4,4,16 windows: one vector across, 7 deep.
    With ~14 particles per window every component's bias is within half a voxel (measured:
    0.02, 0.04, 0.10); a sign error is 1 voxel or more off in each."""
    rep = tmp_path / "report"
    argv = ["evaluate", "--flows", str(tiny_pairs), "--out", str(rep), "--methods", "truth",
            "--window", "4,4,16"]  # fmt: skip
    assert run_cli(main, argv) == 0
    (r,) = _rows(rep / "pairs.csv")
    assert int(r["vectors"]) == 7
    for c in "uvw":
        assert abs(float(r[f"bias_{c}_vox"])) < 0.5, c


def test_evaluate_needs_run_and_data_or_flows(tiny_pairs, tmp_path, capsys):
    rep = tmp_path / "report"
    assert run_cli(main, ["evaluate", "--out", str(rep)]) == 2
    assert "give --run RUN and --data DIR (or --flows PAIRS" in capsys.readouterr().err
    argv = ["evaluate", "--flows", str(tiny_pairs), "--data", str(tiny_pairs), "--out", str(rep)]
    assert run_cli(main, argv) == 2
    assert "--data and --flows" in capsys.readouterr().err
    assert not rep.exists()


def test_truth_at_a_vector_is_the_centred_chord_of_a_rotation():
    """Solid-body rotation about z by Omega dt = 1 rad: the centred displacement of the path
    through x = (r, 0, z) is R(+1/2) x - R(-1/2) x = (0, 2 r sin(1/2), 0), 4 % shorter than
    the Eulerian u(x) dt = (0, r, 0) (and pointing the same way: no radial part)."""
    from lfsim.fields.flows import parse_flow
    from lftrain.piv.flows_protocol import true_displacement_vox

    flow = parse_flow("rotation:omega_rad_s=100,axis=z")
    dt, voxel = 0.01, 0.1
    r = np.array([0.5, 1.0, 2.0])
    pts = np.stack([r, np.zeros(3), np.array([0.0, 1.0, -3.0])], axis=1)
    d = true_displacement_vox(flow, pts, dt, voxel)
    np.testing.assert_allclose(d[:, 0], 0.0, atol=1e-3)
    np.testing.assert_allclose(d[:, 1], 2 * r * np.sin(0.5) / voxel, atol=1e-3)
    np.testing.assert_allclose(d[:, 2], 0.0, atol=1e-9)


def test_report_has_coverage_particles_per_window_and_the_density_warning(
    small_pairs, tmp_path, capsys
):
    """4 x 4 x 8 windows at 1 ppm on the small camera: 625 particles in 44,375 voxels, 1.8 per
    window by the particle table: a warning on stderr and in the report; the uncertainty
    columns are filled."""
    rep = tmp_path / "report"
    argv = ["evaluate", "--flows", str(small_pairs), "--out", str(rep), "--methods", "truth",
            "--window", "4,4,8"]  # fmt: skip
    assert run_cli(main, argv) == 0
    err = capsys.readouterr().err
    warn = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warn) == 1 and "particles per 4x4x8-voxel window" in warn[0], err
    assert "--window" in warn[0]
    report = json.loads((rep / "report.json").read_text())
    assert report["warnings"] == warn
    (s,) = [r for r in report["summary"] if r["kind"] == "C"]
    assert s["particles_per_window_true"] == pytest.approx(625 * 128 / 44375, rel=0.25)
    assert 0 < s["particles_per_window"] and s["sigma_vectors"] > 0
    for c in "uvw":
        assert 0 <= s[f"cover_{c}_pct"] <= 100 and s[f"sigma_rms_{c}_vox"] > 0
    md = (rep / "report.md").read_text()
    assert "## Uncertainty and seeding" in md and "## Warnings" in md
    rows = _rows(rep / "pairs.csv")
    assert all(float(r["particles_per_window_true"]) > 0 for r in rows)
