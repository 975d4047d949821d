"""Benchmarks: `make bench` runs them and prints numbers (no pass/fail)."""
