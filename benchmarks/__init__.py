"""Benchmarks: commands that write results under results/benchmarks (not tests)."""
