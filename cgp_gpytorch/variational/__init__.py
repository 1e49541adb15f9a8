"""Variational strategies: the sparse OMGP strategy and its initialisation."""

from .initialization import initial_inducing_points, principal_order, sequential_responsibilities
from .omgp_strategy import OMGPVariationalStrategy

__all__ = ["OMGPVariationalStrategy", "initial_inducing_points", "principal_order",
           "sequential_responsibilities"]
