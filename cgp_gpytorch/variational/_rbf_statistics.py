r"""The whitened weighted cross-covariance statistics of the sparse OMGP bounds (collapsed and
mini-batch), fused for the default scaled RBF kernel, with a hand-written backward pass.

For one component m (batch ``[M]``), inducing inputs :math:`\bar{\mathbf x}_p` ``[P, Dx]``, data
:math:`\mathbf x_n` ``[N, Dx]``, weights :math:`w_n` ``[N]``, targets :math:`\mathbf y_n` ``[N, D]``
and the Cholesky factor :math:`\mathbf L` of :math:`\mathbf K_{\bar X\bar X}` (+ jitter):

.. math::
    K_{pn} = s\exp\!\big(-\tfrac12\textstyle\sum_d (\bar x_{pd} - x_{nd})^2/\ell_d^2\big),\quad
    \tilde{\mathbf A} = \mathbf L^{-1}\mathbf K,\quad
    \tilde{\mathbf S} = \tilde{\mathbf A}\,\mathrm{diag}(\mathbf w)\,\tilde{\mathbf A}^\top\ \ ``[P, P]``,\quad
    \tilde{\mathbf c} = \tilde{\mathbf A}\,\mathrm{diag}(\mathbf w)\,\mathbf Y\ \ ``[P, D]``.

Whitening K before the products, not the products after, is what keeps the bounds accurate
when :math:`\mathbf K_{\bar X\bar X}` is ill-conditioned (redundant inducing inputs, long
lengthscales): the unwhitened :math:`\mathbf S = \mathbf K\mathrm{diag}(\mathbf w)\mathbf K^\top`
keeps only :math:`\epsilon\lVert\mathbf S\rVert` of absolute accuracy, and every use of it goes
through :math:`\mathbf K_{\bar X\bar X}^{-1}`, which multiplies that error by the condition number
(at 50 inducing inputs on a line with lengthscale 4 the bound then moved by ~1e-3 and the
inducing inputs' gradient by more than its own size under a 1e-13 change of q(Z)).

These are the only places the ``[M, P, N]`` matrix enters the bound, and the M-step's cost is
passes over it. Autograd through :func:`~._omgp_math.scaled_rbf`, the triangular solve and two
products makes about twenty such passes per step (each elementwise op and its backward); here
the backward is, with :math:`[\mathbf G_S\,|\,\mathbf G_c]` the output gradients,

.. math::
    \bar{\mathbf A} = \big((\mathbf G_S + \mathbf G_S^\top)\,\tilde{\mathbf A} + \mathbf G_c\mathbf Y^\top\big)\,
    \mathrm{diag}(\mathbf w),\quad
    \frac{\partial J}{\partial\mathbf K} = \mathbf L^{-\top}\bar{\mathbf A},\quad
    \frac{\partial J}{\partial\mathbf L} = -\operatorname{tril}\Big(\frac{\partial J}{\partial\mathbf K}\,\tilde{\mathbf A}^\top\Big),\quad
    \mathbf E = \frac{\partial J}{\partial\mathbf K}\odot\mathbf K,

after which every kernel parameter's gradient is a reduction of :math:`\mathbf E` against
:math:`[\mathbf x, \mathbf x^{\odot 2}, 1]` (one more product):
:math:`\partial J/\partial\bar x_{pd} = (\sum_n E_{pn}x_{nd} - \bar x_{pd}\sum_n E_{pn})/\ell_d^2`,
:math:`\partial J/\partial\ell_d = \sum_{pn}E_{pn}(\bar x_{pd}-x_{nd})^2/\ell_d^3`,
:math:`\partial J/\partial s = \sum_{pn}E_{pn}/s`. The targets' gradient (the flow's latents in
CGP-Flow) is :math:`\sum_m \mathrm{diag}(\mathbf w)\tilde{\mathbf A}^\top\mathbf G_c`; the
factor's reaches :math:`\mathbf K_{\bar X\bar X}` through autograd's Cholesky backward.

Points a component does not own are skipped. After a few EM rounds most responsibilities
:math:`r_{nm}` of well-separated modes underflow to exactly zero (or below
:func:`~cgp_gpytorch._linalg.negligible`, which is flushed to zero anyway), and their columns of
:math:`\mathbf K` add exact zeros to S and c. So each component's statistics are taken over its
own points only, gathered to ``[M, N_max, ·]`` (N_max the largest count; the shorter rows are
padded with zero-weight points); the result is the same sum without its zero terms (up to
the order of summation), and the M-step's passes over the big block shrink by N / N_max. Not
done when the
weights need a gradient (∂S/∂w_n is not zero where w_n is), nor inside
``cg.settings.skip_unowned_points(False)``.
"""

