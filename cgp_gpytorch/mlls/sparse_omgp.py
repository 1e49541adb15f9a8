"""The sparse OMGP bound J_base as a GPyTorch marginal log likelihood."""

from __future__ import annotations

import torch
from gpytorch.mlls import MarginalLogLikelihood

__all__ = ["SparseOMGPBound"]


class SparseOMGPBound(MarginalLogLikelihood):
    r"""The collapsed sparse OMGP lower bound :math:`J_\mathrm{base}` (the M-step objective).

    q(f̄) is at its closed-form optimum for the current q(Z) (held by the model's
    :class:`~cgp_gpytorch.variational.OMGPVariationalStrategy`), so the bound depends on the kernel
    hyperparameters, the noise and the inducing inputs; q(Z) is held fixed. The formula and its
    derivation are in :mod:`cgp_gpytorch.variational._omgp_math`.

    :param likelihood: a :class:`~cgp_gpytorch.likelihoods.ComponentGaussianLikelihood`.
    :param model: the OMGP components model (an ``ApproximateGP`` with the OMGP strategy).

    ``mll(x, y)`` takes standardised inputs ``[N, Dx]`` and targets ``[N, D]`` and returns the total
    bound (not divided by N).
    """

    def forward(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return self.model.variational_strategy.collapsed_bound(x, target, self.likelihood.noise)
