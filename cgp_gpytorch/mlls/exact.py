"""The exact GP log marginal likelihood, shared by the exact GP policy and NGGP."""

from __future__ import annotations

import math

import torch

from .._linalg import psd_cholesky, with_diagonal

__all__ = ["exact_log_marginal", "GaussianLogLikelihood"]


def exact_log_marginal(covariance: torch.Tensor, targets: torch.Tensor, noise: torch.Tensor,
                       jitter: float = 0.0) -> torch.Tensor:
    r""":math:`\sum_d\log\mathcal N(\mathbf y_d\mid\mathbf 0,\mathbf K_d+\sigma_d^2\mathbf I)`.

    Differentiable in ``covariance``, ``targets`` and ``noise`` through
    :class:`GaussianLogLikelihood`'s closed-form gradients.

    :param covariance: prior covariances ``[D, N, N]`` (or ``[N, N]``, shared).
    :param targets: ``[D, N]``.
    :param noise: noise variances, ``[D]`` or a scalar.
    :return: a scalar, summed over the D outputs.
    """
    noise = noise.reshape(-1, 1) if noise.numel() > 1 else noise.reshape(1, 1)  # against [D, N]
    return GaussianLogLikelihood.apply(with_diagonal(covariance, noise), targets, jitter)


class GaussianLogLikelihood(torch.autograd.Function):
    r""":math:`\ell = \sum_d \log\mathcal N(\mathbf y_d\mid\mathbf 0,\mathbf A_d)` for
    ``A`` ``[D, N, N]`` (or ``[1, N, N]``, shared) and ``y`` ``[D, N]``, with the gradients in
    closed form:

    .. math:: \partial\ell/\partial\mathbf A_d = \tfrac12(\boldsymbol\beta_d\boldsymbol\beta_d^\top
              - \mathbf A_d^{-1}), \qquad \partial\ell/\partial\mathbf y_d = -\boldsymbol\beta_d,
              \qquad \boldsymbol\beta_d = \mathbf A_d^{-1}\mathbf y_d.

    Autograd through the Cholesky factor costs two triangular solves and a product against
    N × N matrices per output (≈ 3N³ flops); the inverse from the factor (LAPACK ``potri``) costs
    ≈ 2N³/3: for NGGP's four N = 2000 GPs, 1.6 s instead of 5.5 s per step on one CPU core.
    The factor gets ``jitter`` (raised on failure, :func:`~cgp_gpytorch._linalg.psd_cholesky`);
    the gradients are those of ``A + jitter·I``.  First order only (no double backward).
    """

    @staticmethod
    def forward(ctx, a: torch.Tensor, y: torch.Tensor, jitter: float) -> torch.Tensor:
        chol = psd_cholesky(a, jitter=jitter, what="K + σ²I")
        alpha = torch.linalg.solve_triangular(chol, y.unsqueeze(-1), upper=False)  # [D, N, 1]
        n = y.shape[-1]
        log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        out = -0.5 * alpha.square().sum((-2, -1)) - log_det - 0.5 * n * math.log(2 * math.pi)
        ctx.save_for_backward(chol, alpha)
        ctx.a_shape = a.shape
        return out.sum()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        chol, alpha = ctx.saved_tensors
        beta = torch.linalg.solve_triangular(chol.mT, alpha, upper=True)  # A^{-1} y, [D, N, 1]
        grad_a = grad_y = None
        if ctx.needs_input_grad[0]:
            outer = beta @ beta.mT - torch.cholesky_inverse(chol)  # broadcasts a shared A over D
            grad_a = (0.5 * grad) * outer.sum_to_size(ctx.a_shape)
        if ctx.needs_input_grad[1]:
            grad_y = -grad * beta.squeeze(-1)
        return grad_a, grad_y, None
