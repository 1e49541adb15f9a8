"""Timing helpers for the evaluations: medians, never single runs."""

from __future__ import annotations

import statistics
import time

import torch

__all__ = ["median_seconds", "action_latency"]


def median_seconds(fn, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def action_latency(model, state, repeats: int = 30) -> float:
    """Median seconds to sample one action at one state: ``model.predict(state).sample()``."""
    state = torch.as_tensor(state, dtype=model.dtype).reshape(1, -1)
    return median_seconds(lambda: model.predict(state).sample(), repeats=repeats, warmup=2)
