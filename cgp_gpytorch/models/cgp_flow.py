"""Composite Gaussian Process Flows: a sparse OMGP base pushed through the cCNF (the paper's model)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from gpytorch.models import ApproximateGP

from .._validation import check_positive_float
from ..distributions import MixtureOfGPs
from ..likelihoods import FlowLikelihood
from ..presets import PAPER_CGP_FLOW, USER_FLOW
from ._flow_head import FlowHead, flow_arguments
from ._omgp_base import OMGPAssignments, OMGPBase
from .base import PolicyModel
from .omgp import EM_FIT_DEFAULTS, omgp_base_arguments

__all__ = ["CGPFlow"]


class CGPFlow(OMGPAssignments, PolicyModel, ApproximateGP):
    r"""CGP-Flow policy: latents :math:`\mathbf L = \phi^{-1}(\mathbf Y; h(\mathbf X))` follow a
    sparse OMGP with M components.

    Trained by the paper's Algorithm 1: an E-step (under ``no_grad``) sets q(f̄) and q(Z) in closed
    form on the current latents; an M-step runs Adam on

    .. math::
        J_L = J_\mathrm{base}(\mathbf L, q(Z)) + \sum_n\log\Big|\det\frac{\partial\mathbf l_n}{\partial\mathbf y_n}\Big|
        \;(-\; N\lambda\,\mathcal R_\text{RNODE})

    (the paper's :math:`J_\mathrm{base} - \sum_n\int\mathrm{Tr}`), with respect to kernel
    hyperparameters, noise, inducing inputs and flow weights; the base's learning rate is
    ``base_lr_ratio`` (paper: 10 %) of the flow's. The predictive is the OMGP's Gaussian mixture
    pushed through the flow (a :class:`~cgp_gpytorch.distributions.FlowMixture`).

    :param num_modes: M (paper, ball-shooting: 2), or ``"auto"``: the Dirichlet-process OMGP picks
        M on the training data. The flow starts at the identity, so the data are the latents of
        the first E-step; choosing on them (rather than after a flow warm-up) costs one DP fit,
        does not depend on a warm-up schedule, and can only over-provide modes, which the paper
        found to cut the flow's NFE rather than hurt.
    :param noise_std: initial noise σ (default 0.05, :class:`~cgp_gpytorch.SparseOMGP`'s, so the
        base starts as that model does; paper: 0.1).
    :param base_lr_ratio: learning rate of the OMGP base relative to the flow's.
    :param kwargs: the OMGP options of :class:`~cgp_gpytorch.SparseOMGP` (``num_inducing``,
        ``lengthscale``, ``init``, ...) and the flow options of :class:`~cgp_gpytorch.NGGP`
        (``condition``, ``hidden_dims``, ``rtol``, ``rnode``, ...).
    """

    training_procedure = "em"
    supports_minibatch = True
    fit_defaults = EM_FIT_DEFAULTS

    def __init__(self, train_x, train_y, num_modes: int = 2, *, num_inducing: int | None = None,
                 inducing_points=None, lengthscale: float = 0.5, outputscale: float = 1.0,
                 noise_std: float = 0.05, learn_inducing_locations: bool = True,
                 learn_mixing_weights: bool = True, mixing_concentration: float = 1.0,
                 mixing: str = "constant", gate_lr_ratio: float = 0.1,
                 gate_fit_iterations: int = 0, init: str = "sequential",
                 jitter: float | None = None, kernel=None, base_lr_ratio: float = 0.1, condition=None,
                 hidden_dims: Sequence[int] = USER_FLOW["hidden_dims"], activation="silu",
                 method: str = "dopri5", rtol: float = USER_FLOW["rtol"],
                 atol: float = USER_FLOW["atol"],
                 trace: str = "auto", adjoint: bool = False, rnode=None,
                 max_num_steps: int = 10_000, step_size: float | None = None,
                 flow_dtype: torch.dtype = torch.float32, **kwargs):
        super().__init__(train_x, train_y, **kwargs)
        base_kwargs = omgp_base_arguments(
            self, num_modes, num_inducing, inducing_points, lengthscale, outputscale, noise_std, init,
            learn_inducing_locations=learn_inducing_locations,
            learn_mixing_weights=learn_mixing_weights, mixing_concentration=mixing_concentration,
            mixing=mixing, gate_lr_ratio=gate_lr_ratio, gate_fit_iterations=gate_fit_iterations,
            jitter=jitter, kernel=kernel)
        self.base_lr_ratio = check_positive_float("base_lr_ratio", base_lr_ratio)
        flow_kwargs = flow_arguments(hidden_dims, activation, method, rtol, atol, trace, adjoint,
                                     rnode, max_num_steps, step_size)
        self._remember(num_modes=base_kwargs["num_modes"], num_inducing=base_kwargs["num_inducing"],
                       lengthscale=lengthscale, outputscale=outputscale, noise_std=noise_std,
                       learn_inducing_locations=learn_inducing_locations,
                       learn_mixing_weights=learn_mixing_weights,
                       mixing_concentration=mixing_concentration, mixing=mixing,
                       gate_lr_ratio=gate_lr_ratio, gate_fit_iterations=gate_fit_iterations,
                       init=init, jitter=jitter, kernel=base_kwargs["kernel"],
                       base_lr_ratio=base_lr_ratio, condition=condition, flow_dtype=flow_dtype,
                       hidden_dims=hidden_dims, activation=activation, method=method, rtol=rtol,
                       atol=atol, trace=trace, adjoint=adjoint, rnode=rnode,
                       max_num_steps=max_num_steps, step_size=step_size)
        with self._seeded():  # the gate's and the flow's initial weights
            self.base = OMGPBase(self.train_inputs, self.num_outputs, self.y_transform, **base_kwargs)
            self.head = FlowHead(self.train_x, self.num_outputs, condition, flow_dtype=flow_dtype,
                                 **flow_kwargs)
        self.base.to(device=self.device, dtype=self.dtype)
        self.head.to(device=self.device)
        self.likelihood = FlowLikelihood(self.base.likelihood, self.head)
        with torch.no_grad():
            latents, _ = self.head.inverse(self.train_targets, self.train_x)
        self.base.initialize(self.train_inputs, latents, init, seed=self.seed)

    @torch.no_grad()
    def e_step(self, *, max_iters: int = 100, tol: float = 1e-6) -> list[float]:
        """Closed-form q(f̄), q(Z) on the current latents L = φ⁻¹(Y) (Algorithm 1, lines 3-7).
        Returns the base bound J_base after each sweep."""
        latents, _ = self.head.inverse(self.train_targets, self.train_x)
        return self.base.e_step(self.train_inputs, latents, max_iters=max_iters, tol=tol)

    def _make_mll(self):
        from ..mlls import CGPFlowBound

        return CGPFlowBound(self.likelihood, self, num_data=self.num_data)

    def parameter_groups(self, lr: float) -> list[dict]:
        return [{"params": list(self.head.parameters()), "lr": lr},
                *self.base.parameter_groups(lr * self.base_lr_ratio)]

    def latent(self, x: torch.Tensor, inputs: torch.Tensor | None = None) -> MixtureOfGPs:
        """The OMGP's q(f^{(m)}(x)) on the latent space, at standardised states ``[n, Dx]``."""
        return self.base.latent(x, inputs)

    def _after_state_change(self) -> None:
        self.base.strategy.clear_cache()

    def _end_of_training(self) -> None:
        """The gate's final fit (``gate_fit_iterations``)."""
        super()._end_of_training()

    def base_model(self):
        """A :class:`~cgp_gpytorch.SparseOMGP` on this model's training data with its base's
        constructor arguments (M, P, kernel, initial θ and σ, mixing options, ``init``,
        standardisation, dtype, device, seed) and the base's inducing inputs as they are now
        (those ``SparseOMGP`` picks, on a new model; q(Z) is initialised again on others): with the flow at the
        identity the two models have the same bound, and :meth:`set_base` takes the trained
        OMGP's state back."""
        from .omgp import SparseOMGP

        kw = self._constructor_kwargs()
        keys = ("lengthscale", "outputscale", "noise_std", "learn_inducing_locations",
                "learn_mixing_weights", "mixing_concentration", "mixing", "gate_lr_ratio",
                "gate_fit_iterations", "init", "jitter", "kernel", "standardize", "dtype", "seed")
        omgp = SparseOMGP(self.train_x, self.train_y, kw["num_modes"],
                          num_inducing=kw["num_inducing"], device=self.device,
                          **{k: kw[k] for k in keys if k in kw})
        own, new = self.base.strategy.inducing_points, omgp.base.strategy.inducing_points
        if not torch.equal(own, new):  # inducing inputs given or moved: start from these
            with torch.no_grad():
                new.copy_(own)
            omgp.base.initialize(omgp.train_inputs, omgp.train_targets, kw["init"], seed=omgp.seed)
        return omgp

    @torch.no_grad()
    def set_base(self, omgp) -> None:
        """Copy the OMGP state (hyperparameters, inducing inputs, q(f̄), q(Z), Π) of ``omgp``, a
        :meth:`base_model` of this model, into the base."""
        self.base.load_state_dict(omgp.base.state_dict())
        self._after_state_change()

    def reset_flow(self) -> None:
        """Set the flow to the identity map (its last layer zero): the latents are
        then the standardised actions, and the objective is the OMGP bound of the base."""
        self.head.reset_identity()

    def round_extras(self) -> dict:
        out = self.head.take_nfe()
        out["mixing_weights"] = self.mixing_weights.tolist()
        return out

    @classmethod
    def paper(cls, train_x, train_y, num_modes: int = 2, **kwargs) -> CGPFlow:
        """The paper's CGP-Flow (:data:`cgp_gpytorch.presets.PAPER_CGP_FLOW`: a 3 × 256 SiLU
        cCNF, dopri5 at rtol = atol = 1e-5, θ = 0.5, σ = 0.1, the base at 10 % of the flow's
        learning rate; M = 2 as in its ball-shooting study); ``kwargs`` override it. Train it
        with ``cg.fit(model, schedule="paper")``."""
        return cls(train_x, train_y, num_modes, **{**PAPER_CGP_FLOW, **kwargs})
