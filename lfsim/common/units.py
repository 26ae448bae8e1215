"""The one place where micrometres become millimetres (docs/conventions.md: lengths in mm unless a
name says ``_um``). Every conversion in lfsim and lftrain goes through these two functions, so a
config value is scaled the same way (``x * 1e-3``, bit for bit) wherever it is used."""

from __future__ import annotations

from typing import Any

__all__ = ["um_to_mm", "mm_to_um"]


def um_to_mm(value_um: Any) -> Any:
    """Micrometres (a number or an array) to millimetres."""
    return value_um * 1e-3


def mm_to_um(value_mm: Any) -> Any:
    """Millimetres (a number or an array) to micrometres."""
    return value_mm * 1e3
