"""Likelihoods: Gaussian noise for the GP, the component-wise Gaussian of the OMGP, and the
cCNF likelihood that moves data to latents."""

from .flow import FlowLikelihood
from .gaussian import ComponentGaussianLikelihood, PolicyGaussianLikelihood

__all__ = ["ComponentGaussianLikelihood", "FlowLikelihood", "PolicyGaussianLikelihood"]
