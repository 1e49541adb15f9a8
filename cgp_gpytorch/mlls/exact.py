"""The exact GP log marginal likelihood, shared by the exact GP policy and NGGP."""

from __future__ import annotations

import math

import torch

from .. import settings
from .._linalg import psd_cholesky, with_diagonal

__all__ = ["exact_log_marginal", "rbf_log_marginal", "GaussianLogLikelihood"]


def exact_log_marginal(covariance: torch.Tensor, targets: torch.Tensor, noise: torch.Tensor,
                       jitter: float = 0.0) -> torch.Tensor:
    r""":math:`\sum_d\log\mathcal N(\mathbf y_d\mid\mathbf 0,\mathbf K_d+\sigma_d^2\mathbf I)`.

    Differentiable in ``covariance``, ``targets`` and ``noise`` through
    :class:`GaussianLogLikelihood`'s closed-form gradients.

    :param covariance: prior covariances ``[D, N, N]`` (or ``[N, N]``, shared).
    :param targets: ``[D, N]``.
    :param noise: noise variances, ``[D]`` or a scalar.
    :param jitter: added to the diagonal before the factorisation if > 0. With 0 (the default)
        the matrix is factorised as it is and, where that fails, retried as GPyTorch's
        ``psd_safe_cholesky`` does: with ``gpytorch.settings.cholesky_jitter`` (or
        :class:`cgp_gpytorch.settings.cholesky_jitter` where set) on the diagonal, ten times
        more at each further try.
    :return: a scalar, summed over the D outputs.
    """
    noise = noise.reshape(-1, 1) if noise.numel() > 1 else noise.reshape(1, 1)  # against [D, N]
    return GaussianLogLikelihood.apply(with_diagonal(covariance, noise), targets, jitter)


def _cholesky(a: torch.Tensor, jitter: float) -> torch.Tensor:
    """Lower Cholesky factor of ``a`` ``[D, N, N]``: of ``a + jitter·I`` for a ``jitter`` > 0;
    for ``jitter`` = 0 GPyTorch's rule (``psd_safe_cholesky``): ``a`` itself, and where that
    fails ``a`` plus :class:`cgp_gpytorch.settings.cholesky_jitter` (which defers to
    ``gpytorch.settings.cholesky_jitter``) on the diagonal, ten times more at each further try
    (:func:`~cgp_gpytorch._linalg.psd_cholesky`)."""
    if jitter:
        return psd_cholesky(a, jitter=jitter, what="K + σ²I")
    chol, info = torch.linalg.cholesky_ex(a)
    if not bool((info > 0).any()) and bool(torch.isfinite(chol.diagonal(dim1=-2, dim2=-1)).all()):
        return chol
    return psd_cholesky(a, jitter=settings.cholesky_jitter.for_dtype(a.dtype), what="K + σ²I")


def _factor_and_value(a: torch.Tensor, y: torch.Tensor, jitter: float):
    """Cholesky factor of ``a`` ``[D, N, N]`` (:func:`_cholesky`), α = L⁻¹y ``[D, N, 1]`` and the
    summed log density ``Σ_d log N(y_d | 0, A_d)``."""
    chol = _cholesky(a, jitter)
    alpha = torch.linalg.solve_triangular(chol, y.unsqueeze(-1), upper=False)
    log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    out = -0.5 * alpha.square().sum((-2, -1)) - log_det - 0.5 * y.shape[-1] * math.log(2 * math.pi)
    return chol, alpha, out.sum()


def _covariance_gradient(chol: torch.Tensor, alpha: torch.Tensor, grad: torch.Tensor):
    r"""``(W, β)``: :math:`\mathbf W = g\,\partial\ell/\partial\mathbf A = \tfrac g2(\boldsymbol\beta
    \boldsymbol\beta^\top - \mathbf A^{-1})` ``[D, N, N]`` (computed in place in the inverse's
    memory) and β = A⁻¹y ``[D, N, 1]``."""
    beta = torch.linalg.solve_triangular(chol.mT, alpha, upper=True)
    w = torch.cholesky_inverse(chol)
    if w.shape[0] != beta.shape[0]:  # a shared A: one inverse for every output
        w = w.expand(beta.shape[0], -1, -1).clone()
    w.baddbmm_(beta, beta.mT, beta=-1.0).mul_(0.5 * grad)
    return w, beta


