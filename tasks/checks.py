"""Argument checks shared by the tasks (each error names the argument)."""

from __future__ import annotations

import numpy as np

__all__ = ["check_nonnegative"]


def check_nonnegative(name: str, value) -> float:
    """``value`` as a finite float >= 0, else a ``ValueError`` naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (np.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return v
