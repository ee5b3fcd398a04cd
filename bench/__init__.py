"""Benchmarks (`make bench`): JSON figures, not timed tests."""
