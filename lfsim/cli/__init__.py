"""Command line: ``python -m lfsim {config,psf,render,inspect,white} ...``.

One module per subcommand (``lfsim/cli/<command>.py``: ``add_parser`` and ``run``), each thin:
parse, call the library, report. Exit status 2 for bad input (config, arguments), with a message
naming the field or file (``FILE: field: message``) or the option; nothing is written then.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lfsim.cli import config, inspect, psf, render, white
from lfsim.cli.common import EXIT_BAD_INPUT, BadInput
from lfsim.settings import ConfigError

__all__ = ["main", "build_parser", "EXIT_BAD_INPUT"]

#: the subcommands, in the order ``--help`` lists them
COMMANDS = (config, psf, render, inspect, white)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lfsim",
        description="Simulate a plenoptic 1.0 (unfocused light-field) camera imaging tracer particles.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"lfsim: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BadInput as exc:
        print(f"lfsim {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
