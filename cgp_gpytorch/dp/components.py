r"""The T sparse GPs of the Dirichlet-process OMGP, with their whitened variational q(u).

Component t has its own scaled-RBF kernel :math:`k_t`, inducing inputs :math:`\bar X_t`
``[P, Dx]`` and, per output d, a whitened inducing vector :math:`\mathbf u_{td}\sim\mathcal N(0,\mathbf I)`
with :math:`\bar{\mathbf f}_{td} = \mathbf L_t\mathbf u_{td}`, :math:`\mathbf L_t\mathbf L_t^\top = \mathbf K^{(t)}_{\bar X\bar X}`,
and variational :math:`q(\mathbf u_{td}) = \mathcal N(\mathbf m_{td}, \mathbf S_{td})`,
:math:`\mathbf S_{td} = \mathbf C_{td}\mathbf C_{td}^\top`. With
:math:`\tilde{\mathbf A}_t = \mathbf L_t^{-1}\mathbf K^{(t)}_{\bar X X}` and
:math:`\lambda_{tn} = k_t(\mathbf x_n,\mathbf x_n) - \|\tilde{\mathbf a}_{tn}\|^2`,

.. math::
    q(f_{td}(\mathbf x_n)) = \mathcal N\big(\tilde{\mathbf a}_{tn}^\top\mathbf m_{td},\;
        \|\mathbf C_{td}^\top\tilde{\mathbf a}_{tn}\|^2 + \lambda_{tn}\big),\qquad
    p(f_{td}(\mathbf x_n)\mid\mathbf u_{td}) = \mathcal N(\tilde{\mathbf a}_{tn}^\top\mathbf u_{td},\lambda_{tn}).
"""

from __future__ import annotations

import torch
from gpytorch.distributions import MultivariateNormal
from gpytorch.means import ZeroMean
from gpytorch.models import ApproximateGP
from gpytorch.variational import CholeskyVariationalDistribution, VariationalStrategy

from .. import settings
from ..models._kernels import default_kernel
from ..variational import _omgp_math as om
from ..variational._prediction_cache import InducingCholeskyCache

__all__ = ["DPComponents"]


class DPComponents(ApproximateGP):
    """T sparse GPs batched over ``[D, T]`` (the D outputs of a component share its kernel).

    ``components(x)`` returns q(f(x)), a :class:`~gpytorch.distributions.MultivariateNormal` with
    batch ``[D, T]`` and event ``[n]`` (GPyTorch's whitened :class:`VariationalStrategy`).

    :param inducing_points: ``[T, P, Dx]`` standardised inducing inputs.
    :param num_outputs: D.
    """

    def __init__(self, inducing_points: torch.Tensor, num_outputs: int, *, lengthscale: float,
                 outputscale: float, learn_inducing_locations: bool, jitter: float | None):
        num_components, num_inducing = inducing_points.shape[:2]
        dtype = inducing_points.dtype
        self.jitter = float(jitter) if jitter is not None else settings.cholesky_jitter.for_dtype(dtype)
        variational = CholeskyVariationalDistribution(
            num_inducing, batch_shape=torch.Size([num_outputs, num_components]))
        strategy = VariationalStrategy(self, inducing_points.clone(), variational,
                                       learn_inducing_locations=learn_inducing_locations,
                                       jitter_val=self.jitter)
        super().__init__(strategy)
        batch = torch.Size([num_components])
        self.mean_module = ZeroMean(batch_shape=batch)
        self.covar_module = default_kernel(inducing_points.shape[-1], batch, lengthscale=lengthscale,
                                           outputscale=outputscale, dtype=dtype)
        self._prediction_cholesky = InducingCholeskyCache()

    def forward(self, x: torch.Tensor) -> MultivariateNormal:
        return MultivariateNormal(self.mean_module(x), self.covar_module(x))

    # ------------------------------------------------------------------ pieces of the bound
    @property
    def base_strategy(self) -> VariationalStrategy:
        """The GPyTorch strategy (named so that ``cg.fit`` can raise its jitter on a failed Cholesky)."""
        return self.variational_strategy

    @property
    def inducing_points(self) -> torch.Tensor:
        """``[T, P, Dx]``"""
        return self.variational_strategy.inducing_points

    @property
    def num_components(self) -> int:
        return self.inducing_points.shape[0]

    @property
    def whitened_mean(self) -> torch.Tensor:
        """:math:`\\mathbf m` ``[D, T, P]``."""
        return self.variational_strategy._variational_distribution.variational_mean

    @property
    def whitened_chol(self) -> torch.Tensor:
        """:math:`\\mathbf C` (lower triangular) ``[D, T, P, P]``."""
        return self.variational_strategy._variational_distribution.chol_variational_covar.tril()

    def kernel_terms(self, x: torch.Tensor) -> om.KernelTerms:
        """:math:`\\mathbf L_t`, :math:`\\tilde{\\mathbf A}_t` ``[T, P, n]`` and :math:`\\lambda` ``[T, n]`` at ``x`` ``[n, Dx]``
        (without gradient recording, :math:`\\mathbf L_t` is reused while the kernel and the inducing
        inputs are unchanged: :mod:`cgp_gpytorch.variational._prediction_cache`)."""
        chol = None
        if not torch.is_grad_enabled():
            chol = self._prediction_cholesky(self.covar_module, self.inducing_points, self.jitter)
        return om.kernel_terms(self.covar_module, self.inducing_points, x, self.jitter, chol)

    def marginals(self, kt: om.KernelTerms) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance of q(f) at the points of ``kt``: both ``[T, n, D]``."""
        mean = torch.einsum("tpn,dtp->tnd", kt.a, self.whitened_mean)
        var = (self.whitened_chol.mT @ kt.a).square().sum(-2)  # [D, T, n]
        return mean, var.permute(1, 2, 0) + kt.lam.unsqueeze(-1)

    def kl_divergence(self) -> torch.Tensor:
        r""":math:`\sum_{t,d}\mathrm{KL}(\mathcal N(\mathbf m_{td},\mathbf S_{td})\,\|\,\mathcal N(0,\mathbf I))` (a scalar)."""
        mean, chol = self.whitened_mean, self.whitened_chol
        p = mean.shape[-1]
        log_det = 2 * chol.diagonal(dim1=-2, dim2=-1).abs().log().sum(-1)
        trace = chol.square().sum((-2, -1))
        return 0.5 * (trace + mean.square().sum(-1) - p - log_det).sum()

    @torch.no_grad()
    def set_whitened(self, mean: torch.Tensor, chol: torch.Tensor) -> None:
        """Write q(u): mean ``[D, T, P]`` and Cholesky factor ``[D, T, P, P]`` (or broadcastable)."""
        vd = self.variational_strategy._variational_distribution
        vd.variational_mean.copy_(mean.expand_as(vd.variational_mean))
        vd.chol_variational_covar.copy_(chol.expand_as(vd.chol_variational_covar))
        self.variational_strategy.variational_params_initialized.fill_(1)
        self.clear_cache()

    def clear_cache(self) -> None:
        self.variational_strategy._clear_cache()
