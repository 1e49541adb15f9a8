"""Predictive distributions (``torch.distributions.Distribution`` subclasses) and latent containers."""

from .flow_mixture import FlowMixture
from .gaussian_mixture import GaussianMixture
from .latent import MixtureOfGPs

__all__ = ["FlowMixture", "GaussianMixture", "MixtureOfGPs"]
