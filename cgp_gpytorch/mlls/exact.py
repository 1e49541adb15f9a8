"""The exact GP log marginal likelihood, shared by the exact GP policy and NGGP."""

from __future__ import annotations

import math

import torch

from .._linalg import psd_cholesky

__all__ = ["exact_log_marginal"]


def exact_log_marginal(covariance: torch.Tensor, targets: torch.Tensor, noise: torch.Tensor,
                       jitter: float = 0.0) -> torch.Tensor:
    r""":math:`\sum_d\log\mathcal N(\mathbf y_d\mid\mathbf 0,\mathbf K_d+\sigma_d^2\mathbf I)`.

    :param covariance: prior covariances ``[D, N, N]`` (or ``[N, N]``, shared).
    :param targets: ``[D, N]``.
    :param noise: noise variances, ``[D]`` or a scalar.
    :return: a scalar, summed over the D outputs.
    """
    n = targets.shape[-1]
    noise = noise.reshape(-1, 1, 1) if noise.numel() > 1 else noise.reshape(1, 1, 1)
    eye = torch.eye(n, dtype=targets.dtype, device=targets.device)
    chol = psd_cholesky(covariance + noise * eye, jitter=jitter, what="K + σ²I")
    alpha = torch.linalg.solve_triangular(chol, targets.unsqueeze(-1), upper=False)
    log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    out = -0.5 * alpha.square().sum((-2, -1)) - log_det - 0.5 * n * math.log(2 * math.pi)
    return out.sum()
