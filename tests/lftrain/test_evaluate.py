"""``python -m lftrain evaluate`` end to end: a tiny run against MART and PR-MART."""

import json

import pytest

from lftrain.cli import main
from tests.helpers import ROOT


@pytest.fixture(scope="module")
def tiny_run(tiny_shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "run"
    rc = main(["fit", "--config", str(ROOT / "configs" / "fit-tiny.toml"), "--data",
               str(tiny_shards), "--out", str(run), "--epochs", "1", "--quiet"])  # fmt: skip
    assert rc == 0
    return run


def test_evaluate_writes_report_tables_and_figures(tiny_run, tiny_shards, tmp_path):
    out = tmp_path / "report"
    rc = main(["evaluate", "--run", str(tiny_run), "--data", str(tiny_shards), "--out", str(out),
               "--per-c", "1", "--noise", "0.01,0.2", "--noise-samples", "1",
               "--curve-iterations", "3", "--iterations", "2",
               "--weights", str(tmp_path / "w.npz")])  # fmt: skip
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    methods = {r["method"] for r in rep["results"]}
    assert methods == {"lf-dnn", "mart", "pr-mart"}
    kinds = {(r["condition"], r["value"]) for r in rep["results"]}
    assert ("mu", 0.01) in kinds and ("mu", 0.2) in kinds and any(k == "C" for k, _ in kinds)
    for r in rep["results"]:
        assert 0 <= r["q"] <= 1 and r["residual"] >= 0 and r["seconds"] > 0
        assert r["samples"] >= 1
    assert {r["renderer"] for r in rep["cross_renderer"]} == {"mitsuba", "analytic"}
    other = [r for r in rep["cross_renderer"] if r["renderer"] == "analytic"][0]
    # the tiny shards use 1024 rays: the exact images differ by a few % L1, the volumes less
    assert 0 < other["image_l1_vs_stored"] < 0.5 and 0.9 < other["volume_q_vs_stored"] <= 1
    assert [p["iterations"] for p in rep["quality_vs_time"]["mart"]] == [1, 2, 3]
    secs = [p["seconds"] for p in rep["quality_vs_time"]["mart"]]
    assert secs == sorted(secs)
    t = rep["timing"]
    assert t["weight_matrix_s"] > 0 and t["training_s"] > 0
    assert t["total_100_pairs_s"]["mart"] > 200 * t["seconds_per_image"]["mart"]
    md = (out / "report.md").read_text()
    assert "Table 3" in md and "PR-MART" in md and "| 0.2 |" in md
    for name in ("fig11.png", "slices.png", "quality_time.png", "positions_depth.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert (tmp_path / "w.npz").exists()
    # one fixed set of truths for every method; the headline Q is the Gaussian 0.75's
    assert [t["key"] for t in rep["truths"]] == ["q_g075", "q_trilinear", "q_g050", "q_g100"]
    assert rep["run_target"] == "trilinear"
    for r in rep["samples"]:
        assert r["q"] == r["q_g075"]
        assert all(0 <= r[k] <= 1 for k in ("q_trilinear", "q_g050", "q_g100"))
        assert 0 <= r["recall_1vox"] <= r["recall_2vox"] <= 1
    # positions: pooled per method and localiser, and against depth
    pos = rep["positions"]
    assert {(e["method"], e["localizer"]) for e in pos["noise_free"]} == {
        (m, loc) for m in ("lf-dnn", "mart", "pr-mart") for loc in ("gauss3", "centroid")
    }
    e = pos["noise_free"][0]
    assert e["true"] == sum(
        r["true"] for r in rep["samples"] if r["condition"] == "C" and r["method"] == e["method"]
    )
    assert e["recall"]["1"] <= e["recall"]["2"] and e["radius_vox"] == 2.0
    assert len(pos["by_depth"]["lf-dnn"]) == 10
    assert "Particle positions" in md and "Gaussian sigma 0.75" in md
    # the saved matrix is reused
    rc = main(["evaluate", "--run", str(tiny_run), "--data", str(tiny_shards), "--out", str(out),
               "--per-c", "1", "--noise", "", "--no-cross-renderer", "--methods", "mart",
               "--curve-iterations", "1", "--weights", str(tmp_path / "w.npz")])  # fmt: skip
    assert rc == 0
    rep2 = json.loads((out / "report.json").read_text())
    assert {r["method"] for r in rep2["results"]} == {"mart"}
    assert rep2["weights"]["loaded_from"] == str(tmp_path / "w.npz")
    assert rep2["weights"]["build_seconds"] == rep["weights"]["build_seconds"] > 0
    # MART on a supersampled grid; a saved matrix of another grid is refused, naming the file
    args = ["evaluate", "--run", str(tiny_run), "--data", str(tiny_shards), "--out", str(out),
            "--per-c", "1", "--noise", "", "--no-cross-renderer", "--methods", "mart,pr-mart",
            "--curve-iterations", "1", "--supersample", "2"]  # fmt: skip
    assert main([*args, "--weights", str(tmp_path / "w.npz")]) == 2
    assert main(args) == 0
    rep3 = json.loads((out / "report.json").read_text())
    assert rep3["weights"]["supersample"] == 2 and rep3["weights"]["voxels"] == 8 * 71 * 25
    assert all(0 <= r["q"] <= 1 for r in rep3["results"])


def test_evaluate_refuses_another_target_model_naming_both(tiny_run, tiny_shards, tmp_path, capsys):
    rc = main(["evaluate", "--run", str(tiny_run), "--data", str(tiny_shards),
               "--out", str(tmp_path / "r"), "--expect-target", "gaussian-0.75"])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "'trilinear'" in err and "'gaussian-0.75'" in err
    assert not (tmp_path / "r").exists()


def test_evaluate_refuses_shards_of_another_camera_naming_both(tiny_run, tmp_path, capsys):
    from lfsim.cli import main as lfsim_main

    data = tmp_path / "small"
    assert lfsim_main(["render", "--config", "small", "--count", "1", "--renderer", "analytic",
                       "--out", str(data), "--quiet"]) == 0  # fmt: skip
    rc = main(["evaluate", "--run", str(tiny_run), "--data", str(data), "--split", "train",
               "--out", str(tmp_path / "r")])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "'tiny'" in err and "'small'" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "extra, message",
    [(["--methods", "sart"], "methods"), (["--relax", "5"], "relax"),
     (["--noise", "0.5,abc"], "--noise 0.5,abc: not a comma-separated list of numbers"), (["--device", "gpu7"], "--device"),
     (["--radii", "2,0"], "radii"), (["--radii", "-1"], "radii")],
)  # fmt: skip
def test_evaluate_rejects_bad_options(tiny_run, tiny_shards, tmp_path, capsys, extra, message):
    rc = main(["evaluate", "--run", str(tiny_run), "--data", str(tiny_shards),
               "--out", str(tmp_path / "r"), *extra])  # fmt: skip
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r" / "report.json").exists()


def test_evaluate_names_a_missing_run(tiny_shards, tmp_path, capsys):
    rc = main(["evaluate", "--run", str(tmp_path / "none"), "--data", str(tiny_shards),
               "--out", str(tmp_path / "r")])  # fmt: skip
    assert rc == 2
    assert "none" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing half-written
