"""Command line: ``python -m lfsim {config,psf,render,inspect,white} ...``.

One module per subcommand (``lfsim/cli/<command>.py``: ``add_parser`` and ``run``), each thin:
parse, call the library, report. :func:`lfsim.common.errors.run_command` runs it and maps what goes
wrong to the exit status (docs/reliability.md): 2 for bad input (config, arguments), with a
message naming the field or file (``FILE: field: message``) or the option, nothing written; 1 when
the environment fails (disk full, permission), naming the file; 130 / 143 on SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from lfsim.cli import common, config, inspect, psf, render, white
from lfsim.common.errors import EXIT_BAD_INPUT

__all__ = ["main", "build_parser", "EXIT_BAD_INPUT"]

#: the subcommands, in the order ``--help`` lists them
COMMANDS = (config, psf, render, inspect, white)


def build_parser() -> argparse.ArgumentParser:
    return common.build_parser(
        "python -m lfsim",
        "Simulate a plenoptic 1.0 (unfocused light-field) camera imaging tracer particles.",
        COMMANDS,
        epilog="Exit status: 0 done; 1 the environment failed (disk full, permission, read-only "
        "folder: the message names the file); 2 refused before writing anything (a bad option, "
        "config or input: the message names it); 130 / 143 stopped by Ctrl-C / SIGTERM, "
        "finished work kept whole (docs/reliability.md).",
    )


def main(argv: Sequence[str] | None = None) -> int:
    return common.run_main(build_parser(), "lfsim", argv)
