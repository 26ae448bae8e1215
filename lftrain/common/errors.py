"""lftrain's error kinds that must be importable without torch: the command line maps them to
exit status 2 (bad input) once the arguments are parsed, and every command, also one that never
loads torch (``lftrain piv`` on two volumes), pays for what that mapping imports."""

from __future__ import annotations

__all__ = ["CheckpointError"]


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file (and the key)."""
