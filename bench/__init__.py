"""Benchmarks runnable as ``grainctl bench <name>``: each module exposes ``run(quick) -> dict``."""
