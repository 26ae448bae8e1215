"""Command line: ``python -m lftrain {decode,calibrate,split,fit,reconstruct,evaluate,export} ...``.

One module per subcommand (:mod:`lftrain.cli.decode`, ``calibrate``, ``split``, ``fit``,
``reconstruct``, ``evaluate``, ``export``), each an ``add_parser(sub)`` and a ``run(args)``. Subcommands are
thin: parse, call the library, report. Bad input (a config, a file, an argument) exits with
status 2 and a message naming the file and the field; nothing is written then. The environment
failing (disk full, permission denied, a read-only folder) exits with status 1 and a message
naming the file; Ctrl-C 130, SIGTERM 143 (:mod:`lfsim.common.errors`, docs/reliability.md). Every file
is written through :func:`lfsim.common.io.output_file` (atomic, never onto its own input).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lfsim.camera.config import ConfigError
from lfsim.cli import common as shared
from lftrain.cli import calibrate, decode, evaluate, export, fit, piv, reconstruct, split
from lftrain.cli.common import EXIT_BAD_INPUT, BadInput
from lftrain.common.errors import CheckpointError
from lftrain.data.calibrate import CalibrationError
from lftrain.data.shards import InputError

__all__ = ["main", "build_parser", "BadInput", "EXIT_BAD_INPUT"]

SUBCOMMANDS = (decode, calibrate, split, fit, reconstruct, evaluate, export, piv)


def build_parser() -> argparse.ArgumentParser:
    return shared.build_parser(
        "python -m lftrain",
        "Decode raw light-field images, calibrate sub-image centres, prepare "
        "datasets, train the LF-DNN, reconstruct particle volumes, evaluate them against "
        "MART / PR-MART and export a trained model with its model card (docs/decode.md, "
        "docs/model.md, docs/mart.md).",
        SUBCOMMANDS,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the subcommand under the one policy of both CLIs
    (:func:`lfsim.cli.common.run_main`): bad input exits 2, the environment failing (disk full,
    permission denied) 1 naming the file, Ctrl-C 130, SIGTERM 143; no tracebacks."""
    return shared.run_main(build_parser(), "lftrain", argv, _bad_input)


def _bad_input() -> tuple[type[BaseException], ...]:
    """The errors that are bad input (exit status 2), besides lfsim's (none of them imports
    torch: a command that needs none, such as ``lftrain piv --a --b``, starts without it)."""
    return (
        ConfigError,
        InputError,
        CalibrationError,
        CheckpointError,
        *shared.SHARD_ERRORS,
        BadInput,
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
