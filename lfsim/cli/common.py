"""What the subcommands of both command lines share (``python -m lfsim`` and, importing it from
here, ``python -m lftrain``): the parser and the dispatcher with the exit-status policy
(:func:`build_parser`, :func:`run_main`), config loading, the --config option, the switches that
skip a pre-flight check, the memory check, the --out/--png pair of outputs, and the settings
field -> option map of error messages (and, re-exported from :mod:`lfsim.common.errors`, the
bad-input error and its exit status)."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

from lfsim.camera.config import Config
from lfsim.camera.load import load_config, printed_warnings
from lfsim.common import sysinfo
from lfsim.common.errors import (  # re-exported: their home is lfsim.common.errors
    EXIT_BAD_INPUT,
    BadInput,
    run_command,
)
from lfsim.common.io import check_output
from lfsim.common.resources import config_path
from lfsim.data.shards import CorruptShardError, MissingFilterError

__all__ = [
    "EXIT_BAD_INPUT",
    "BadInput",
    "SHARD_ERRORS",
    "build_parser",
    "run_main",
    "read_config",
    "DEFAULT_CONFIG",
    "add_config_option",
    "add_skip_check_options",
    "check_memory",
    "check_out_and_png",
    "option_names",
]

#: the config ``render`` uses without --config (the shipped paper camera)
DEFAULT_CONFIG = "paper"

#: a shard that cannot be read: bad input (exit status 2) in both command lines
SHARD_ERRORS = (CorruptShardError, MissingFilterError)


def build_parser(
    prog: str, description: str, commands: Sequence, epilog: str | None = None
) -> argparse.ArgumentParser:
    """The parser of a command line: one subcommand per module of ``commands`` (each an
    ``add_parser(sub)`` that sets ``func``), in the order ``--help`` lists them."""
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in commands:
        command.add_parser(sub)
    return parser


def run_main(
    parser: argparse.ArgumentParser,
    name: str,
    argv: Sequence[str] | None,
    bad_input: tuple[type[BaseException], ...] | Callable[[], tuple] = SHARD_ERRORS,
) -> int:
    """Parse ``argv`` and run the subcommand under the one policy of both command lines
    (:func:`lfsim.common.errors.run_command`, messages as ``NAME COMMAND: ...``): bad input
    (the classes in ``bad_input`` too) exits 2, the environment failing 1 naming the file,
    Ctrl-C 130, SIGTERM 143; no tracebacks. ``bad_input`` may be a function that returns the
    classes, called once the arguments are parsed (so --help imports nothing it needs)."""
    args = parser.parse_args(argv)
    if callable(bad_input):
        bad_input = bad_input()
    return run_command(f"{name} {args.command}", args.func, args, bad_input=bad_input)


def read_config(path: str | Path, prog: str = "lfsim") -> Config:
    """Load a config (a file, or the short name of a shipped one: ``tiny``), printing its warnings
    (f-number mismatch) to stderr as ``PROG: warning: ...``."""
    with printed_warnings(prog):
        return load_config(config_path(path))


def add_config_option(p) -> None:
    """--config FILE, required: the camera config of the command."""
    p.add_argument("--config", required=True, metavar="FILE", help="TOML config (see configs/)")


def add_skip_check_options(p, *, space: str | None = None, memory: str | None = None) -> None:
    """--no-space-check and --no-memory-check: the switches that let a command run although its
    pre-flight check (free disk space, available memory) refuses it; ``space`` and ``memory``
    are their help texts, None for a check the command does not make."""
    for check, text in (("space", space), ("memory", memory)):
        if text is not None:
            p.add_argument(f"--no-{check}-check", action="store_true", help=text)


def check_memory(need: float, what: str) -> None:
    """BadInput ``WHAT needs about N of memory, M are available`` when ``need`` bytes exceed the
    memory available (:func:`lfsim.common.sysinfo.available_memory_bytes`; unknown: no check)."""
    avail = sysinfo.available_memory_bytes()
    if avail is not None and need > avail:
        raise BadInput(
            f"{what} needs about {sysinfo.format_bytes(need)} of memory, "
            f"{sysinfo.format_bytes(avail)} are available"
        )


def check_out_and_png(out: str, png: str | None) -> Path:
    """The --out file and the optional --png picture of a command, both refused before anything
    is rendered or written (:func:`lfsim.common.io.check_output`; --png must not be --out)."""
    path = check_output(out, what="--out")
    if png:
        check_output(png, inputs=[path], what="--png")
        if Path(png).resolve() == path.resolve():
            raise BadInput(f"--png {png} is the --out file")
    return path


def option_names(*fields: str, **renamed: str) -> dict[str, str]:
    """Settings field -> the option that sets it, for messages that name the option: each of
    ``fields`` is ``--`` and the field with dashes (``samples_per_shard`` ->
    ``--samples-per-shard``), ``renamed`` maps the others (``dt_s="--dt"``)."""
    return {**{f: "--" + f.replace("_", "-") for f in fields}, **renamed}
