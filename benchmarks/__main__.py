"""``python -m benchmarks``: every benchmark, one after the other (each also runs alone:
``python -m benchmarks.analytic``, ``.render``, ``.particle_model``, ``.left_out``, ``.decode``,
``.calibrate``, ``.misaligned``, ``.images``, ``.train``, ``.data``, ``.mart``, ``.piv``)."""

import importlib
import sys

NAMES = (
    "analytic",
    "render",
    "particle_model",
    "left_out",
    "decode",
    "calibrate",
    "misaligned",
    "images",
    "train",
    "data",
    "mart",
    "piv",
)

for name in NAMES:
    try:
        mod = importlib.import_module(f"benchmarks.{name}")
    except ModuleNotFoundError:
        continue
    print(f"\n=== benchmarks.{name} ===", flush=True)
    rc = mod.main([])
    if rc:
        sys.exit(rc)
