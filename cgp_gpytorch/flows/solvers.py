"""Lean end-point integrators for the flow's solves: Dormand–Prince 5(4) and RK4.

A flow solve needs one thing from the solver: the end point of one flat state ``[N, S]``
(``[l, log-det, regularisers]`` side by side). torchdiffeq is general — it flattens and splits
tuple states on every evaluation, fits an interpolating polynomial after every accepted step and
reads the end point from it — and those extra operations are recorded for backprop too. Measured
here (``python -m tasks.benchmarks.flows_bench --only 3``) they cost about 10 % of a training solve
and half the time of sampling one state. These integrators do only what the end point needs, with the same
numerical method and step-size controller as torchdiffeq's ``dopri5`` and ``rk4``:

* :func:`dopri5`: the Dormand–Prince 5(4) pair (Shampine's error estimator, as torchdiffeq)
  with first-same-as-last, local extrapolation
  (the 5th-order solution is propagated), Hairer's initial step (one extra evaluation), the
  controller :math:`h \\leftarrow h\\,\\min(10, \\max(0.9\\,\\epsilon^{-1/5}, f))` with
  :math:`f = 0.2` after a rejection and 1 after an acceptance, where

  .. math::

      \\epsilon = \\lVert e / (\\mathrm{atol} + \\mathrm{rtol}\\max(|y_0|, |y_1|)) \\rVert

  and ``norm`` measures it (the flow passes the RMS of the ``[l, log-det]`` columns only, so the
  RNODE states stay out of the error control). The last step is shortened to land on ``t1``
  instead of stepping past it and interpolating back.
* :func:`rk4`: fixed steps of ``step_size`` (the last one shortened to land on ``t1``), the 3/8-rule
  variant of RK4 that torchdiffeq's ``"rk4"`` uses.

Step sizes are chosen under :func:`torch.no_grad` from detached error estimates, so backprop
runs through the accepted steps only — the derivative of the discrete scheme at the steps it
took (discretise-then-optimise), as with torchdiffeq's backprop mode; rejected steps leave no
graph behind. The function ``func(t, y)`` takes a Python-float time and a ``[N, S]`` state.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["dopri5", "rk4", "BUILTIN_METHODS"]

#: Methods these integrators provide (others go through torchdiffeq).
BUILTIN_METHODS = ("dopri5", "rk4")

# Dormand & Prince (1980) 5(4): nodes, stage weights and the 5th-order weights (= last stage row,
# FSAL); the error weights b5 - b4 use Shampine's embedded 4th-order solution, as torchdiffeq does
# (the step sizes, and so the NFE, then match its dopri5).
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_E = (
    35 / 384 - 1951 / 21600,
    0.0,
    500 / 1113 - 22642 / 50085,
    125 / 192 - 451 / 720,
    -2187 / 6784 + 12231 / 42400,
    11 / 84 - 649 / 6300,
    -1 / 60,
)
_SAFETY, _MAX_GROWTH, _MAX_SHRINK, _ORDER = 0.9, 10.0, 0.2, 5

Func = Callable[[float, Tensor], Tensor]
Norm = Callable[[Tensor], Tensor]


def _combine(y: Tensor, h: float, weights, stages) -> Tensor:
    """:math:`y + h \\sum_j w_j k_j` (zero weights skipped)."""
    out = y
    for w, k in zip(weights, stages, strict=False):
        if w != 0.0:
            out = out.add(k, alpha=h * w)
    return out


def _rms(x: Tensor) -> Tensor:
    return x.pow(2).mean().sqrt()


def _initial_step(func: Func, t0: float, y0: Tensor, f0: Tensor, rtol: float, atol: float,
                  norm: Norm, direction: float) -> float:
    """Hairer, Nørsett & Wanner, *Solving ODEs I*, II.4: a first step size (one evaluation)."""
    with torch.no_grad():
        scale = atol + y0.abs() * rtol
        d0 = float(norm(y0 / scale))
        d1 = float(norm(f0 / scale))
        h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
        f1 = func(t0 + direction * h0, y0 + (direction * h0) * f0)
        d2 = float(norm((f1 - f0) / scale)) / h0
        if max(d1, d2) <= 1e-15:
            h1 = max(1e-6, h0 * 1e-3)
        else:
            h1 = (0.01 / max(d1, d2)) ** (1.0 / _ORDER)
    return min(100.0 * h0, h1)


def dopri5(
    func: Func,
    y0: Tensor,
    t0: float,
    t1: float,
    *,
    rtol: float,
    atol: float,
    norm: Norm = _rms,
    max_num_steps: int = 10_000,
) -> Tensor:
    """Integrate ``dy/dt = func(t, y)`` from ``t0`` to ``t1`` (either direction); return ``y(t1)``.

    :param y0: ``[N, S]`` (any shape; ``func`` must return its shape).
    :param norm: maps a scaled error ``[N, S]`` to a scalar (default: RMS over all entries).
    :param max_num_steps: limit on attempted steps.
    :raises RuntimeError: more than ``max_num_steps`` steps, a step size that underflows, or
        non-finite dynamics (the flow turns these into :class:`~cgp_gpytorch.errors.SolverError`).
    """
    t0, t1 = float(t0), float(t1)
    if t0 == t1:
        return y0
    direction = 1.0 if t1 > t0 else -1.0
    y, t = y0, t0
    k1 = func(t, y)
    h = _initial_step(func, t, y, k1, rtol, atol, norm, direction)
    steps = 0
    while (t1 - t) * direction > 0.0:
        if steps >= max_num_steps:
            raise RuntimeError(f"max_num_steps exceeded ({max_num_steps})")
        steps += 1
        h = min(h, (t1 - t) * direction)  # land on t1
        dt = direction * h
        if t + dt == t:
            raise RuntimeError(f"underflow in dt {dt}")
        stages = [k1]
        for i in range(1, 6):
            stages.append(func(t + _C[i] * dt, _combine(y, dt, _A[i], stages)))
        y_new = _combine(y, dt, _A[6], stages)  # 5th-order solution, also the FSAL stage's input
        stages.append(func(t + dt, y_new))
        with torch.no_grad():
            error = _combine(torch.zeros_like(y), dt, _E, stages)
            tolerance = atol + rtol * torch.maximum(y.abs(), y_new.abs())
            ratio = float(norm(error / tolerance))
        if not math.isfinite(ratio):
            if not all(bool(torch.isfinite(k).all()) for k in stages):
                raise RuntimeError("non-finite values in the dynamics")
            ratio = math.inf
        if ratio <= 1.0:
            t, y, k1 = (t1 if h == (t1 - t) * direction else t + dt), y_new, stages[6]
            shrink = 1.0
        else:
            shrink = _MAX_SHRINK
        if ratio == 0.0:
            factor = _MAX_GROWTH
        elif math.isinf(ratio):
            factor = _MAX_SHRINK
        else:
            factor = min(_MAX_GROWTH, max(_SAFETY * ratio ** (-1.0 / _ORDER), shrink))
        h = h * factor
    return y


def rk4(func: Func, y0: Tensor, t0: float, t1: float, *, step_size: float) -> Tensor:
    """Fixed-step RK4 (3/8 rule) from ``t0`` to ``t1``; steps of ``step_size``, the last one
    shortened to land on ``t1``. Returns ``y(t1)``."""
    t0, t1 = float(t0), float(t1)
    direction = 1.0 if t1 > t0 else -1.0
    y, t = y0, t0
    while (t1 - t) * direction > 1e-12 * max(1.0, abs(t1)):
        h = min(step_size, (t1 - t) * direction)
        dt = direction * h
        k1 = func(t, y)
        k2 = func(t + dt / 3, y.add(k1, alpha=dt / 3))
        k3 = func(t + 2 * dt / 3, y.add(k1, alpha=-dt / 3).add(k2, alpha=dt))
        k4 = func(t + dt, y.add(k1, alpha=dt).add(k2, alpha=-dt).add(k3, alpha=dt))
        y = _combine(y, dt, (0.125, 0.375, 0.375, 0.125), (k1, k2, k3, k4))
        t = t1 if h == (t1 - t) * direction else t + dt
    return y
