"""What the lftrain subcommands share: bad input (exit status 2), config loading, output checks."""

from __future__ import annotations

from pathlib import Path

EXIT_BAD_INPUT = 2


class BadInput(Exception):
    """An argument or input that cannot be used (exit status 2)."""


def load_config(path: str):
    """A camera config file, its warnings printed."""
    from lfsim.config import load_config, printed_warnings

    with printed_warnings("lftrain"):
        return load_config(path)


def config_from_text(text: str, source: str):
    """A config embedded in a file (a shard's ``config_toml``), its warnings printed."""
    from lfsim.config import printed_warnings
    from lftrain.shards import config_from_toml

    with printed_warnings("lftrain"):
        return config_from_toml(text, source)


def check_out(path: str, *, what: str = "--out") -> Path:
    """An output file path that is not a folder."""
    p = Path(path)
    if p.is_dir():
        raise BadInput(f"{what} {p} is a folder, not a file")
    return p
