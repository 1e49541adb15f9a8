"""Non-Gaussian GP (Sendera et al. 2021): an exact unimodal GP base pushed through the cCNF."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from gpytorch.distributions import MultivariateNormal

from .._validation import check_positive_float
from ..likelihoods import FlowLikelihood, PolicyGaussianLikelihood
from ..presets import PAPER_FLOW, PAPER_NGGP_SCHEDULE, USER_FLOW
from ._exact_core import ExactGPCore
from ._flow_head import FlowHead, flow_arguments
from ._kernels import checked_kernel
from .base import PolicyModel

__all__ = ["NGGP"]


class NGGP(PolicyModel):
    r"""NGGP policy: latents :math:`\mathbf L = \phi^{-1}(\mathbf Y; h(\mathbf X))` follow an exact GP.

    Trained by Adam on the exact log-likelihood of the data (paper, Eq. 8)

    .. math::
        \log p(\mathbf Y\mid\mathbf X) = \sum_d\log\mathcal N(\mathbf L_d\mid 0, \mathbf K_d + \sigma_d^2\mathbf I)
        + \sum_n\log\Big|\det\frac{\partial\mathbf l_n}{\partial\mathbf y_n}\Big|
        \;(-\; N\lambda\,\mathcal R_\text{RNODE}),

    ``cg.fit(model, schedule="paper")`` runs the paper's ball-shooting schedule (5000 steps, lr
    2e-3 × 0.9 every 500).
    The predictive is the GP predictive at :math:`\mathbf x_*` conditioned on the training latents,
    pushed through the flow (a :class:`~cgp_gpytorch.distributions.FlowMixture`). The objective is
    :class:`cgp_gpytorch.mlls.NGGPMarginalLogLikelihood` (``model.mll``); as in a GPyTorch
    ``ExactGP``, ``model(x)`` is the latent GP's prior in training mode and its posterior in
    evaluation mode.

    :param train_x: states ``[N, Dx]``.
    :param train_y: actions ``[N, D]``.
    :param lengthscale: initial lengthscale (paper: θ = 0.5).
    :param outputscale: initial signal variance.
    :param noise_std: initial noise σ of the latents (standardised units).
    :param condition: the condition extractor h (default identity; see ``FlowHead``).
    :param hidden_dims: the dynamics net's hidden widths (default 3 × 64,
        :data:`cgp_gpytorch.presets.USER_FLOW`; paper: 3 × 256, :meth:`paper`).
    :param activation: the dynamics net's activation (default SiLU).
    :param rtol: the ODE solver's relative tolerance (dopri5; default 1e-4, paper: 1e-5).
    :param atol: its absolute tolerance (default 1e-4, paper: 1e-5).
    :param max_num_steps: its step limit (default 10 000). ``method`` must be ``"dopri5"`` and ``step_size`` None
        (see :class:`~cgp_gpytorch.flows.ConditionalODEFlow`).
    :param trace: ``"auto"`` (exact for D ≤ 4), ``"exact"`` or ``"hutchinson"``.
    :param adjoint: must be False (the flow backpropagates through the solver).
    :param rnode: RNODE regularisation weight λ (float) or an ``RNODE``; ``None`` for none.
    :param flow_dtype: dtype of the flow network (default float32).
    :param kernel: any :class:`gpytorch.kernels.Kernel` of the latent GP (batch ``[D]`` or
        ``[]``; see :class:`~cgp_gpytorch.ExactGPPolicy`); ``None``: the scaled RBF per output.
    """

    training_procedure = "mle"
    fit_defaults = PAPER_NGGP_SCHEDULE

    def __init__(self, train_x, train_y, *, lengthscale: float = 0.5, outputscale: float = 1.0,
                 noise_std: float = 0.1, condition=None,
                 hidden_dims: Sequence[int] = USER_FLOW["hidden_dims"], activation="silu",
                 method: str = "dopri5", rtol: float = USER_FLOW["rtol"],
                 atol: float = USER_FLOW["atol"],
                 trace: str = "auto", adjoint: bool = False, rnode=None,
                 max_num_steps: int = 10_000, step_size: float | None = None,
                 flow_dtype: torch.dtype = torch.float32, kernel=None, **kwargs):
        super().__init__(train_x, train_y, **kwargs)
        kernel = checked_kernel(kernel)
        lengthscale = check_positive_float("lengthscale", lengthscale)
        outputscale = check_positive_float("outputscale", outputscale)
        noise_std = check_positive_float("noise_std", noise_std)
        flow_kwargs = flow_arguments(hidden_dims, activation, method, rtol, atol, trace, adjoint,
                                     rnode, max_num_steps, step_size)
        self._remember(lengthscale=lengthscale, outputscale=outputscale, noise_std=noise_std,
                       condition=condition, flow_dtype=flow_dtype, hidden_dims=hidden_dims,
                       activation=activation, method=method, rtol=rtol, atol=atol, trace=trace,
                       adjoint=adjoint, rnode=rnode, max_num_steps=max_num_steps,
                       step_size=step_size, kernel=kernel)
        with self._seeded():  # the flow's initial weights
            gaussian = PolicyGaussianLikelihood(self.y_transform, noise_std=noise_std,
                                                num_noises=self.num_outputs)
            self.gp = ExactGPCore(self.train_inputs, self.train_targets.mT.contiguous(), gaussian,
                                  lengthscale=lengthscale, outputscale=outputscale, kernel=kernel)
            self.gaussian = gaussian
            self.head = FlowHead(self.train_x, self.num_outputs, condition, flow_dtype=flow_dtype,
                                 **flow_kwargs)
        self.likelihood = FlowLikelihood(self.gaussian, self.head)
        self.gp.to(device=self.device, dtype=self.dtype)
        self.gaussian.to(device=self.device, dtype=self.dtype)
        self.head.to(device=self.device)
        self.register_buffer("train_latents", torch.zeros_like(self.train_y))
        self._cache_latents()  # an untrained model predicts too

    @property
    def covar_module(self):
        """The latent GP's kernel (batch ``[D]``, or ``[]`` when shared), on standardised inputs."""
        return self.gp.covar_module

    def forward(self, x: torch.Tensor) -> MultivariateNormal:
        """The latent GP's prior p(f(x)) at standardised inputs ``[n, Dx]``: batch ``[D]``, event
        ``[n]``."""
        return self.gp.forward(x)

    def latent(self, x: torch.Tensor) -> MultivariateNormal:
        """At standardised inputs, batch ``[D]``, event ``[n]``: in evaluation mode the posterior
        given the training latents, in training mode the prior (GPyTorch's ``ExactGP``)."""
        if self.training:
            return self.forward(x)
        return self.gp.posterior(x)

    def _training_output(self, x: torch.Tensor) -> MultivariateNormal:
        return self.forward(self.x_transform(x))  # the prior, whatever the mode

    def _make_mll(self):
        from ..mlls import NGGPMarginalLogLikelihood

        return NGGPMarginalLogLikelihood(self.likelihood, self)

    @torch.no_grad()
    def _cache_latents(self) -> None:
        """Cache the training latents L = φ⁻¹(Y) that the GP predictive conditions on."""
        latents, _ = self.head.inverse(self.train_targets, self.train_x)
        self.train_latents.copy_(latents)
        self._after_state_change()

    def _end_of_training(self) -> None:
        """The latents of the trained flow."""
        self._cache_latents()

    def round_extras(self) -> dict:
        return self.head.take_nfe()

    def _after_state_change(self) -> None:
        self.gp.set_train_data(self.train_inputs, self.train_latents.mT.contiguous(), strict=False)

    @classmethod
    def paper(cls, train_x, train_y, **kwargs) -> NGGP:
        """NGGP with the paper's cCNF (:data:`cgp_gpytorch.presets.PAPER_FLOW`: 3 × 256 SiLU,
        dopri5 at 1e-5) and θ = 0.5; ``kwargs`` override it. Train it with ``schedule="paper"``."""
        return cls(train_x, train_y, **{"lengthscale": 0.5, **PAPER_FLOW, **kwargs})
