"""The sparse OMGP on given targets: the piece shared by ``SparseOMGP`` and ``CGPFlow``."""

from __future__ import annotations

import torch
from gpytorch import Module
from gpytorch.distributions import MultivariateNormal
from gpytorch.means import ZeroMean
from gpytorch.models import ApproximateGP

from ..distributions import MixtureOfGPs
from ..likelihoods import ComponentGaussianLikelihood
from ..transforms import Standardizer
from ..variational import (
    OMGPVariationalStrategy,
    initial_inducing_points,
    principal_order,
    sequential_responsibilities,
)
from ..variational import _omgp_math as om
from ..variational.gating import make_gating
from ._kernels import model_kernel, smoothed_kernel

__all__ = ["OMGPComponents", "OMGPBase", "OMGPAssignments"]

INITIALISATIONS = ("sequential", "uniform", "random")
INIT_LENGTHSCALE_FACTOR = 2.0
INIT_NOISE_STD = 0.2  # standardised units


class OMGPComponents(ApproximateGP):
    """M sparse GPs (batch ``[M]``; the default scaled-RBF kernel, one per component, or a given
    GPyTorch kernel) behind the OMGP strategy."""

    def __init__(self, inducing_points: torch.Tensor, num_modes: int, num_outputs: int,
                 num_data: int, *, lengthscale: float, outputscale: float,
                 learn_inducing_locations: bool, learn_mixing_weights: bool,
                 mixing_concentration: float, mixing: str, jitter: float | None,
                 gate_lr_ratio: float = 0.1, gate_fit_iterations: int = 0, kernel=None):
        gating = make_gating(mixing, inducing_points.shape[-1], num_modes, inducing_points.dtype,
                             gate_lr_ratio, gate_fit_iterations)
        strategy = OMGPVariationalStrategy(
            self, inducing_points, num_modes, num_outputs, num_data,
            learn_inducing_locations=learn_inducing_locations,
            learn_mixing_weights=learn_mixing_weights, mixing_concentration=mixing_concentration,
            gating=gating, jitter=jitter,
        )
        super().__init__(strategy)
        batch = torch.Size([num_modes])
        self.mean_module = ZeroMean(batch_shape=batch)
        self.covar_module = model_kernel(kernel, inducing_points.shape[-1], batch,
                                         lengthscale=lengthscale, outputscale=outputscale,
                                         dtype=inducing_points.dtype, what="component (num_modes)")

    def forward(self, x: torch.Tensor) -> MultivariateNormal:
        return MultivariateNormal(self.mean_module(x), self.covar_module(x))


