"""The latent (noise-free) predictive of a mixture of GPs, as returned by ``model(x)``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from gpytorch.distributions import MultivariateNormal

__all__ = ["MixtureOfGPs"]


@dataclass
class MixtureOfGPs:
    r"""q(f^{(m)}(x)) for m = 1..M with the prior mixing weights :math:`\Pi`.

    :ivar components: :class:`~gpytorch.distributions.MultivariateNormal`, batch ``[D, M]``, event ``[n]``.
    :ivar weights: :math:`\Pi` ``[M]``.
    """

    components: MultivariateNormal
    weights: torch.Tensor

    @property
    def mean(self) -> torch.Tensor:
        """``[D, M, n]``"""
        return self.components.mean

    @property
    def variance(self) -> torch.Tensor:
        """``[D, M, n]``"""
        return self.components.variance
