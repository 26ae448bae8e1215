"""Command line: ``python -m lftrain {decode,calibrate,split,fit,reconstruct,evaluate,export} ...``.

One module per subcommand (:mod:`lftrain.cli.decode`, ``calibrate``, ``split``, ``fit``,
``reconstruct``, ``evaluate``, ``export``), each an ``add_parser(sub)`` and a ``run(args)``. Subcommands are
thin: parse, call the library, report. Bad input (a config, a file, an argument) exits with
status 2 and a message naming the file and the field; nothing is written then.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lftrain.cli import calibrate, decode, evaluate, export, fit, reconstruct, split
from lftrain.cli.common import EXIT_BAD_INPUT, BadInput

__all__ = ["main", "build_parser", "BadInput", "EXIT_BAD_INPUT"]

SUBCOMMANDS = (decode, calibrate, split, fit, reconstruct, evaluate, export)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lftrain",
        description="Decode raw light-field images, calibrate sub-image centres, prepare "
        "datasets, train the LF-DNN, reconstruct particle volumes, evaluate them against "
        "MART / PR-MART and export a trained model with its model card (docs/decode.md, "
        "docs/model.md, docs/mart.md).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from lfsim.config import ConfigError
    from lfsim.shards import CorruptShardError, MissingFilterError
    from lftrain.calibrate import CalibrationError
    from lftrain.checkpoint import CheckpointError
    from lftrain.shards import InputError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (
        ConfigError,
        InputError,
        CalibrationError,
        CheckpointError,
        CorruptShardError,
        MissingFilterError,
    ) as exc:
        print(f"lftrain {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BadInput as exc:
        print(f"lftrain {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
