"""Sampling a trained policy's actions for execution, where one bad draw must not cost the rest.

A flow's sample is an ODE solve of all the batch's points together (one adaptive step size for
the batch): one drawn latent where the learnt dynamics turn non-finite, or where the solver runs
out of steps, fails the whole batch's solve. The policy has failed *that* action, not the others.
"""

from __future__ import annotations

import numpy as np
import torch

import cgp_gpytorch as cg

__all__ = ["sample_actions_or_nan", "samples_at_state", "TemperedPolicy", "check_temperature"]


def check_temperature(temperature) -> float:
    """``temperature`` as a finite float > 0, else a ``ValueError`` naming it."""
    if (isinstance(temperature, bool) or not isinstance(temperature, (int, float))
            or not 0 < temperature < float("inf")):
        raise ValueError(f"`temperature` must be a finite number > 0, got {temperature!r}.")
    return float(temperature)


class TemperedPolicy:
    """A trained policy sampled at temperature τ: ``predict(x, **kwargs)`` is
    ``policy.predict(x, temperature=τ, **kwargs)`` (every base component's standard deviation
    times τ, see :meth:`cgp_gpytorch.models.base.PolicyModel.predict`); every other attribute
    is the policy's own.

    :param policy: a model, or a wrapper with the same ``predict`` (e.g. the grasping task's
        ``ScaledPolicy``).
    :param temperature: τ > 0.
    """

    def __init__(self, policy, temperature: float):
        self.policy = policy
        self.temperature = check_temperature(temperature)

    def predict(self, x, **kwargs) -> torch.distributions.Distribution:
        return self.policy.predict(x, temperature=self.temperature, **kwargs)

    def __getattr__(self, name):  # dtype, device, num_outputs, ... of the policy
        if name in ("policy", "temperature"):
            raise AttributeError(name)
        return getattr(self.policy, name)


def sample_actions_or_nan(model, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """One action per row of ``x [B, Dx]``: ``model.predict(x).sample()`` as float64 ``[B, D]``.

    If the batch's sample raises a :class:`cg.CGPError` (e.g. a :class:`cg.SolverError`), each row
    is sampled alone, continuing from the random state the failed batch left; a row that fails
    again, or any non-finite sample, becomes a row of NaN. The rows' fresh draws are independent
    of the discarded batch, so the failed fraction estimates the policy's rate of failing a
    draw. Deterministic given the caller's torch seed.

    :returns: ``(actions [B, D], failed [B] bool)``.
    """
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"`x` must be a non-empty [B, Dx] batch of states, got shape {tuple(x.shape)}.")
    with torch.no_grad():
        try:
            actions = [model.predict(x).sample()]
        except cg.CGPError:
            actions = []
            for row in x:
                try:
                    actions.append(model.predict(row[None]).sample())
                except cg.CGPError:
                    actions.append(None)
            width = next((a.shape[-1] for a in actions if a is not None),
                         getattr(model, "num_outputs", 1))  # every row failed
            actions = [torch.full((1, width), float("nan"), dtype=torch.float64) if a is None else a
                       for a in actions]
    out = torch.cat([a.double().cpu().reshape(len(a), -1) for a in actions]).numpy()
    failed = ~np.isfinite(out).all(axis=1)
    out[failed] = np.nan
    return out, failed


def samples_at_state(model, state, samples: int) -> np.ndarray:
    """``model.predict(state).sample([samples])`` at one ``state [Dx]`` as float64
    ``[samples', D]``: the draws it could not turn into actions (as above, sampled again one at
    a time after a failed batch) are left out, so ``samples' <= samples``."""
    x = torch.as_tensor(state, dtype=model.dtype, device=model.device).reshape(1, -1)
    with torch.no_grad():
        try:
            actions = model.predict(x).sample(torch.Size([samples]))
            actions = actions.double().cpu().reshape(samples, -1).numpy()
        except cg.CGPError:
            actions, _ = sample_actions_or_nan(model, x.expand(samples, -1))
    return actions[np.isfinite(actions).all(axis=1)]
