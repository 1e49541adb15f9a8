"""Policy models with one public contract: ``fit``, ``predict``, ``save``/``load``."""

from .base import PolicyModel
from .cgp_flow import CGPFlow
from .exact_gp import ExactGPPolicy
from .nggp import NGGP
from .omgp import SparseOMGP

__all__ = ["PolicyModel", "CGPFlow", "DirichletProcessOMGP", "ExactGPPolicy", "NGGP", "SparseOMGP"]


def __getattr__(name):
    # the DP model lives in cgp_gpytorch.dp, which imports this package: resolve it lazily
    if name == "DirichletProcessOMGP":
        from ..dp import DirichletProcessOMGP

        return DirichletProcessOMGP
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
