"""Benchmarks: `python -m benchmarks` runs every `benchmarks/bench_*.py` module's `run()`.

Each `run()` prints JSON lines, one per measurement:
``{"name": …, "unit": …, "p50": …, "p99": …, "n": …}`` or ``{"name": …, "unit": …, "value": …}``.
Benchmarks are never timed tests.
"""
