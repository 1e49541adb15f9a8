r"""The ``[P, P]`` algebra of the collapsed sparse OMGP bound, with a closed-form backward pass.

For one component (batch ``[M]``), with the whitened statistics of
:func:`~._omgp_math.weighted_statistics` already divided by the noise,
:math:`\tilde{\mathbf S} = \tilde{\mathbf A}\mathbf B\tilde{\mathbf A}^\top` ``[P, P]`` and
:math:`\tilde{\mathbf c} = \tilde{\mathbf A}\mathbf B\mathbf Y` ``[P, D]``
(:math:`\mathbf B = \mathrm{diag}(r/\sigma^2)`, :math:`\tilde{\mathbf A} = \mathbf L^{-1}\mathbf K_{\bar XX}`),
the parts of :math:`J^*` that couple them are, with :math:`\tilde{\mathbf Q} = \mathbf I + \tilde{\mathbf S}
= \mathbf R\mathbf R^\top`,

.. math::
    \big(\log|\tilde{\mathbf Q}|,\ \ \tilde{\mathbf c}^\top\tilde{\mathbf Q}^{-1}\tilde{\mathbf c},\ \
    \operatorname{tr}\tilde{\mathbf S}\big)

(summed over components and output columns; returned separately so that each is subtracted from
the data term it cancels against, as round-off needs when the noise is small). Their gradients,
with :math:`\boldsymbol\alpha = \tilde{\mathbf Q}^{-1}\tilde{\mathbf c}` and
:math:`\tilde{\mathbf Q}^{-1}` from the factor:

.. math::
    \partial_{\tilde{\mathbf S}} = \tilde{\mathbf Q}^{-1};\quad
    \partial_{\tilde{\mathbf c}} = 2\boldsymbol\alpha,\ \partial_{\tilde{\mathbf S}} = -\boldsymbol\alpha\boldsymbol\alpha^\top;\quad
    \partial_{\tilde{\mathbf S}} = \mathbf I.

Autograd through the Cholesky factorisation, the solve and the log-determinant records a dozen
small operations per M-step for what is three here, which is what the step's overhead is at
P = 50.
"""

from __future__ import annotations

import torch

from .._linalg import psd_cholesky

__all__ = ["collapsed_core"]


def collapsed_core(stat: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    r"""``[log|Q̃|, c̃ᵀQ̃⁻¹c̃, tr S̃]`` (a ``[3]`` tensor) for ``stat`` = S̃ ``[M, P, P]`` and
    ``targets`` = c̃ ``[M, P, D]``, Q̃ = I + S̃."""
    return _CollapsedCore.apply(stat, targets)


class _CollapsedCore(torch.autograd.Function):
    @staticmethod
    def forward(ctx, stat, targets):
        q = stat.clone()
        q.diagonal(dim1=-2, dim2=-1).add_(1.0)
        chol_q = psd_cholesky(q, jitter=0.0, what="The whitened posterior precision I + A B Aᵀ")
        v = torch.linalg.solve_triangular(chol_q, targets, upper=False)
        alpha = torch.linalg.solve_triangular(chol_q.mT, v, upper=True)
        log_det = 2.0 * chol_q.diagonal(dim1=-2, dim2=-1).log().sum()
        trace = stat.diagonal(dim1=-2, dim2=-1).sum()
        ctx.save_for_backward(chol_q, alpha)
        return torch.stack([log_det, v.square().sum(), trace])

    @staticmethod
    def backward(ctx, grad):
        chol_q, alpha = ctx.saved_tensors
        g_det, g_quad, g_trace = grad.unbind()
        g_stat = g_det * torch.cholesky_inverse(chol_q) - g_quad * (alpha @ alpha.mT)
        g_stat.diagonal(dim1=-2, dim2=-1).add_(g_trace)
        return g_stat, (2.0 * g_quad) * alpha
