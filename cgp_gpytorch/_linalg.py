"""Small linear-algebra helpers with jitter retries and typed errors."""

from __future__ import annotations

import math

import torch

from . import settings
from .errors import NumericalError

__all__ = ["psd_cholesky", "with_diagonal", "negligible", "flush_negligible"]


def with_diagonal(matrix: torch.Tensor, value) -> torch.Tensor:
    """``matrix + value·I`` (``matrix`` ``[..., P, P]``; ``value`` a number or broadcastable to the
    diagonal ``[..., P]``) in one pass over the matrix: a copy with the diagonal added in place,
    not a product with an identity and a sum (autograd sees the same function)."""
    value = torch.as_tensor(value, dtype=matrix.dtype, device=matrix.device)
    batch = torch.broadcast_shapes(matrix.shape[:-2], value.shape[:-1]) if value.dim() else matrix.shape[:-2]
    out = matrix.expand(*batch, *matrix.shape[-2:]).clone()
    out.diagonal(dim1=-2, dim2=-1).add_(value)
    return out


def negligible(dtype: torch.dtype) -> float:
    """The cube root of the smallest normal number of ``dtype`` (≈ 6e-103 for float64,
    2e-13 for float32): values below it are set to zero where three of them meet in a product.

    x86 CPUs compute with subnormal numbers through a slow microcode assist, and after EM some
    responsibilities sit at subnormal values such as 1e-320, where the M-step's products
    K_pn r_n K_qn would meet them (measured in ``docs/results/benchmarks.md``)."""
    return math.exp(math.log(torch.finfo(dtype).tiny) / 3.0)


def flush_negligible(values: torch.Tensor) -> torch.Tensor:
    """``values`` with entries below :func:`negligible` (in absolute value) set to 0 (a copy)."""
    return values.masked_fill(values.abs() < negligible(values.dtype), 0.0)


def psd_cholesky(matrix: torch.Tensor, *, jitter: float, what: str = "a covariance matrix") -> torch.Tensor:
    """Lower Cholesky factor of ``matrix + jitter I`` (batched ``[..., P, P]``).

    On failure the jitter is multiplied by ten, up to :class:`settings.max_jitter_tries` times;
    after that a :class:`~cgp_gpytorch.errors.NumericalError` says what to change.
    """
    current = jitter
    for attempt in range(settings.max_jitter_tries.value() + 1):
        if attempt:
            # a retry starts from a jitter relative to the matrix's scale, so jitter=0 can be raised
            floor = 1e-10 * float(matrix.detach().diagonal(dim1=-2, dim2=-1).abs().mean().clamp_min(1e-30))
            current = max(current, floor) * 10.0
        chol, info = torch.linalg.cholesky_ex(with_diagonal(matrix, current) if current else matrix)
        # a NaN or Inf anywhere in the lower triangle of row i reaches the factor's L_ii: checking
        # the diagonal is enough (and N times cheaper than the whole factor)
        if not bool((info > 0).any()) and bool(torch.isfinite(chol.diagonal(dim1=-2, dim2=-1)).all()):
            return chol
    raise NumericalError(
        f"{what} is not positive definite even with jitter {current:.1e}. Use "
        "dtype=torch.float64, fewer or better-spread inducing points, a larger initial noise, "
        "or a lower learning rate (cg.settings.cholesky_jitter raises the starting jitter)."
    )
