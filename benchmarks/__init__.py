"""Benchmarks: ``python -m benchmarks`` runs them all (medians, measured in the same run)."""