class GaussianLogLikelihood(torch.autograd.Function):
    r""":math:`\ell = \sum_d \log\mathcal N(\mathbf y_d\mid\mathbf 0,\mathbf A_d)` for
    ``A`` ``[D, N, N]`` (or ``[1, N, N]``, shared) and ``y`` ``[D, N]``, with the gradients in
    closed form:

    .. math:: \partial\ell/\partial\mathbf A_d = \tfrac12(\boldsymbol\beta_d\boldsymbol\beta_d^\top
              - \mathbf A_d^{-1}), \qquad \partial\ell/\partial\mathbf y_d = -\boldsymbol\beta_d,
              \qquad \boldsymbol\beta_d = \mathbf A_d^{-1}\mathbf y_d.

    Autograd through the Cholesky factor costs two triangular solves and a product against
    N × N matrices per output (≈ 3N³ flops); the inverse from the factor (LAPACK ``potri``) costs
    ≈ 2N³/3 (``tasks/benchmarks/exact_gp_bench.py`` times both).
    The factor gets ``jitter`` if it is > 0; with ``jitter`` = 0 a failed factorisation is
    retried with ``gpytorch.settings.cholesky_jitter`` (GPyTorch's rule, see
    :func:`exact_log_marginal`). The gradients are those of the factorised ``A + jitter·I``.
    First order only (no double backward).
    """

    @staticmethod
    def forward(ctx, a: torch.Tensor, y: torch.Tensor, jitter: float) -> torch.Tensor:
        chol, alpha, value = _factor_and_value(a, y, jitter)
        ctx.save_for_backward(chol, alpha)
        ctx.a_shape = a.shape
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        chol, alpha = ctx.saved_tensors
        w, beta = _covariance_gradient(chol, alpha, grad)
        grad_a = w.sum_to_size(ctx.a_shape) if ctx.needs_input_grad[0] else None
        grad_y = -grad * beta.squeeze(-1) if ctx.needs_input_grad[1] else None
        return grad_a, grad_y, None


def rbf_log_marginal(x: torch.Tensor, lengthscale: torch.Tensor, outputscale: torch.Tensor,
                     noise: torch.Tensor, targets: torch.Tensor, jitter: float = 0.0) -> torch.Tensor:
    r""":func:`exact_log_marginal` of D scaled-RBF GPs on fixed inputs, kernel and gradients fused:

    .. math:: K_{d,ik} = s_d \exp\bigl(-\tfrac12\textstyle\sum_j (x_{ij}-x_{kj})^2/\ell_{dj}^2\bigr)

    (GPyTorch's ``ScaleKernel(RBFKernel(ard_num_dims=Dx))``).  With
    :math:`\mathbf W_d = \partial\ell/\partial\mathbf A_d` (:class:`GaussianLogLikelihood`) the
    hyperparameter gradients need two passes over ``W ⊙ K`` instead of autograd through every
    elementwise step of the kernel:

    .. math:: \partial\ell/\partial s_d = \textstyle\sum_{ik} (W\odot K)_{d,ik}/s_d, \quad
              \partial\ell/\partial\sigma^2_d = \operatorname{tr}\mathbf W_d, \quad
              \partial\ell/\partial\ell_{dj} = \bigl(2\textstyle\sum_i x_{ij}^2 r_{d,i}
              - 2\,\mathbf x_{:j}^\top (W\odot K)_d\,\mathbf x_{:j}\bigr)/\ell_{dj}^3

    with :math:`r_d = (W\odot K)_d\mathbf 1` (``W ⊙ K`` is symmetric).

    :param x: inputs ``[N, Dx]`` (no gradient: use :func:`exact_log_marginal` for learned inputs).
    :param lengthscale: ``[D, 1, Dx]``; ``outputscale``: ``[D]``; ``noise``: ``[D]`` or one value.
    :param targets: ``[D, N]``.
    :param jitter: as for :func:`exact_log_marginal`.
    :return: a scalar, summed over the D outputs.
    """
    if x.requires_grad:
        raise ValueError("`x` must not require a gradient (rbf_log_marginal's inputs are fixed).")
    d = targets.shape[0]
    noise = noise.reshape(-1).expand(d) if noise.numel() == 1 else noise.reshape(d)
    return _RBFGaussianLogLikelihood.apply(x, lengthscale.reshape(d, 1, -1), outputscale.reshape(d),
                                           noise, targets, jitter)


class _RBFGaussianLogLikelihood(torch.autograd.Function):
    """See :func:`rbf_log_marginal`."""

    @staticmethod
    def forward(ctx, x, lengthscale, outputscale, noise, y, jitter):
        z = x / lengthscale  # [D, N, Dx]
        sq = z.square().sum(-1)  # [D, N]
        # K = s·exp(-½|z_i - z_k|²), built in place: -½|z_i - z_k|² = z_i·z_k - ½|z_i|² - ½|z_k|²
        k = torch.baddbmm(-0.5 * sq.unsqueeze(-1), z, z.mT).sub_(0.5 * sq.unsqueeze(-2))
        k.clamp_max_(0.0).exp_().mul_(outputscale.reshape(-1, 1, 1))
        a = k.clone()
        a.diagonal(dim1=-2, dim2=-1).add_(noise.reshape(-1, 1))
        chol, alpha, value = _factor_and_value(a, y, jitter)
        del a
        ctx.save_for_backward(x, lengthscale, outputscale, k, chol, alpha)
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        x, lengthscale, outputscale, k, chol, alpha = ctx.saved_tensors
        w, beta = _covariance_gradient(chol, alpha, grad)
        grad_noise = w.diagonal(dim1=-2, dim2=-1).sum(-1)
        wk = w.mul_(k)  # W ⊙ K, in W's memory
        grad_scale = wk.sum((-2, -1)) / outputscale
        rows = wk.sum(-1)  # [D, N]
        quad = (x * (wk @ x)).sum(-2)  # [D, Dx]: x_jᵀ (W⊙K) x_j
        grad_ls = (2.0 * (rows @ x.square()) - 2.0 * quad).unsqueeze(-2) / lengthscale.pow(3)
        grad_y = -grad * beta.squeeze(-1) if ctx.needs_input_grad[4] else None
        return None, grad_ls, grad_scale, grad_noise, grad_y, None
