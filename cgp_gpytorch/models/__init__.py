"""Policy models with one public contract: ``fit``, ``predict``, ``save``/``load``."""

from .base import PolicyModel
from .exact_gp import ExactGPPolicy
from .omgp import SparseOMGP

__all__ = ["PolicyModel", "ExactGPPolicy", "SparseOMGP"]
