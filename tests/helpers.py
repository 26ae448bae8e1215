"""Helpers shared by the tests (kept out of conftest so that they are imported by name:
``from tests.helpers import CONFIGS, run_cli``)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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


def particle_table(rng, n, half_side, diameter, *, half_depth=3.55, flux=(0.5, 2.0)):
    """(n, 5) particles (x, y, z, diameter, flux), drawn from ``rng`` in that order: x and y
    uniform in +-``half_side`` mm, z in +-``half_depth`` mm, flux uniform in ``flux``."""
    return np.column_stack(
        [
            rng.uniform(-half_side, half_side, (n, 2)),
            rng.uniform(-half_depth, half_depth, n),
            np.full(n, diameter),
            rng.uniform(*flux, n),
        ]
    )


def check_independent_psf(scene, cam, x, y, z, diameter, rays=1 << 18):
    """Mitsuba's image of one particle with ``rays`` independent rays against the exact PSF
    (:func:`lfsim.renderers.analytic.render_psf`) on its comparison window: a chi-square score
    under 5 (:func:`chi2_score`) and all the light in the window. Returns (Mitsuba's result, the
    exact crop, the particle table, the window (r0, c0, h, w)) for further checks."""
    # heavy: Mitsuba
    from lfsim.renderers.analytic import render_psf
    from lfsim.renderers.render import render_mitsuba
    from lfsim.tools.psf import comparison_window

    psf = render_psf(cam, x, y, z, diameter)
    r0, c0, h, w = comparison_window(psf, cam)
    ref = psf.full(cam)[r0 : r0 + h, c0 : c0 + w]
    table = np.array([[x, y, z, diameter, 1.0]])
    ind = render_mitsuba(scene, table, rays, seed=1, sampling="independent", crop=(r0, c0, h, w))
    # independent rays: a chi-square test against the exact PSF within binomial noise
    assert chi2_score(ind.image, ref, rays)[0] < 5
    assert ind.image.sum() == pytest.approx(ref.sum(), abs=1e-12)  # all light in the window
    return ind, ref, table, (r0, c0, h, w)


def config_argv(command, config, *args) -> list[str]:
    """``COMMAND --config configs/CONFIG.toml ARGS...`` as a CLI's argv (every value a string)."""
    return [command, "--config", str(CONFIGS / f"{config}.toml"), *(str(a) for a in args)]


def python_m(*args, check=False, timeout=None) -> subprocess.CompletedProcess:
    """``python -m ARGS`` run from the repository root, its stdout and stderr captured as text."""
    return subprocess.run(
        [sys.executable, "-m", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=check,
        timeout=timeout,
    )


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
