"""``lftrain evaluate``: LF-DNN against MART and PR-MART on a run's test split (paper §3.5,
Fig. 10-11, Table 3).

run + data -> :func:`lftrain.evaluate.protocol.run_protocol` (what is reconstructed and scored:
rows) -> :func:`lftrain.evaluate.report.build_report` (report.json, report.md) and
:func:`lftrain.evaluate.figures.save_figures` (fig11.png, slices.png, quality_time.png).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from lftrain.common.outputs import report_lock, staged_folder
from lftrain.evaluate.figures import save_figures
from lftrain.evaluate.protocol import METHODS, METRICS, EvalSettings, run_protocol
from lftrain.evaluate.report import build_report, write_reports
from lftrain.methods.registry import LABELS

__all__ = ["evaluate", "EvalSettings", "METHODS", "LABELS", "METRICS"]


def evaluate(
    run: str | Path,
    data: str | Path,
    out: str | Path,
    settings: EvalSettings | None = None,
    *,
    log: Callable[[str], None] = print,
) -> dict:
    """Evaluate a trained run on a data folder; writes ``out/report.json``, ``report.md`` and
    figures, and returns the report (a dict). One evaluation at a time writes ``out``
    (:func:`lftrain.common.outputs.report_lock`)."""
    s = settings or EvalSettings()
    out = Path(out)
    t_start = time.perf_counter()
    with report_lock(out, "lftrain evaluate"):
        res = run_protocol(run, data, s, log=log)
        report = build_report(
            s, res.cfg, res.weights, res.operator, run, data, res.rows, res.cross, res.curve,
            time.perf_counter() - t_start, res.matches, res.grid, res.record,
        )  # fmt: skip
        with staged_folder(out) as stage:
            write_reports(stage, report)
            save_figures(stage, report, res.example, res.grid)
    log(f"wrote {out / 'report.json'}, {out / 'report.md'} and figures")
    return report