from __future__ import annotations

import math

import torch

from .. import settings
from .._linalg import flush_negligible, negligible

__all__ = ["rbf_weighted_statistics"]


#: Skip zero-weight points only when the largest component keeps at most this share of them
#: (near N the gather costs about what it saves; the value is a guess, not tuned).
_COMPACT_BELOW = 0.8


def rbf_weighted_statistics(lengthscale: torch.Tensor, outputscale: torch.Tensor,
                            inducing_points: torch.Tensor, chol_uu: torch.Tensor, x: torch.Tensor,
                            weights: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""``(S̃ [M, P, P], c̃ [M, P, D])`` for ``lengthscale`` ``[M, 1, Dx]`` (or ``[M, 1, 1]``),
    ``outputscale`` ``[M]``, ``inducing_points`` ``[M, P, Dx]``, the lower factor ``chol_uu``
    ``[M, P, P]`` of their covariance, ``x`` ``[N, Dx]``, ``weights`` ``[M, N]`` and ``y``
    ``[N, D]``; differentiable in all of them (see the module docstring)."""
    order = _owned_points(weights)
    if order is not None:  # each component over its own points (only zero terms go)
        x, y = x[order], y[order]  # [M, N_max, Dx], [M, N_max, D]
        weights = weights.gather(-1, order)
    return _RBFWeightedStatistics.apply(lengthscale, outputscale, inducing_points, chol_uu, x,
                                        weights, y)


def _owned_points(weights: torch.Tensor) -> torch.Tensor | None:
    """``[M, N_max]`` indices of each component's points of non-negligible weight first (then
    zero-weight padding), or ``None`` when that would not save enough to pay for the gather,
    or when the weights need a gradient (∂S/∂w_n = k_n k_nᵀ is not zero where w_n is)."""
    if weights.requires_grad or not settings.skip_unowned_points.value():
        return None
    owned = weights.abs() >= negligible(weights.dtype)  # [M, N]
    n_max = int(owned.sum(-1).max())
    if n_max > _COMPACT_BELOW * weights.shape[-1]:
        return None
    # a stable sort keeps each part in data order
    return torch.argsort(owned.to(torch.int8), dim=-1, descending=True, stable=True)[:, :max(n_max, 1)]


def _cross_kernel_into(out, lengthscale, outputscale, z, x):
    """Write ``K`` ``[M, P, N]`` (the values of :func:`~._omgp_math.scaled_rbf`) into ``out``."""
    scale = lengthscale * math.sqrt(2.0)
    zs, xs = z / scale, x / scale  # [M, P, Dx], [M, N, Dx] (x shared [N, Dx] or per component)
    log_s = outputscale.log()[:, None, None]
    # K is floored at s·negligible: a product K_pn w_n K_qn of three tiny factors would be
    # subnormal, which costs a microcode assist per operation (see _linalg.negligible)
    max_half_sq = -math.log(negligible(z.dtype))
    if z.shape[-1] == 1:  # log K = log s - (z - x)² / 2ℓ²: four passes over the [M, P, N] block
        torch.sub(zs, xs.mT, out=out)
        out.clamp_(-math.sqrt(max_half_sq), math.sqrt(max_half_sq))
        torch.addcmul(log_s, out, out, value=-1.0, out=out)
    else:  # the expanded square, clamped like GPyTorch's sq_dist
        torch.baddbmm(zs.square().sum(-1, keepdim=True) + xs.square().sum(-1).unsqueeze(-2),
                      zs, xs.mT, alpha=-2.0, out=out)
        out.clamp_(0.0, max_half_sq).neg_().add_(log_s)
    return out.exp_()


class _RBFWeightedStatistics(torch.autograd.Function):
    @staticmethod
    def forward(ctx, lengthscale, outputscale, z, chol, x, weights, y):
        m, p, n, d = z.shape[0], z.shape[-2], x.shape[-2], y.shape[-1]
        k = _cross_kernel_into(torch.empty(m, p, n, dtype=z.dtype, device=z.device),
                               lengthscale, outputscale, z, x)
        # Ã and Yᵀ in one buffer, so that one product gives both statistics,
        # Ã diag(w) [Ã; Yᵀ]ᵀ = [S̃ | c̃], and one product the backward's ∂J/∂Ã
        a_aug = torch.empty(m, p + d, n, dtype=z.dtype, device=z.device)
        a_aug[:, p:].copy_(y.mT)
        # Ã = L⁻¹ K as a product with the [P, P] inverse: a GEMM is faster than the triangular
        # solve on [P, N] and as accurate for the tests' ill-conditioned K_uu
        chol_inv = torch.linalg.solve_triangular(
            chol, torch.eye(p, dtype=z.dtype, device=z.device).expand_as(chol), upper=False)
        torch.matmul(chol_inv, k, out=a_aug[:, :p])
        weights = flush_negligible(weights)
        aw = a_aug[:, :p] * weights.unsqueeze(-2)  # [M, P, N]
        sc = aw @ a_aug.mT  # [M, P, P + D]
        ctx.save_for_backward(lengthscale, outputscale, z, chol_inv, x, weights, y, k, a_aug, aw)
        return sc[..., :p], sc[..., p:]

    @staticmethod
    def backward(ctx, g_stat, g_c):
        lengthscale, outputscale, z, chol_inv, x, weights, y, k, a_aug, aw = ctx.saved_tensors
        need_ls, need_os, need_z, need_chol, need_x, need_w, need_y = ctx.needs_input_grad
        p = z.shape[-2]
        a = a_aug[..., :p, :]
        # (an unused output arrives as zeros: autograd materialises them for Functions)
        grads = [None] * 7
        if need_ls or need_os or need_z or need_chol or need_x:
            # ∂J/∂Ã = ((G_S + G_Sᵀ) Ã + G_c Yᵀ) diag(w), then ∂J/∂K = L⁻ᵀ ∂J/∂Ã
            g_a = torch.cat([g_stat + g_stat.mT, g_c], dim=-1) @ a_aug
            g_a.mul_(weights.unsqueeze(-2))  # (flushed in the forward)
            g_k = chol_inv.mT @ g_a
            if need_chol:
                grads[3] = -(g_k @ a.mT).tril()
            e = g_k.mul_(k)  # E = ∂J/∂K ⊙ K, in g_k's memory
            inv_sq = lengthscale.reciprocal().square()  # [M, 1, Dx]
            x_aug = torch.cat([x, x.square(), torch.ones_like(x[..., :1])], dim=-1)  # [(M,) N, 2Dx+1]
            red = e @ x_aug  # [M, P, 2Dx+1]
            dx = x.shape[-1]
            ex, ex2, erow = red[..., :dx], red[..., dx:2 * dx], red[..., 2 * dx:]
            if need_z:
                grads[2] = (ex - z * erow) * inv_sq
            if need_ls:
                sq = z.square() * erow - 2.0 * z * ex + ex2  # Σ_n E_pn (z_pd - x_nd)²
                grads[0] = (sq.sum(-2, keepdim=True) * inv_sq / lengthscale).sum_to_size(
                    lengthscale.shape)
            if need_os:
                grads[1] = erow.sum((-2, -1)) / outputscale
            if need_x:
                col = e.sum(-2).unsqueeze(-1)  # [M, N, 1]
                grads[4] = _reduce_shared((e.mT @ (z * inv_sq)) - x * col * inv_sq, x)
        if need_w:
            # ∂S̃/∂w_n = ã_n ã_nᵀ, ∂c̃/∂w_n = ã_n y_nᵀ
            grads[5] = (a * (torch.cat([g_stat, g_c], dim=-1) @ a_aug)).sum(-2)
        if need_y:
            grads[6] = _reduce_shared(aw.mT @ g_c, y)
        return tuple(grads)


def _reduce_shared(grad: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """A per-component gradient ``[M, N, ·]`` summed over M if ``value`` was shared ``[N, ·]``."""
    return grad.sum(0) if value.dim() == 2 else grad
