"""``python -m benchmarks``: every benchmark, one after the other."""

from benchmarks import analytic

raise SystemExit(analytic.main([]))
