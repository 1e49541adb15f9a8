"""Typed errors raised by cgp_gpytorch.

Every error a user can act on has its own class so that calling code can catch it precisely; the
message always says what to change.
"""

from __future__ import annotations

__all__ = ["CGPError", "FittingError", "NumericalError", "SolverError", "CheckpointError"]


class CGPError(RuntimeError):
    """Base class of all errors raised by cgp_gpytorch at run time."""


class FittingError(CGPError):
    """Training could not continue. The model keeps its last good state."""


class NumericalError(FittingError):
    """A Cholesky factorisation kept failing or a quantity became NaN/Inf."""


class SolverError(FittingError):
    """The ODE solver failed (too many steps, a non-finite state, an underflowing step size)."""


class CheckpointError(CGPError, ValueError):
    """A file given to :func:`cgp_gpytorch.load` is not a cgp_gpytorch checkpoint or is damaged."""
