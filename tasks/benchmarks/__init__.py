"""Timing and quality scripts that print medians (run with ``python -m tasks.benchmarks.NAME``); not tests."""
