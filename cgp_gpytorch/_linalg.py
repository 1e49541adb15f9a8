"""Small linear-algebra helpers with jitter retries and typed errors."""

from __future__ import annotations

import torch

from . import settings
from .errors import NumericalError

__all__ = ["psd_cholesky"]


def psd_cholesky(matrix: torch.Tensor, *, jitter: float, what: str = "a covariance matrix") -> torch.Tensor:
    """Lower Cholesky factor of ``matrix + jitter I`` (batched ``[..., P, P]``).

    On failure the jitter is multiplied by ten, up to :class:`settings.max_jitter_tries` times;
    after that a :class:`~cgp_gpytorch.errors.NumericalError` says what to change.
    """
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    current = jitter
    for attempt in range(settings.max_jitter_tries.value() + 1):
        if attempt:
            # a retry starts from a jitter relative to the matrix's scale, so jitter=0 can be raised
            floor = 1e-10 * float(matrix.detach().diagonal(dim1=-2, dim2=-1).abs().mean().clamp_min(1e-30))
            current = max(current, floor) * 10.0
        chol, info = torch.linalg.cholesky_ex(matrix + current * eye if current else matrix)
        if not bool((info > 0).any()) and bool(torch.isfinite(chol).all()):
            return chol
    raise NumericalError(
        f"{what} is not positive definite even with jitter {current:.1e}. Use "
        "dtype=torch.float64, fewer or better-spread inducing points, a larger initial noise, "
        "or a lower learning rate (cg.settings.cholesky_jitter raises the starting jitter)."
    )
