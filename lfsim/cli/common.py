"""What every ``python -m lfsim`` subcommand shares: the bad-input error and config loading."""

from __future__ import annotations

from pathlib import Path

from lfsim.config import Config, load_config, printed_warnings
from lfsim.resources import config_path

__all__ = ["EXIT_BAD_INPUT", "BadInput", "read_config", "DEFAULT_CONFIG"]

#: exit status for bad input (config, arguments); nothing is written then
EXIT_BAD_INPUT = 2
#: the config ``render`` uses without --config (the shipped paper camera)
DEFAULT_CONFIG = "paper"


class BadInput(Exception):
    """An argument that cannot be used; reported like argparse's own errors."""


def read_config(path: str | Path) -> Config:
    """Load a config (a file, or the short name of a shipped one: ``tiny``), printing its warnings
    (f-number mismatch) to stderr as ``lfsim: warning: ...``."""
    with printed_warnings("lfsim"):
        return load_config(config_path(path))
