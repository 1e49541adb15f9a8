"""``cg.fit(model)``: see :mod:`cgp_gpytorch.training.loop`."""

from .training import History, fit

__all__ = ["fit", "History"]
