"""Likelihoods: Gaussian noise for the GP, the component-wise Gaussian of the OMGP."""

from .gaussian import ComponentGaussianLikelihood, PolicyGaussianLikelihood

__all__ = ["ComponentGaussianLikelihood", "PolicyGaussianLikelihood"]