class OMGPBase(Module):
    """Components, their likelihood and the bound, operating on standardised inputs and on
    whatever targets the owner gives (the actions for ``SparseOMGP``, the flow's latents for
    ``CGPFlow``)."""

    def __init__(self, train_inputs: torch.Tensor, num_outputs: int, output_transform: Standardizer,
                 *, num_modes: int, num_inducing: int, inducing_points: torch.Tensor | None,
                 lengthscale: float, outputscale: float, noise_std: float,
                 learn_inducing_locations: bool, learn_mixing_weights: bool,
                 mixing_concentration: float = 1.0, mixing: str = "constant",
                 jitter: float | None = None, gate_lr_ratio: float = 0.1,
                 gate_fit_iterations: int = 0, kernel=None):
        super().__init__()
        if inducing_points is None:
            inducing_points = initial_inducing_points(train_inputs, num_inducing)
        self.gp = OMGPComponents(
            inducing_points, num_modes, num_outputs, train_inputs.shape[0],
            lengthscale=lengthscale, outputscale=outputscale,
            learn_inducing_locations=learn_inducing_locations,
            learn_mixing_weights=learn_mixing_weights, mixing_concentration=mixing_concentration,
            mixing=mixing, jitter=jitter, gate_lr_ratio=gate_lr_ratio,
            gate_fit_iterations=gate_fit_iterations, kernel=kernel,
        )
        self.likelihood = ComponentGaussianLikelihood(output_transform, noise_std=noise_std)
        self._register_load_state_dict_pre_hook(_drop_bound_copy)

    @property
    def strategy(self) -> OMGPVariationalStrategy:
        return self.gp.variational_strategy

    @property
    def num_modes(self) -> int:
        return self.strategy.num_modes

    @torch.no_grad()
    def initialize(self, x: torch.Tensor, targets: torch.Tensor, method: str = "sequential",
                   seed: int = 0) -> None:
        """Set q(Z) deterministically (``"sequential"``), uniformly, or at random; then q(f̄)."""
        strategy = self.strategy
        m = strategy.num_modes
        if method == "sequential" and m > 1:
            # Grow the assignment at a higher "temperature" (smoother kernel, noise at least
            # INIT_NOISE_STD): branches then extend by their trend and points near a crossing stay
            # soft instead of locking in a bounce (measured on crossing lines:
            # docs/results/benchmarks.md).
            kernel = smoothed_kernel(self.gp.covar_module, INIT_LENGTHSCALE_FACTOR)
            noise = self.likelihood.noise.clamp_min(INIT_NOISE_STD**2)
            kt = om.kernel_terms(kernel, strategy.inducing_points, x, strategy.jitter)
            resp = sequential_responsibilities(kt, targets, noise, principal_order(x), m)
        elif method == "random" and m > 1:
            gen = torch.Generator().manual_seed(seed)
            resp = torch.rand(x.shape[0], m, generator=gen, dtype=x.dtype)
            resp = (resp / resp.sum(-1, keepdim=True)).to(x.device)
        else:
            resp = torch.full((x.shape[0], m), 1.0 / m, dtype=x.dtype, device=x.device)
        strategy.responsibilities.copy_(resp)
        strategy.update_mixing_weights(x)
        strategy.update_inducing_distribution(x, targets, self.likelihood.noise)

    def e_step(self, x: torch.Tensor, targets: torch.Tensor, *, max_iters: int = 100,
               tol: float = 1e-6) -> list[float]:
        """Closed-form E-step to convergence; returns the bound after each sweep."""
        return self.strategy.e_step(x, targets, self.likelihood.noise, max_iters=max_iters, tol=tol)

    def hyperparameters(self) -> list[torch.nn.Parameter]:
        """What the M-step optimises: kernels, noise, inducing inputs — not q(f̄), which the
        E-step sets in closed form."""
        variational = {id(p) for p in self.strategy.base_strategy._variational_distribution.parameters()}
        return [p for p in self.parameters() if p.requires_grad and id(p) not in variational]

    def parameter_groups(self, lr: float) -> list[dict]:
        """Optimiser groups for the M-step: the hyperparameters at ``lr``, a gate's parameters at
        ``lr`` times its ``lr_ratio`` (see :class:`~cgp_gpytorch.variational.gating.StateGating`)."""
        gating = self.strategy.gating
        if gating is None:
            return [{"params": self.hyperparameters(), "lr": lr}]
        gate = {id(p) for p in gating.parameters()}
        params = self.hyperparameters()
        groups = [{"params": [p for p in params if id(p) not in gate], "lr": lr},
                  {"params": [p for p in params if id(p) in gate],
                   "lr": lr * getattr(gating, "lr_ratio", 1.0)}]
        return [g for g in groups if g["params"]]  # e.g. a gate the user froze

    @torch.no_grad()
    def mixing_matrix(self, x: torch.Tensor) -> torch.Tensor:
        """Π at standardised inputs ``x`` ``[n, Dx]``: ``[n, M]`` (constant rows without a gate)."""
        return self.strategy.mixing_matrix(x).expand(x.shape[0], -1)

    @torch.no_grad()
    def average_mixing_weights(self, x: torch.Tensor) -> torch.Tensor:
        """Π ``[M]``: the constant weights, or the gate's averaged over ``x`` ``[n, Dx]``."""
        if self.strategy.gating is None:
            return self.strategy.mixing_weights
        return self.strategy.mixing_matrix(x).mean(0)

    def latent(self, x: torch.Tensor, inputs: torch.Tensor | None = None) -> MixtureOfGPs:
        """q(f^{(m)}(x)) and Π at standardised inputs ``x`` ``[n, Dx]`` (``inputs``: the same in
        user units); both evaluated when first read."""
        strategy = self.strategy
        return MixtureOfGPs(lambda: strategy.predictive(x), lambda: strategy.mixing_matrix(x),
                            inputs=inputs, standardized_inputs=x)


