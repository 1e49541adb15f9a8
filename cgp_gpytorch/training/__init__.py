"""Training: the EM-like loop (Algorithm 1), maximum likelihood, and the run history."""

from .history import History
from .loop import fit

__all__ = ["History", "fit"]
