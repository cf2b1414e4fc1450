"""Benchmarks: speed figures printed against baselines measured in the same run (not timed tests)."""
