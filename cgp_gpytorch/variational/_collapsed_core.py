r"""The ``[P, P]`` algebra of the collapsed sparse OMGP bound, with a closed-form backward pass.

For one component (batch ``[M]``), with :math:`\mathbf K = \mathbf K_{\bar X\bar X}` (+ jitter),
:math:`\mathbf S = \mathbf K_{\bar XX}\mathbf B\mathbf K_{X\bar X}` ``[P, P]`` and
:math:`\mathbf c = \mathbf K_{\bar XX}\mathbf B\mathbf Y` ``[P, D]`` (:math:`\mathbf B = \mathrm{diag}(r/\sigma^2)`),
the parts of :math:`J^*` that couple them are, with :math:`\boldsymbol\Sigma = \mathbf K + \mathbf S`,

.. math::
    \big(\log|\boldsymbol\Sigma| - \log|\mathbf K|,\ \ \mathbf c^\top\boldsymbol\Sigma^{-1}\mathbf c,\ \
    \operatorname{tr}(\mathbf K^{-1}\mathbf S)\big)

(summed over components and output columns; returned separately so that each is subtracted from
the data term it cancels against, as round-off needs when the noise is small). Their gradients,
with :math:`\boldsymbol\alpha = \boldsymbol\Sigma^{-1}\mathbf c`, :math:`\boldsymbol\Sigma^{-1}` and
:math:`\mathbf K^{-1}` from the Cholesky factors:

.. math::
    \partial_{\mathbf S} = \boldsymbol\Sigma^{-1},\ \partial_{\mathbf K} = \boldsymbol\Sigma^{-1} - \mathbf K^{-1};\quad
    \partial_{\mathbf c} = 2\boldsymbol\alpha,\ \partial_{\mathbf S} = \partial_{\mathbf K} = -\boldsymbol\alpha\boldsymbol\alpha^\top;\quad
    \partial_{\mathbf S} = \mathbf K^{-1},\ \partial_{\mathbf K} = -\mathbf K^{-1}\mathbf S\mathbf K^{-1}.

Autograd through two Cholesky factorisations, two solves and the log-determinants records some
sixty small operations per M-step; this is a dozen, which is what the step's overhead is at
P = 50.
"""

from __future__ import annotations

import torch

from .._linalg import psd_cholesky

__all__ = ["collapsed_core"]


def collapsed_core(k_uu: torch.Tensor, stat: torch.Tensor, targets: torch.Tensor,
                   jitter: float) -> torch.Tensor:
    r"""``[log-det ratio, quadratic form, trace]`` (a ``[3]`` tensor) for ``k_uu`` ``[M, P, P]``,
    ``stat`` = S ``[M, P, P]`` and ``targets`` = c ``[M, P, D]``; ``jitter`` is added to
    ``k_uu``'s diagonal (raised by :func:`~cgp_gpytorch._linalg.psd_cholesky` if needed)."""
    return _CollapsedCore.apply(k_uu, stat, targets, jitter)


class _CollapsedCore(torch.autograd.Function):
    @staticmethod
    def forward(ctx, k_uu, stat, targets, jitter):
        chol_k = psd_cholesky(k_uu, jitter=jitter, what="The inducing-point covariance K_uu")
        # L Lᵀ rather than k_uu: if the factorisation had to add jitter, Σ must see the same jitter
        chol_s = psd_cholesky(chol_k @ chol_k.mT + stat, jitter=0.0, what="K_uu + K_uf B K_fu")
        # the values through triangular solves (an explicit inverse of an ill-conditioned K_uu
        # loses digits the E-step's monotonicity checks can see); the inverses for the backward
        v = torch.linalg.solve_triangular(chol_s, targets, upper=False)
        alpha = torch.linalg.solve_triangular(chol_s.mT, v, upper=True)
        log_det = 2.0 * (chol_s.diagonal(dim1=-2, dim2=-1).log().sum()
                         - chol_k.diagonal(dim1=-2, dim2=-1).log().sum())
        trace = torch.cholesky_solve(stat, chol_k).diagonal(dim1=-2, dim2=-1).sum()
        ctx.save_for_backward(stat, chol_k, chol_s, alpha)
        return torch.stack([log_det, v.square().sum(), trace])

    @staticmethod
    def backward(ctx, grad):
        stat, chol_k, chol_s, alpha = ctx.saved_tensors
        g_det, g_quad, g_trace = grad.unbind()
        k_inv = torch.cholesky_inverse(chol_k)
        sigma_inv = torch.cholesky_inverse(chol_s)
        outer = alpha @ alpha.mT
        g_stat = g_det * sigma_inv - g_quad * outer + g_trace * k_inv
        g_k = g_det * (sigma_inv - k_inv) - g_quad * outer - g_trace * (k_inv @ stat @ k_inv)
        return g_k, g_stat, (2.0 * g_quad) * alpha, None


