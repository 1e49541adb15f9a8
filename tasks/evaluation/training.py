"""Train a policy model from a declarative spec (shared by every task's reproduction)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import torch

import cgp_gpytorch as cg

__all__ = ["ModelSpec", "train_policy", "MODEL_CLASSES"]

MODEL_CLASSES = {
    "GP": cg.ExactGPPolicy,
    "OMGP": cg.SparseOMGP,
    "NGGP": cg.NGGP,
    "CGP-Flow": cg.CGPFlow,
}


@dataclass(frozen=True)
class ModelSpec:
    """One row of a results table: a model class, its constructor and ``fit`` arguments."""

    name: str
    kind: str  # a key of MODEL_CLASSES
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    fit_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in MODEL_CLASSES:
            raise ValueError(f"`kind` must be one of {sorted(MODEL_CLASSES)}, got {self.kind!r}.")


def train_policy(spec: ModelSpec, states, actions, *, seed: int, progress: bool = True,
                 checkpoint: str | None = None):
    """Build and fit ``spec`` on ``(states [N, Dx], actions [N, D])``.

    :return: ``(model, history, train_seconds)``.
    """
    cls = MODEL_CLASSES[spec.kind]
    torch.manual_seed(seed)
    x = torch.as_tensor(states, dtype=torch.float64)
    y = torch.as_tensor(actions, dtype=torch.float64)
    start = time.perf_counter()
    model = cls(x, y, seed=seed, **spec.model_kwargs)
    history = cg.fit(model, progress=progress, checkpoint=checkpoint, seed=seed, **spec.fit_kwargs)
    return model, history, time.perf_counter() - start
