"""``lftrain evaluate --flows``: end-to-end velocimetry against a known flow (docs/piv.md, issue 12
item 4).

pairs -> :func:`lftrain.piv.flows_protocol.run_flows_protocol` (what is reconstructed and
scored: rows; the protocol and its columns in that module's docstring) ->
:mod:`lftrain.piv.flows_report` (pairs.csv, summary.csv, mean_fields.h5, report.json, report.md)
and :func:`lftrain.piv.flows_figures.save_figures` (mean-NN.png, profile-NN.png, errors_c.png,
errors_noise.png).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from lftrain.common.outputs import report_lock, staged_folder
from lftrain.piv.flows_figures import save_figures
from lftrain.piv.flows_protocol import (
    FlowEvalSettings,
    list_pairs,
    pair_errors,
    run_flows_protocol,
    streamwise,
    true_displacement_vox,
)
from lftrain.piv.flows_report import (
    PAIR_COLUMNS,
    SUMMARY_COLUMNS,
    build_report,
    write_reports,
    write_tables,
)

__all__ = [
    "FlowEvalSettings",
    "list_pairs",
    "true_displacement_vox",
    "streamwise",
    "pair_errors",
    "evaluate_flows",
    "PAIR_COLUMNS",
    "SUMMARY_COLUMNS",
]


def evaluate_flows(
    inputs: list[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    s: FlowEvalSettings,
    *,
    log=print,
) -> dict:
    """Evaluate every pair of ``inputs`` (pair shards or folders) by every method of ``s`` and
    write the report folder ``out`` (whole or not at all: :func:`lftrain.common.outputs.staged_folder`):
    ``report.json``, ``report.md``, ``pairs.csv``, ``summary.csv``, ``mean_fields.h5``,
    ``mean-NN.png`` (slices of every group's mean field, per method beside the truth),
    ``profile-NN.png`` (cylinder groups: the streamwise component across the wake, Fig. 16) and
    ``errors_c.png`` / ``errors_noise.png``. Returns the report dict.

    Everything that can be refused is refused before the first reconstruction (BadInput naming
    the option or the file: inputs, the window against the volume, the run's camera); so is a
    second evaluation into the same ``out`` (:func:`lftrain.common.outputs.report_lock`)."""
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    with report_lock(Path(out), "lftrain evaluate --flows"):
        res = run_flows_protocol(inputs, s, log=log)
        report = build_report(s, res, t_start, load0)
        with staged_folder(Path(out)) as stage:
            write_tables(stage, res)
            report["figures"] = save_figures(stage, report, res)
            write_reports(stage, report)
    return report