def whitened_data_core(k_uu: torch.Tensor, stat: torch.Tensor, targets: torch.Tensor,
                       whitened_mean: torch.Tensor, whitened_chol: torch.Tensor,
                       jitter: float) -> torch.Tensor:
    r"""The uncollapsed data term's coupled parts for a fixed whitened q(f̄) (mean μ ``[M, P, D]``,
    covariance Cholesky C ``[M, P, P]``; constants): ``[residual, variance]`` (a ``[2]`` tensor),

    .. math::
        \big(-2\operatorname{tr}(\mathbf T^\top\mathbf c) + \operatorname{tr}(\mathbf T^\top\mathbf S\mathbf T),\ \
        \operatorname{tr}(\mathbf U^\top\mathbf S\mathbf U) - \operatorname{tr}(\mathbf K^{-1}\mathbf S)\big),
        \qquad \mathbf T = \mathbf L^{-\top}\boldsymbol\mu,\ \mathbf U = \mathbf L^{-\top}\mathbf C,\ \mathbf K = \mathbf L\mathbf L^\top,

    summed over components. Backward: :math:`\partial_{\mathbf c} = -2\mathbf T`,
    :math:`\partial_{\mathbf S} = \mathbf T\mathbf T^\top` and :math:`\mathbf U\mathbf U^\top - \mathbf K^{-1}`; the
    :math:`\mathbf K` gradient goes through the Cholesky factor (Murray 2016):
    :math:`\mathbf L^\top\bar{\mathbf L} = -\boldsymbol\mu(\mathbf L^{-1}\bar{\mathbf T})^\top - \mathbf C(\mathbf L^{-1}\bar{\mathbf U})^\top`
    with :math:`\bar{\mathbf T} = 2(\mathbf S\mathbf T - \mathbf c)`, :math:`\bar{\mathbf U} = 2\mathbf S\mathbf U`, then
    :math:`\bar{\mathbf K} = \tfrac12\mathbf L^{-\top}(\Phi + \Phi^\top)\mathbf L^{-1}`, Φ the lower
    triangle of :math:`\mathbf L^\top\bar{\mathbf L}` with its diagonal halved, plus
    :math:`\mathbf K^{-1}\mathbf S\mathbf K^{-1}` from the trace.
    """
    return _WhitenedDataCore.apply(k_uu, stat, targets, whitened_mean, whitened_chol, jitter)


class _WhitenedDataCore(torch.autograd.Function):
    @staticmethod
    def forward(ctx, k_uu, stat, targets, mean, chol_q, jitter):
        chol_k = psd_cholesky(k_uu, jitter=jitter, what="The inducing-point covariance K_uu")
        t = torch.linalg.solve_triangular(chol_k.mT, mean, upper=True)  # L⁻ᵀ μ  [M, P, D]
        u = torch.linalg.solve_triangular(chol_k.mT, chol_q, upper=True)  # L⁻ᵀ C  [M, P, P]
        st, su = stat @ t, stat @ u
        residual = (t * (st - 2.0 * targets)).sum()
        variance = (u * su).sum() - torch.cholesky_solve(stat, chol_k).diagonal(
            dim1=-2, dim2=-1).sum()
        ctx.save_for_backward(stat, targets, mean, chol_q, chol_k, t, u, st, su)
        return torch.stack([residual, variance])

    @staticmethod
    def backward(ctx, grad):
        stat, targets, mean, chol_q, chol_k, t, u, st, su = ctx.saved_tensors
        g_res, g_var = grad.unbind()
        k_inv = torch.cholesky_inverse(chol_k)
        g_stat = g_res * (t @ t.mT) + g_var * (u @ u.mT - k_inv)
        g_targets = (-2.0 * g_res) * t
        # K through L: T̄ and Ū, then Murray's Φ
        t_bar = torch.linalg.solve_triangular(chol_k, (2.0 * g_res) * (st - targets), upper=False)
        u_bar = torch.linalg.solve_triangular(chol_k, (2.0 * g_var) * su, upper=False)
        phi = -(mean @ t_bar.mT + chol_q @ u_bar.mT)
        phi = phi.tril()
        phi.diagonal(dim1=-2, dim2=-1).mul_(0.5)
        sym = phi + phi.mT
        half = torch.linalg.solve_triangular(chol_k.mT, sym, upper=True)  # L⁻ᵀ (Φ + Φᵀ)
        g_k = 0.5 * torch.linalg.solve_triangular(chol_k.mT, half.mT, upper=True).mT
        g_k = g_k + g_var * (k_inv @ stat @ k_inv)
        return g_k, g_stat, g_targets, None, None, None
