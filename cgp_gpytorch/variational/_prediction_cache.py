"""The inducing-point Cholesky factor, kept between calls while its inputs are unchanged.

Predicting one action from a sparse OMGP costs a few small operations per call, and the
``[M, P, P]`` Cholesky factorisation of :math:`\\mathbf K_{\\bar X\\bar X}` was the largest of them
(about a third of the time). It depends only on the kernel's parameters and the inducing inputs,
which do not change between the steps of a policy rollout, nor between the sweeps of an E-step.

The cache is keyed by **value**: it keeps copies of those tensors and recomputes when any differs
(``torch.equal`` on a few hundred numbers costs microseconds). Version counters would not do:
GPyTorch's ``initialize`` and ``load_state_dict`` write through ``.data``, which leaves no trace.
Only calls without gradient recording use it; a differentiable call always factorises afresh.
"""

from __future__ import annotations

import torch

from . import _omgp_math as om

__all__ = ["InducingCholeskyCache"]


class InducingCholeskyCache:
    """Returns :func:`~cgp_gpytorch.variational._omgp_math.inducing_cholesky` of a kernel and
    inducing inputs, recomputed only when the kernel's parameters, the inducing inputs or the
    jitter differ from the last call's."""

    def __init__(self):
        self._key: tuple[float, list[torch.Tensor]] | None = None
        self._chol: torch.Tensor | None = None

    def clear(self) -> None:
        self._key, self._chol = None, None

    def __call__(self, kernel, inducing_points: torch.Tensor, jitter: float) -> torch.Tensor:
        inputs = [*kernel.parameters(), inducing_points]
        if self._key is not None and self._matches(jitter, inputs):
            return self._chol
        chol = om.inducing_cholesky(kernel, inducing_points, jitter)
        self._key = (jitter, [t.detach().clone() for t in inputs])
        self._chol = chol.detach()
        return self._chol

    def _matches(self, jitter: float, inputs: list[torch.Tensor]) -> bool:
        cached_jitter, cached = self._key
        return (cached_jitter == jitter and len(cached) == len(inputs)
                and all(a.shape == b.shape and a.dtype == b.dtype and a.device == b.device
                        and torch.equal(a, b) for a, b in zip(cached, inputs, strict=True)))
