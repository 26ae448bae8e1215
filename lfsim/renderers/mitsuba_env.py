"""Choosing and setting up the Mitsuba variant (imported before anything that needs Mitsuba).

* Dr.Jit 1.5 needs libLLVM >= 17 (DESIGN.md §3: with Debian's LLVM 15 any float ``dr.maximum``
  aborts the process). When ``DRJIT_LIBLLVM_PATH`` is unset we point it at libLLVM 19 if the
  system has it, before Dr.Jit is imported.
* The variant is ``cuda_ad_mono`` when a CUDA device is usable, else ``llvm_ad_mono``.
"""

from __future__ import annotations

import glob
import os
from typing import Literal

Variant = Literal["llvm_ad_mono", "cuda_ad_mono"]
VARIANTS: tuple[str, ...] = ("llvm_ad_mono", "cuda_ad_mono")


def _point_drjit_at_llvm19() -> None:
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    for pattern in (
        "/usr/lib/*/libLLVM.so.19*",
        "/usr/lib/*/libLLVM-19.so*",
        "/lib/*/libLLVM.so.19*",
    ):
        found = sorted(glob.glob(pattern))
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = found[0]
            return


def cuda_available() -> bool:
    _point_drjit_at_llvm19()
    import drjit as dr  # heavy: Mitsuba (drjit; only after the libLLVM choice above)

    try:
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:  # noqa: BLE001 - a broken driver means "no CUDA", never a crash
        return False


def default_variant() -> str:
    return "cuda_ad_mono" if cuda_available() else "llvm_ad_mono"


def use_variant(variant: str | None = None) -> str:
    """Set the Mitsuba variant (default: :func:`default_variant`) and register lfsim's plugins.

    Returns the variant set. Raises ValueError for an unknown or unavailable variant.
    """
    _point_drjit_at_llvm19()
    import mitsuba as mi  # heavy: Mitsuba (only after the libLLVM choice above)

    variant = variant or default_variant()
    if variant not in VARIANTS:
        raise ValueError(f"--variant must be one of {', '.join(VARIANTS)} (got {variant!r})")
    if variant not in mi.variants():
        raise ValueError(f"Mitsuba variant {variant!r} is not available (have {mi.variants()})")
    if variant.startswith("cuda") and not cuda_available():
        raise ValueError(f"variant {variant!r} needs a CUDA device and none is usable")
    if mi.variant() != variant:
        mi.set_variant(variant)
    from lfsim.renderers import plugins  # heavy: Mitsuba (lfsim.renderers.plugins)

    plugins.register()
    return variant
