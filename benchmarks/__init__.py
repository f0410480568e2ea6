"""Benchmarks: runnable modules, ``python -m benchmarks.<name>``."""
