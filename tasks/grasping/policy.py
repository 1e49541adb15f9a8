"""How the grasping study feeds a policy model: the units it learns in, and predicting back.

The library standardises every action dimension on its own by default.  For the grasping expert
that is a poor metric: its grasp height is a constant 3 cm plus 2 mm of noise, so standardising
blows that jitter up to unit variance, as large as the spread between the legs, and the OMGP's one
noise variance σ² (shared by the four outputs) has to explain it too (what that costs the
success is measured in ``docs/results/grasping.md``).  ``"task"`` scaling: the policy learns

* states standardised per dimension (as the library would do);
* ``x, y, z`` centred and divided by **one** length (the RMS of the x and y spreads, ~3.3 cm), so
  the three positions keep their physical proportions (z then has a spread of ~0.06);
* the yaw centred and divided by its spread,

and the model is built with ``standardize=False``.  ``"standardize"`` leaves it to the library.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.distributions import AffineTransform, TransformedDistribution

from ..evaluation import ModelSpec, train_policy

__all__ = ["SCALINGS", "TaskScaling", "ScaledPolicy", "train_grasp_policy"]

SCALINGS = ("task", "standardize")


@dataclass(frozen=True)
class TaskScaling:
    """Affine maps between the task's units and the model's: ``model = (task - shift) / scale``."""

    state_shift: np.ndarray
    state_scale: np.ndarray
    action_shift: np.ndarray
    action_scale: np.ndarray

    @classmethod
    def fit(cls, states, actions) -> TaskScaling:
        """The ``"task"`` scaling of a data set (see the module docstring)."""
        s = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float64)
        s_scale = s.std(0)
        length = float(np.sqrt(a[:, :2].var(0).mean()))
        a_scale = np.array([length, length, length, a[:, 3].std()])
        for name, v in (("states", s_scale), ("actions", a_scale)):
            if not np.all(np.isfinite(v) & (v > 0)):
                raise ValueError(f"{name} must vary in every dimension to be scaled, got spreads {v}")
        return cls(s.mean(0), s_scale, a.mean(0), a_scale)

    def states(self, states) -> np.ndarray:
        return (np.asarray(states, dtype=np.float64) - self.state_shift) / self.state_scale

    def actions(self, actions) -> np.ndarray:
        return (np.asarray(actions, dtype=np.float64) - self.action_shift) / self.action_scale

    def to_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in
                ("state_shift", "state_scale", "action_shift", "action_scale")}


class ScaledPolicy:
    """A model trained on scaled data, predicting in the task's units (cm, deg).

    ``predict(states)`` is the model's predictive pushed through the inverse action map (a
    ``TransformedDistribution`` with ``sample`` and ``log_prob``, batch ``[n]``, event ``[4]``).
    """

    def __init__(self, model, scaling: TaskScaling):
        self.model = model
        self.scaling = scaling

    @property
    def dtype(self) -> torch.dtype:
        return self.model.dtype

    def __getattr__(self, name):  # responsibilities, mixing_weights, ... of the model
        if name in ("model", "scaling"):
            raise AttributeError(name)
        return getattr(self.model, name)

    def predict(self, states, **kwargs) -> torch.distributions.Distribution:
        s = np.asarray(torch.as_tensor(states).detach().cpu().numpy(), dtype=np.float64)
        x = torch.as_tensor(self.scaling.states(s), dtype=self.dtype)
        base = self.model.predict(x, **kwargs)
        loc = torch.as_tensor(self.scaling.action_shift, dtype=self.dtype)
        scale = torch.as_tensor(self.scaling.action_scale, dtype=self.dtype)
        return TransformedDistribution(base, AffineTransform(loc, scale, event_dim=1),
                                       validate_args=False)


def train_grasp_policy(spec: ModelSpec, states, actions, *, seed: int, scaling: str = "task",
                       progress: bool = True, **checkpointing):
    """:func:`cgp_gpytorch_tasks.evaluation.train_policy` in the units of ``scaling`` (``checkpointing``:
    its ``checkpoint``, ``checkpoint_every`` and ``resume``).

    :returns: ``(policy, history, train_seconds)``; ``policy.predict`` takes and returns task
        units (the model itself for ``"standardize"``, a :class:`ScaledPolicy` for ``"task"``).
    """
    if scaling not in SCALINGS:
        raise ValueError(f"`scaling` must be one of {SCALINGS}, got {scaling!r}.")
    if scaling == "standardize":
        return train_policy(spec, states, actions, seed=seed, progress=progress, **checkpointing)
    t = TaskScaling.fit(states, actions)
    scaled = ModelSpec(spec.name, spec.kind, {**spec.model_kwargs, "standardize": False},
                       spec.fit_kwargs)
    model, history, seconds = train_policy(scaled, t.states(states), t.actions(actions),
                                           seed=seed, progress=progress, **checkpointing)
    return ScaledPolicy(model, t), history, seconds
