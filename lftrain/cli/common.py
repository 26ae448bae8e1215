"""What the lftrain subcommands share: bad input (exit status 2), config loading, output checks."""

from __future__ import annotations

from pathlib import Path

from lfsim.errors import EXIT_BAD_INPUT, BadInput

__all__ = [
    "EXIT_BAD_INPUT",
    "BadInput",
    "load_config",
    "config_from_text",
    "check_out",
    "parse_device",
]


def load_config(path: str):
    """A camera config file (or a shipped config's short name: tiny, small, paper), its
    warnings printed."""
    from lfsim.config import load_config, printed_warnings
    from lfsim.resources import config_path

    with printed_warnings("lftrain"):
        return load_config(config_path(path))


def config_from_text(text: str, source: str):
    """A config embedded in a file (a shard's ``config_toml``), its warnings printed."""
    from lfsim.config import printed_warnings
    from lftrain.shards import config_from_toml

    with printed_warnings("lftrain"):
        return config_from_toml(text, source)


def check_out(path: str, *, what: str = "--out", inputs=(), outputs=()) -> Path:
    """An output file path that can be one (:func:`lfsim.io.check_output`: not a folder, not
    one of the command's ``inputs``) and is not one of its other ``outputs`` (which need not
    exist yet); call it for every output before any work."""
    import os

    from lfsim.io import check_output

    for other in (o for o in outputs if o):
        if os.path.abspath(path) == os.path.abspath(other):
            raise BadInput(f"{what} {path}: the same file as another output of the command")
    return check_output(path, inputs=[i for i in inputs if i], what=what)


def parse_device(text: str | None, what: str = "--device"):
    """A torch device the machine has (None: cuda when available, else cpu), else BadInput."""
    from lftrain.distributed import DeviceError, torch_device

    try:
        return torch_device(text, what)
    except DeviceError as exc:
        raise BadInput(str(exc)) from None
