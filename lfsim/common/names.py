"""Output names derived from inputs stay where the user said (docs/reliability.md, "Inputs:
confined to the files named").

A command that names an output after something it read (a series' ``--out DIR/<stem>.h5`` after
each input file, ``lfsim render``'s default ``data/<camera name>``, ``lftrain fit``'s default
``runs/<camera name>`` after the name recorded in a shard) joins that name to a folder. A name
with a path separator, ``..`` or an absolute path would then put the output elsewhere, so such a
name is refused (:func:`check_plain_name`), never cleaned up: a cleaned name would be a file the
user cannot predict, and the refusal says which option places the output instead.
"""

from __future__ import annotations

import os

from lfsim.common.errors import BadInput

__all__ = ["is_plain_name", "check_plain_name"]


def is_plain_name(name: str) -> bool:
    """Whether ``name`` is one entry of a folder: not empty, not ``.`` or ``..``, without a path
    separator or a NUL; so ``folder / name`` lies directly in ``folder``."""
    seps = {"/", os.sep, *([os.altsep] if os.altsep else [])}
    return (
        isinstance(name, str)
        and name not in ("", ".", "..")
        and not any(s in name for s in seps)
        and "\0" not in name
    )


def check_plain_name(name: str, where: str, instead: str) -> str:
    """``name`` when :func:`is_plain_name`, else BadInput: ``WHERE: the name 'NAME' would write
    outside ...: refused; INSTEAD`` (``where``: what the name came from, e.g. ``--input
    frames/x.tif`` or ``SHARD:config_toml: name``; ``instead``: what to do, e.g. ``give --out``)."""
    if not is_plain_name(name):
        raise BadInput(
            f"{where}: the name {name!r} is not a plain file name (a path separator, '..' or an "
            f"absolute path would put the output outside its folder): refused; {instead}"
        )
    return name
