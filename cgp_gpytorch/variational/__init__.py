"""Variational strategies: the sparse OMGP strategy, its initialisation and its state gate."""

from .gating import StateGating
from .initialization import initial_inducing_points, principal_order, sequential_responsibilities
from .omgp_strategy import OMGPVariationalStrategy

__all__ = ["OMGPVariationalStrategy", "StateGating", "initial_inducing_points", "principal_order",
           "sequential_responsibilities"]
