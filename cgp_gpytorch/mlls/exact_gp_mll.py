"""The exact GP log marginal likelihood of the GP policy and of NGGP as GPyTorch objects."""

from __future__ import annotations

import torch
from gpytorch.distributions import MultivariateNormal
from gpytorch.mlls import ExactMarginalLogLikelihood, MarginalLogLikelihood

__all__ = ["ExactGPMarginalLogLikelihood", "NGGPMarginalLogLikelihood"]


class ExactGPMarginalLogLikelihood(ExactMarginalLogLikelihood):
    r""":math:`\frac1N\sum_d\log\mathcal N(\mathbf y_d\mid\mathbf 0,\mathbf K_d+\sigma_d^2\mathbf I)`
    of the D independent GPs of a ``cg.ExactGPPolicy``: GPyTorch's
    :class:`gpytorch.mlls.ExactMarginalLogLikelihood` summed over the batch of D GPs, called
    the same way: ``mll(model(train_x), train_y)`` in training mode, where ``model(train_x)`` is
    the GPs' prior at the training inputs (batch ``[D]``, event ``[N]``) and ``train_y``
    ``[N, D]`` is in user units (standardised here; the value is that of the standardised
    targets).

    It equals ``gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)(
    model(*model.train_inputs), model.train_targets).sum()`` on the model (a
    ``gpytorch.models.ExactGP``), with the log-determinant and solve through the Cholesky factor
    at every N (see :meth:`~cgp_gpytorch.models._exact_core.ExactGPMethods.log_marginal`, which
    also gives the closed-form gradients that ``cg.settings.fused_exact_gp`` switches).

    :param likelihood: the model's :class:`~cgp_gpytorch.likelihoods.PolicyGaussianLikelihood`.
    :param model: a ``cg.ExactGPPolicy``.
    """

    def gaussian_likelihood(self):
        return self.likelihood

    def forward(self, function_dist: MultivariateNormal, target: torch.Tensor, *args,
                **kwargs) -> torch.Tensor:
        if not isinstance(function_dist, MultivariateNormal):
            raise TypeError("`function_dist` must be the GP prior model(train_x) (a MultivariateNormal, "
                            f"model in training mode), got {type(function_dist).__name__}.")
        gaussian = self.gaussian_likelihood()
        y_std = gaussian.output_transform(target)
        value = self.model.log_marginal(y_std, prior=function_dist)
        return value / y_std.shape[0]


class NGGPMarginalLogLikelihood(MarginalLogLikelihood):
    r"""NGGP's objective per data point (paper, Eq. 8):

    .. math::
        \frac1N\Big[\sum_d\log\mathcal N(\mathbf L_d\mid 0, \mathbf K_d + \sigma_d^2\mathbf I)
        + \sum_n\log\Big|\det\frac{\partial\mathbf l_n}{\partial\mathbf y_n}\Big|\Big]
        \;-\; \lambda\,\mathcal R_\text{RNODE},\qquad \mathbf L = \phi^{-1}(\mathbf Y; h(\mathbf X)),

    the exact GP marginal likelihood of the latents that the model's
    :class:`~cgp_gpytorch.likelihoods.FlowLikelihood` moves the training actions to, with the
    log-determinant. Called as ``mll(model(train_x), train_y)`` in training mode.

    :param likelihood: the model's :class:`~cgp_gpytorch.likelihoods.FlowLikelihood`.
    :param model: a ``cg.NGGP``.
    """

    def gaussian_likelihood(self):
        return self.likelihood.base

    def forward(self, function_dist, target, *args, **kwargs):
        if not isinstance(function_dist, MultivariateNormal):
            raise TypeError("`function_dist` must be the GP prior model(train_x) (a MultivariateNormal, "
                            f"model in training mode), got {type(function_dist).__name__}.")
        y_std = self.gaussian_likelihood().output_transform(target)
        latents, logdet = self.likelihood.latents(y_std, self.model.train_x)
        value = self.model.gp.log_marginal(latents, prior=function_dist)
        n = y_std.shape[0]
        return (value + logdet.sum() - n * self.likelihood.regularization()) / n
