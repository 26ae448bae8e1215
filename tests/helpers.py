"""Helpers shared by the tests (kept out of conftest so that they are imported by name:
``from tests.helpers import CONFIGS, run_cli``)."""

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
"""The repository root."""
CONFIGS = ROOT / "configs"
"""The shipped camera configs (``paper.toml``, ``tiny.toml``, ...)."""
DATA = ROOT / "tests" / "data"
"""Checked-in test data (the golden shard)."""


def chi2_score(mc, exact, rays_per_unit_flux):
    """Standardised chi-square of a Monte Carlo image against its expectation.

    A pixel receiving expected flux f gets ~Poisson(f * rays_per_unit_flux) rays (binomial,
    slightly less variance), so X = sum (mc - f)^2 / (f / rays) over lit pixels is ~chi^2 with
    k degrees of freedom. Returns ((X - k) / sqrt(2 k), ~N(0, 1) (binomial variance is smaller,
    which only lowers the score), and the flux the MC put where the expectation is dark).
    """
    lit = exact > 0
    var = exact[lit] / rays_per_unit_flux
    x = float((((mc[lit] - exact[lit]) ** 2) / var).sum())
    k = int(lit.sum())
    return (x - k) / np.sqrt(2 * k), float(mc[~lit].sum())


def run_cli(main, argv):
    """``main(argv)``'s exit status, whether argparse exits or main returns."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def restore_sigint() -> None:
    """``preexec_fn`` of the signal tests' subprocesses: SIGINT back to its default. A test run
    started as a background job (``cmd &`` in a script, CI runners) inherits SIGINT ignored, and
    the commands rightly leave an ignored SIGINT alone (lfsim.common.errors.signal_policy); the tests
    play the user at a terminal, where it is not ignored."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
