"""Timing and quality scripts that print medians (run with ``python -m cgp_gpytorch_tasks.benchmarks.NAME``); not tests."""
