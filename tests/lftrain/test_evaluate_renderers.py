"""``lftrain evaluate`` on shards of either renderer: the other renderer's images come from the
camera config stored in the shards, in memory (issue 14: analytic shards used to end in a
traceback and leave a stray ``DATA:config_toml.scene.xml`` beside the data)."""

import json

from lfsim.cli import main as lfsim_main
from lftrain.cli import main
from tests.helpers import ROOT


def test_evaluate_on_analytic_shards_renders_mitsuba_from_the_stored_config(tmp_path):
    data = tmp_path / "data"
    assert lfsim_main(["render", "--config", str(ROOT / "configs" / "tiny.toml"), "--count", "12",
                       "--samples-per-shard", "12", "--renderer", "analytic", "--out", str(data),
                       "--quiet"]) == 0  # fmt: skip
    run = tmp_path / "run"
    assert main(["fit", "--config", str(ROOT / "configs" / "fit-tiny.toml"), "--data", str(data),
                 "--out", str(run), "--epochs", "1", "--quiet"]) == 0  # fmt: skip
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    out = tmp_path / "report"
    rc = main(["evaluate", "--run", str(run), "--data", str(data), "--out", str(out),
               "--per-c", "1", "--noise", "", "--methods", "lfdnn", "--iterations", "1",
               "--curve-iterations", "1"])  # fmt: skip
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert {r["renderer"] for r in rep["cross_renderer"]} == {"analytic", "mitsuba"}
    mi = [r for r in rep["cross_renderer"] if r["renderer"] == "mitsuba"][0]
    # Mitsuba's images of the same particles differ from the exact ones by Monte Carlo noise only
    assert 0 < mi["image_l1_vs_stored"] < 0.5
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if out not in p.parents)
    assert [p for p in after if p != out.relative_to(tmp_path)] == before  # nothing else written
    assert not list(ROOT.rglob("*.scene.xml"))
