"""What every ``python -m lfsim`` subcommand shares: config loading (and, re-exported from
:mod:`lfsim.common.errors`, the bad-input error and its exit status)."""

from __future__ import annotations

from pathlib import Path

from lfsim.camera.config import Config
from lfsim.camera.load import load_config, printed_warnings
from lfsim.common.errors import (  # re-exported: their home is lfsim.common.errors
    EXIT_BAD_INPUT,
    BadInput,
)
from lfsim.common.resources import config_path

__all__ = ["EXIT_BAD_INPUT", "BadInput", "read_config", "DEFAULT_CONFIG"]

#: the config ``render`` uses without --config (the shipped paper camera)
DEFAULT_CONFIG = "paper"


def read_config(path: str | Path) -> Config:
    """Load a config (a file, or the short name of a shipped one: ``tiny``), printing its warnings
    (f-number mismatch) to stderr as ``lfsim: warning: ...``."""
    with printed_warnings("lfsim"):
        return load_config(config_path(path))
