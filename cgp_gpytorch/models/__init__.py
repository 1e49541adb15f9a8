"""Policy models with one public contract: ``fit``, ``predict``, ``save``/``load``."""

from .base import PolicyModel
from .cgp_flow import CGPFlow
from .exact_gp import ExactGPPolicy
from .nggp import NGGP
from .omgp import SparseOMGP

__all__ = ["PolicyModel", "CGPFlow", "ExactGPPolicy", "NGGP", "SparseOMGP"]
