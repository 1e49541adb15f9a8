"""Timing helpers for the evaluations and benchmarks: medians, never single runs."""

from __future__ import annotations

import statistics
import time

import torch

__all__ = ["repeat_timings", "median_seconds", "median_wall_and_cpu", "median_and_runs",
           "action_latency"]


def repeat_timings(fn, repeats: int, warmup: int = 0) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of each of ``repeats`` calls of ``fn()``, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return wall, cpu


def median_seconds(fn, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    return statistics.median(repeat_timings(fn, repeats, warmup)[0])


def median_wall_and_cpu(fn, repeats: int) -> tuple[float, float]:
    """Median wall and median CPU seconds of ``fn()`` over ``repeats`` calls."""
    wall, cpu = repeat_timings(fn, repeats)
    return statistics.median(wall), statistics.median(cpu)


def median_and_runs(fn, repeats: int) -> tuple[float, list[float]]:
    """Median wall time and every run's wall time (for a benchmark's printout)."""
    wall, _ = repeat_timings(fn, repeats)
    return statistics.median(wall), wall


def action_latency(model, state, repeats: int = 30) -> float:
    """Median seconds to sample one action at one state: ``model.predict(state).sample()``."""
    state = torch.as_tensor(state, dtype=model.dtype).reshape(1, -1)
    return median_seconds(lambda: model.predict(state).sample(), repeats=repeats, warmup=2)
