"""Exact GP regression of D outputs: the ``gpytorch.models.ExactGP`` machinery shared by
``ExactGPPolicy`` (itself an ``ExactGP``) and ``NGGP`` (which holds one, ``model.gp``)."""

from __future__ import annotations

from contextlib import contextmanager

import gpytorch
import torch
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.models import ExactGP
from linear_operator.operators import DiagLinearOperator

from .. import settings
from ..mlls.exact import exact_log_marginal, rbf_log_marginal
from ._kernels import model_kernel

__all__ = ["ExactGPMethods", "ExactGPCore", "cholesky_everywhere"]


@contextmanager
def cholesky_everywhere():
    """``gpytorch.settings.max_cholesky_size`` raised above any training-set size: GPyTorch's
    solves, log-determinants and predictions go through the Cholesky factor (exact) instead of
    CG / Lanczos, which GPyTorch uses above its default size (800)."""
    with gpytorch.settings.max_cholesky_size(2**62):
        yield


class ExactGPMethods:
    r"""What an exact GP of D independent zero-mean outputs (batch ``[D]``) computes, mixed into
    a :class:`gpytorch.models.ExactGP` that has ``covar_module`` (batch ``[D]`` or ``[]``),
    ``likelihood`` (a :class:`~cgp_gpytorch.likelihoods.PolicyGaussianLikelihood`, noise ``[D]``
    or one shared), ``num_outputs`` and :meth:`_kernel_train_inputs` (the standardised training
    inputs ``[N, Dx]``).

    Its settings, as in GPyTorch:

    * ``gpytorch.settings.cholesky_jitter``: a factorisation of :math:`\mathbf K+\sigma^2\mathbf I`
      that fails is retried with this jitter on the diagonal, ten times more at each further try
      (GPyTorch's ``psd_safe_cholesky`` rule, on the fused path too).
    * ``gpytorch.settings.fast_pred_var``: the posterior variances come from GPyTorch's LOVE
      cache (the inverse root of :math:`\mathbf K+\sigma^2\mathbf I`, built by the first call and
      reused until ``train()``, :meth:`clear_cache` or ``set_train_data``); GPyTorch computes
      that root by Cholesky up to ``gpytorch.settings.max_cholesky_size`` and by Lanczos (rank
      ``gpytorch.settings.max_root_decomposition_size``) above it. The posterior means are the
      Cholesky solve in both cases; without the setting every call solves against the
      Cholesky factor.
    """

    def _kernel_train_inputs(self) -> torch.Tensor:
        raise NotImplementedError

    def _prior(self, x: torch.Tensor) -> MultivariateNormal:
        """p(f(x)) of the D zero-mean GPs at standardised inputs ``[n, Dx]``: batch ``[D]``, event
        ``[n]``; the covariance is GPyTorch's lazily evaluated kernel."""
        xs = x.expand(self.num_outputs, *x.shape[-2:])
        mean = torch.zeros(xs.shape[:-1], dtype=x.dtype, device=x.device)
        return MultivariateNormal(mean, self.covar_module(xs))

    def log_marginal(self, targets: torch.Tensor,
                     prior: MultivariateNormal | None = None) -> torch.Tensor:
        r""":math:`\sum_d\log\mathcal N(\mathbf t_d\mid 0,\mathbf K_d+\sigma_d^2\mathbf I)` (a
        scalar) of standardised ``targets`` ``[N, D]`` at the training inputs; ``prior``: the
        prior at the training inputs if already built.

        With ``cg.settings.fused_exact_gp(False)`` this is GPyTorch's
        ``likelihood(prior).log_prob(targets.mT).sum()`` with Cholesky forced (the value of
        :class:`gpytorch.mlls.ExactMarginalLogLikelihood` times N). With it on (the default) the
        same value and gradients come from the Cholesky factor in closed form: the default
        scaled-RBF kernel through :func:`~cgp_gpytorch.mlls.rbf_log_marginal` (kernel gradients
        fused), any other kernel through :func:`~cgp_gpytorch.mlls.exact_log_marginal` on
        GPyTorch's kernel matrix (``tasks/benchmarks/exact_gp_bench.py`` times the three)."""
        x = self._kernel_train_inputs()
        noise = self.likelihood.noise
        if settings.fused_exact_gp.value() and not x.requires_grad:
            if self._default_kernel():
                rbf = self.covar_module.base_kernel
                return rbf_log_marginal(x, rbf.lengthscale, self.covar_module.outputscale, noise,
                                        targets.mT)
            prior = self._prior(x) if prior is None else prior
            return exact_log_marginal(prior.lazy_covariance_matrix.to_dense(), targets.mT, noise)
        prior = self._prior(x) if prior is None else prior
        with cholesky_everywhere():
            return self.likelihood(prior).log_prob(targets.mT).sum()

    def _default_kernel(self) -> bool:
        """Whether the kernel is still the default scaled RBF on every input dimension (batch
        ``[D]``: for a ``ScaleKernel`` of an ``RBFKernel`` GPyTorch's ``batch_shape`` is the
        broadcast of the two kernels' own ``_batch_shape``, read here without its module walk)."""
        kernel = self.covar_module
        if type(kernel) is not ScaleKernel or type(kernel.base_kernel) is not RBFKernel:
            return False
        batch = torch.Size([self.num_outputs])
        return (kernel._batch_shape == batch and kernel.base_kernel._batch_shape == batch
                and kernel.active_dims is None and kernel.base_kernel.active_dims is None)

    def clear_cache(self) -> None:
        """Forget GPyTorch's prediction strategy and its caches (after the hyperparameters or the
        data changed)."""
        self._clear_cache()

    def _exact_posterior(self, x: torch.Tensor) -> MultivariateNormal:
        """GPyTorch's ``ExactGP`` posterior at ``x`` (what the model's ``forward`` takes), its
        means by Cholesky and, under ``gpytorch.settings.fast_pred_var``, its variances from LOVE's
        cache (see the class docstring). Evaluation mode only."""
        if self.training:
            raise RuntimeError("the posterior needs the model in evaluation mode (model.eval()).")
        with gpytorch.settings.debug(False):  # predicting at the training inputs is fine
            if not gpytorch.settings.fast_pred_var.on():
                with cholesky_everywhere():
                    return ExactGP.__call__(self, x)
            # the prediction strategy and its mean cache (K + σ²I)⁻¹y by Cholesky first; LOVE's
            # root of K + σ²I is then GPyTorch's choice (Cholesky or Lanczos by size)
            with cholesky_everywhere(), gpytorch.settings.skip_posterior_variances(True):
                ExactGP.__call__(self, x[..., :1, :])
            return ExactGP.__call__(self, x)


