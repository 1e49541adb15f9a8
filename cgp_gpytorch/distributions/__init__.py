"""Predictive distributions (``torch.distributions.Distribution`` subclasses) and latent containers."""

from .gaussian_mixture import GaussianMixture
from .latent import MixtureOfGPs

__all__ = ["GaussianMixture", "MixtureOfGPs"]