def _drop_bound_copy(state_dict, prefix, *args) -> None:
    """A state dict may hold a second copy of the components and likelihood under ``mll.`` (the
    bound registered as a submodule): that copy is dropped, the state is the same."""
    for key in [k for k in state_dict if k.startswith(prefix + "mll.")]:
        del state_dict[key]


class OMGPAssignments:
    """What a policy model with an OMGP ``base`` (SparseOMGP, CGPFlow) has of GPyTorch's
    ``ApproximateGP`` and of the mixture: the strategy, the kernel, the prior, M, q(Z) and Π."""

    @property
    def variational_strategy(self) -> OMGPVariationalStrategy:
        """The :class:`~cgp_gpytorch.variational.OMGPVariationalStrategy` (GPyTorch's name)."""
        return self.base.strategy

    @property
    def covar_module(self):
        """The components' kernel (batch ``[M]``, or ``[]`` when shared), on standardised inputs."""
        return self.base.gp.covar_module

    @property
    def mean_module(self):
        return self.base.gp.mean_module

    def forward(self, x: torch.Tensor) -> MultivariateNormal:
        """The components' prior p(f(x)) at standardised inputs ``x`` ``[n, Dx]``: batch ``[M]``."""
        return self.base.gp.forward(x)

    def _latent_at(self, x: torch.Tensor, *args, **kwargs):
        return self.latent(self.x_transform(x), *args, inputs=x, **kwargs)

    @property
    def num_modes(self) -> int:
        """M, the number of components (the chosen one after ``num_modes="auto"``)."""
        return self.base.num_modes

    @property
    def responsibilities(self) -> torch.Tensor:
        """q(Z): ``[N, M]``, rows sum to one."""
        return self.base.strategy.responsibilities

    @property
    def mixing_weights(self) -> torch.Tensor:
        """Π: ``[M]`` (with ``mixing="state"``: the gate's weights averaged over the training
        states; :meth:`mixing_matrix` gives them per state)."""
        return self.base.average_mixing_weights(self.train_inputs)

    def mixing_matrix(self, x) -> torch.Tensor:
        """Π at user-unit states ``x`` ``[n, Dx]``: ``[n, M]``."""
        return self.base.mixing_matrix(self.x_transform(self._check_x(x)))

    def fit_gate(self, max_iter: int | None = None) -> tuple[float, float]:
        r"""With ``mixing="state"``, fit the whole gate to the current q(Z) by L-BFGS: the
        gate's M-step run towards :math:`\max\frac1N\sum_{nm} r_{nm}\log\Pi_m(\mathbf x_n)`
        (see :meth:`~cgp_gpytorch.variational.OMGPVariationalStrategy.fit_gate`; kept only if
        that rises). Training does this itself at the end with ``gate_fit_iterations > 0``.

        :param max_iter: L-BFGS iterations (default: the model's ``gate_fit_iterations``).
        :returns: the mean log-prior of the assignments before and after.
        """
        if self.base.strategy.gating is None:
            raise ValueError(f"fit_gate needs a state gate; this {type(self).__name__} was built "
                             "with mixing='constant'.")
        return self.base.strategy.fit_gate(self.train_inputs, max_iter)

    def _end_of_training(self) -> None:
        """After the final E-step: fit the gate to the final q(Z) (``gate_fit_iterations``)."""
        if self.base.strategy.gating is not None:  # (the prediction caches do not hold Π)
            self.base.strategy.fit_gate(self.train_inputs)
