"""The exact GP policy baseline (unimodal)."""

from __future__ import annotations

import torch
from gpytorch.distributions import MultivariateNormal
from gpytorch.models import ExactGP

from .. import settings
from .._validation import check_positive_float
from ..likelihoods import PolicyGaussianLikelihood
from ..presets import PAPER_EXACT_GP_SCHEDULE
from ._exact_core import ExactGPMethods
from ._kernels import checked_kernel, model_kernel
from .base import PolicyModel

__all__ = ["ExactGPPolicy"]


class ExactGPPolicy(PolicyModel, ExactGPMethods, ExactGP):
    r"""Exact GP regression of each action dimension on the state (one kernel and noise per
    output), a :class:`gpytorch.models.ExactGP` with a batch of D GPs.

    The predictive is a single Gaussian per state (a :class:`~cgp_gpytorch.distributions.GaussianMixture`
    with one component), so it averages the modes of a multimodal expert. Trained by maximising
    the log marginal likelihood :math:`\sum_d\log\mathcal N(\mathbf y_d\mid 0,\mathbf K_d+\sigma_d^2\mathbf I)`
    of the standardised actions with Adam (:class:`cgp_gpytorch.mlls.ExactGPMarginalLogLikelihood`,
    ``model.mll``).

    As an ``ExactGP``:

    * ``model.train_inputs`` is ``(train_x,)``, the states ``[N, Dx]`` in the user's units (what
      ``model(x)`` takes; :meth:`forward` standardises them with ``model.x_transform``);
    * ``model.train_targets`` is ``[D, N]``, the actions standardised by ``model.y_transform``
      (``y_transform(train_y).mT``, the units of the GPs and of the likelihood's noise);
    * ``model.likelihood`` is the Gaussian likelihood (a
      :class:`~cgp_gpytorch.likelihoods.PolicyGaussianLikelihood`, noise ``[D]``);
    * ``model(x)`` is, as for every ``ExactGP``, the prior at ``x`` in training mode (``x`` must
      then be the training states) and the posterior given the training data in evaluation mode
      (batch ``[D]``, event ``[n]``);
    * ``model.set_train_data(inputs, targets, strict=...)`` replaces ``train_inputs`` /
      ``train_targets`` in those units (not ``train_x`` / ``train_y``, which the model was
      built and standardised on).

    GPyTorch's training loop
    ``mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)``,
    ``loss = -mll(model(*model.train_inputs), model.train_targets).sum()`` is the loop of
    ``cg.fit`` (whose ``model.mll`` gives the same value, by GPyTorch's code or, with
    ``cg.settings.fused_exact_gp`` on, in closed form). Solves and predictions go through the
    Cholesky factor at every N (``gpytorch.settings.max_cholesky_size`` is raised inside
    ``predict``, ``model(x)`` and the objective; a hand-written loop above N = 800 sets it too,
    else GPyTorch switches to CG / Lanczos). ``gpytorch.settings.cholesky_jitter`` and
    ``gpytorch.settings.fast_pred_var`` apply as described in
    :class:`~cgp_gpytorch.models._exact_core.ExactGPMethods`.

    :param train_x: states ``[N, Dx]``.
    :param train_y: actions ``[N, D]``.
    :param lengthscale: initial RBF lengthscale (standardised units).
    :param outputscale: initial signal variance.
    :param noise_std: initial noise standard deviation (standardised units).
    :param kernel: any :class:`gpytorch.kernels.Kernel` on the standardised states, batch ``[D]``
        (one per output) or ``[]`` (shared); ``None``: the scaled RBF per output, initialised at
        ``lengthscale`` and ``outputscale``.
    :param kwargs: see :class:`~cgp_gpytorch.models.base.PolicyModel`.

    Example::

        >>> model = cg.ExactGPPolicy(train_x, train_y)
        >>> mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        >>> loss = -mll(model(*model.train_inputs), model.train_targets).sum()
    """

    training_procedure = "mle"
    fit_defaults = PAPER_EXACT_GP_SCHEDULE

    def __init__(self, train_x, train_y, *, lengthscale: float = 0.5, outputscale: float = 1.0,
                 noise_std: float = 0.1, kernel=None, **kwargs):
        super().__init__(train_x, train_y, **kwargs)  # PolicyModel's; ExactGP's state is set below
        lengthscale = check_positive_float("lengthscale", lengthscale)
        outputscale = check_positive_float("outputscale", outputscale)
        noise_std = check_positive_float("noise_std", noise_std)
        kernel = checked_kernel(kernel)
        self._remember(lengthscale=lengthscale, outputscale=outputscale, noise_std=noise_std,
                       kernel=kernel)
        self.likelihood = PolicyGaussianLikelihood(self.y_transform, noise_std=noise_std,
                                                   num_noises=self.num_outputs)
        self.covar_module = model_kernel(kernel, self.num_inputs, torch.Size([self.num_outputs]),
                                         lengthscale=lengthscale, outputscale=outputscale,
                                         dtype=self.dtype, what="output dimension")
        self.prediction_strategy = None
        self.set_train_data(*self._standardized_training_data(), strict=False)
        self.register_load_state_dict_pre_hook(_core_keys)
        self.to(device=self.device, dtype=self.dtype)

    # ------------------------------------------------------------ the ExactGP
    @property
    def train_inputs(self) -> tuple[torch.Tensor] | None:
        """``(x,)``: the training states ``[N, Dx]`` in the user's units (``ExactGP``'s)."""
        return self.__dict__.get("_train_inputs")

    @train_inputs.setter
    def train_inputs(self, value) -> None:
        object.__setattr__(self, "_train_inputs", value)

    @property
    def train_targets(self) -> torch.Tensor | None:
        """The standardised training actions ``[D, N]`` (``ExactGP``'s)."""
        return self.__dict__.get("_train_targets")

    @train_targets.setter
    def train_targets(self, value) -> None:
        object.__setattr__(self, "_train_targets", value)

    @property
    def gp(self) -> ExactGPPolicy:
        """The model itself (it is the ``ExactGP``)."""
        return self

    def _standardized_training_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.train_x, self.y_transform(self.train_y).mT.contiguous()

    def _kernel_train_inputs(self) -> torch.Tensor:
        return self.x_transform(self.train_inputs[0])

    def forward(self, x: torch.Tensor) -> MultivariateNormal:
        """The prior p(f(x)) at states ``x`` ``[n, Dx]`` in the user's units (standardised here):
        batch ``[D]``, event ``[n]``, zero mean, the kernel lazily evaluated."""
        return self._prior(self.x_transform(x))

    def __call__(self, x, *args, **kwargs) -> MultivariateNormal:
        """``ExactGP``'s call at states ``x`` ``[n, Dx]`` (user units, checked): the prior in
        training mode, the posterior in evaluation mode."""
        return self._latent_at(self._check_x(x), *args, **kwargs)

    def _latent_at(self, x: torch.Tensor, *args, **kwargs) -> MultivariateNormal:
        if self.training:
            return ExactGP.__call__(self, x, *args, **kwargs)
        return self._exact_posterior(x)

    def latent(self, x: torch.Tensor) -> MultivariateNormal:
        """``model(x)`` at standardised states ``x`` ``[n, Dx]``."""
        return self._latent_at(self.x_transform.inverse(x))

    def _training_output(self, x: torch.Tensor) -> MultivariateNormal:
        return self.forward(x)  # the prior, whatever the mode

    # ------------------------------------------------------------ training and state
    def objective(self, batch: torch.Tensor | None = None) -> torch.Tensor:
        """N · ``mll(model(train_x), train_y)``, the value :func:`cgp_gpytorch.fit` maximises
        (see :meth:`~cgp_gpytorch.models.base.PolicyModel.objective`). On the fused path of the
        default kernel (``cg.settings.fused_exact_gp`` on), which does not read the prior
        ``model(train_x)``, the value is :meth:`log_marginal` of the standardised actions without
        building that prior first: the same function, value and gradients."""
        if batch is None and settings.fused_exact_gp.value() and self._default_kernel():
            return self.log_marginal(self.y_transform(self.train_y))
        return super().objective(batch)

    def _make_mll(self):
        from ..mlls import ExactGPMarginalLogLikelihood

        return ExactGPMarginalLogLikelihood(self.likelihood, self)

    def _after_state_change(self) -> None:
        self.set_train_data(*self._standardized_training_data(), strict=False)


def _core_keys(model, state_dict, prefix, *args) -> None:
    """Load hook for state dicts of the layout with the GPs in a submodule ``gp``
    (``gp.covar_module.*`` and a copy of the likelihood under ``gp.likelihood.*``): the kernel's
    entries move to ``covar_module.*``; the likelihood's copy fills in ``likelihood.*`` where
    that is missing and is dropped."""
    for key in [k for k in state_dict if k.startswith(prefix + "gp.")]:
        value = state_dict.pop(key)
        rest = key[len(prefix) + len("gp."):]
        if rest.startswith("covar_module."):
            state_dict[prefix + rest] = value
        elif rest.startswith("likelihood."):
            state_dict.setdefault(prefix + rest, value)
        else:
            state_dict[key] = value  # not of that layout: reported as unexpected