class ExactGPCore(ExactGPMethods, ExactGP):
    r"""D independent zero-mean GPs (one kernel each, batch ``[D]``) for targets ``[N, D]`` on
    standardised inputs, as a :class:`gpytorch.models.ExactGP` (NGGP's ``model.gp``).

    ``train_inputs`` is ``(x,)`` with the standardised inputs ``x`` ``[N, Dx]`` (shared by the
    D GPs), ``train_targets`` the targets ``[D, N]``, ``likelihood`` the owning model's
    batch-``[D]`` Gaussian likelihood (:class:`~cgp_gpytorch.likelihoods.PolicyGaussianLikelihood`,
    the same module). :meth:`forward` is the prior (zero mean, the kernel on batch ``[D]``);
    calling the core follows ``ExactGP``: the prior in training mode, the posterior given the
    training data in evaluation mode (its test-independent caches kept by GPyTorch's prediction
    strategy until ``train()``, :meth:`clear_cache` or ``set_train_data``).
    :math:`\sum_d\log\mathcal N(\mathbf t_d\mid 0,\mathbf K_d+\sigma_d^2\mathbf I)` is
    ``gpytorch.mlls.ExactMarginalLogLikelihood(core.likelihood, core)(core(*core.train_inputs),
    core.train_targets).sum()`` times N.

    :param train_inputs: standardised inputs ``[N, Dx]``.
    :param train_targets: targets ``[D, N]``.
    :param likelihood: the Gaussian likelihood (noise ``[D]`` or one shared).
    :param kernel: a GPyTorch kernel with batch ``[]`` or ``[D]`` (see
        :func:`~cgp_gpytorch.models._kernels.model_kernel`), or ``None``: the scaled RBF per output.
    """

    def __init__(self, train_inputs: torch.Tensor, train_targets: torch.Tensor, likelihood, *,
                 lengthscale: float, outputscale: float, kernel=None):
        super().__init__(train_inputs, train_targets, likelihood)
        num_outputs = train_targets.shape[0]
        self.covar_module = model_kernel(kernel, train_inputs.shape[-1], torch.Size([num_outputs]),
                                         lengthscale=lengthscale, outputscale=outputscale,
                                         dtype=train_inputs.dtype, what="output dimension")
        self.num_outputs = num_outputs
        self.register_load_state_dict_pre_hook(_shared_likelihood_keys)

    def _kernel_train_inputs(self) -> torch.Tensor:
        return self.train_inputs[0]

    def forward(self, x: torch.Tensor) -> MultivariateNormal:
        """p(f(x)) of the D zero-mean GPs at standardised inputs ``[n, Dx]``: batch ``[D]``, event
        ``[n]``."""
        return self._prior(x)

    def posterior(self, x: torch.Tensor) -> MultivariateNormal:
        """q(f(x)) given the training data (GPyTorch's exact prediction, see
        :class:`ExactGPMethods`): batch ``[D]``, event ``[n]``, with the marginal variances on a
        diagonal covariance. Evaluation mode only."""
        out = self._exact_posterior(x)
        with gpytorch.settings.debug(False):
            mean, var = out.mean, out.variance
        return MultivariateNormal(mean, DiagLinearOperator(var.clamp_min(1e-12)))


def _shared_likelihood_keys(core, state_dict, prefix, *args) -> None:
    """Load hook: a state dict with the likelihood only under the owning model's key (no
    ``<prefix>likelihood.*`` entries) gets the likelihood's own current entries there; the owning
    model's entries, loaded into the same module, set its values."""
    for key, value in core.likelihood.state_dict().items():
        state_dict.setdefault(prefix + "likelihood." + key, value)
