"""The sparse Overlapping Mixture of GPs policy (the paper's OMGP baseline)."""

from __future__ import annotations

import torch
from gpytorch.models import ApproximateGP

from .._validation import check_positive_float, check_positive_int
from ..distributions import MixtureOfGPs
from ..presets import PAPER_EM_SCHEDULE, PAPER_OMGP
from ._kernels import checked_kernel
from ._omgp_base import INITIALISATIONS, OMGPAssignments, OMGPBase
from .base import PolicyModel

#: The paper's EM schedule (section 5.1.3): ``cg.fit(model, schedule="paper")`` of the
#: OMGP-based models (:data:`cgp_gpytorch.presets.PAPER_EM_SCHEDULE`).
EM_FIT_DEFAULTS = PAPER_EM_SCHEDULE

__all__ = ["SparseOMGP"]


class SparseOMGP(OMGPAssignments, PolicyModel, ApproximateGP):
    r"""Sparse OMGP policy: M sparse GPs over the state, each demonstration owned by one of them.

    The predictive is the Gaussian mixture of the paper's Eq. (B.4). Trained by the EM-like loop:
    the closed-form E-step (q(f̄), q(Z)) and an M-step of Adam on the collapsed bound
    :math:`J_\mathrm{base}` (kernel hyperparameters, noise, inducing inputs).

    :param train_x: states ``[N, Dx]``.
    :param train_y: actions ``[N, D]``; the D outputs of one demonstration share its assignment.
    :param num_modes: M, the number of GPs (>= 1), or ``"auto"`` to let the Dirichlet-process OMGP
        choose it from the data (see :func:`cgp_gpytorch.dp.choose_num_modes`).
    :param num_inducing: P, inducing inputs per GP (default min(N, 50); at most N).
    :param inducing_points: explicit initial inducing inputs ``[P, Dx]`` in user units (overrides P).
    :param lengthscale: initial lengthscale θ of every component (standardised units; paper: 0.5).
    :param outputscale: initial signal variance.
    :param noise_std: initial noise σ (standardised units; paper: 0.05).
    :param learn_inducing_locations: move the inducing inputs in the M-step.
    :param learn_mixing_weights: set Π to its optimum in the E-step (else uniform).
    :param mixing_concentration: α ≥ 1 of a symmetric Dirichlet prior on Π (1: none, the
        paper's update); α > 1 keeps a component that loses its data alive (see
        :class:`~cgp_gpytorch.variational.OMGPVariationalStrategy`).
    :param mixing: ``"constant"`` (Π the same at every state, the paper's setting) or ``"state"``:
        Π(x) = softmax of a small MLP of the state (:class:`~cgp_gpytorch.variational.gating.StateGating`;
        its bias fitted in the E-step like the constant Π, the rest in the M-step at
        ``gate_lr_ratio`` of the learning rate), for policies whose number of modes changes with
        the state.
    :param gate_lr_ratio: with ``mixing="state"``, the gate's M-step learning rate relative to the
        base's (default 0.1, see :class:`~cgp_gpytorch.variational.gating.StateGating`; in a
        CGP-Flow the base's rate is itself ``base_lr_ratio`` of the flow's).
    :param gate_fit_iterations: with ``mixing="state"``, L-BFGS iterations that fit the whole
        gate to the final q(Z) after training (:meth:`fit_gate`; default 0, none). The M-step's
        slow gate stays short of the final responsibilities; what the fit does on the grasping
        task is in ``docs/results/grasping.md``.
    :param init: q(Z) initialisation: ``"sequential"`` (deterministic, default), ``"uniform"``,
        ``"random"`` (seeded by ``seed``).
    :param jitter: Cholesky jitter for K_uu (default by dtype).
    :param kernel: any :class:`gpytorch.kernels.Kernel` on the standardised states (Matérn,
        periodic, sums and products, ARD, ...), with ``batch_shape`` ``[M]`` (one set of
        hyperparameters per component) or ``[]`` (shared by the components); ``None`` (default):
        ``ScaleKernel(RBFKernel(ard_num_dims=Dx))`` per component, initialised at
        ``lengthscale`` and ``outputscale`` (which a given kernel ignores: it keeps its own).
        The model holds a copy (``model.covar_module``).
    :param kwargs: ``standardize``, ``dtype``, ``device``, ``seed`` (see ``PolicyModel``).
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
                 jitter: float | None = None, kernel=None, **kwargs):
        super().__init__(train_x, train_y, **kwargs)
        base_kwargs = omgp_base_arguments(
            self, num_modes, num_inducing, inducing_points, lengthscale, outputscale, noise_std, init,
            learn_inducing_locations=learn_inducing_locations,
            learn_mixing_weights=learn_mixing_weights, mixing_concentration=mixing_concentration,
            mixing=mixing, gate_lr_ratio=gate_lr_ratio, gate_fit_iterations=gate_fit_iterations,
            jitter=jitter, kernel=kernel)
        self._remember(num_modes=base_kwargs["num_modes"], num_inducing=base_kwargs["num_inducing"],
                       lengthscale=lengthscale, outputscale=outputscale, noise_std=noise_std,
                       learn_inducing_locations=learn_inducing_locations,
                       learn_mixing_weights=learn_mixing_weights,
                       mixing_concentration=mixing_concentration, mixing=mixing,
                       gate_lr_ratio=gate_lr_ratio, gate_fit_iterations=gate_fit_iterations,
                       init=init, jitter=jitter, kernel=base_kwargs["kernel"])
        with self._seeded():  # the state gate's hidden layers draw their initial weights
            self.base = OMGPBase(self.train_inputs, self.num_outputs, self.y_transform, **base_kwargs)
        self.to(device=self.device, dtype=self.dtype)
        self.base.initialize(self.train_inputs, self.train_targets, init, seed=self.seed)

    @property
    def likelihood(self):
        return self.base.likelihood

    def e_step(self, *, max_iters: int = 100, tol: float = 1e-6) -> list[float]:
        return self.base.e_step(self.train_inputs, self.train_targets, max_iters=max_iters, tol=tol)

    def _make_mll(self):
        from ..mlls import OMGPBound

        return OMGPBound(self.likelihood, self, num_data=self.num_data)

    def parameter_groups(self, lr: float) -> list[dict]:
        return self.base.parameter_groups(lr)

    def latent(self, x: torch.Tensor, inputs: torch.Tensor | None = None) -> MixtureOfGPs:
        """q(f^{(m)}(x)) for every component, with Π, at standardised inputs ``[n, Dx]``."""
        return self.base.latent(x, inputs)

    def _after_state_change(self) -> None:
        self.base.strategy.clear_cache()

    def round_extras(self) -> dict:
        return {"mixing_weights": self.mixing_weights.tolist()}

    @classmethod
    def paper(cls, train_x, train_y, num_modes: int = 3, **kwargs) -> SparseOMGP:
        """The paper's OMGP baseline (:data:`cgp_gpytorch.presets.PAPER_OMGP`, M = 3 as in its
        ball-shooting study); ``kwargs`` override it. Train it with ``schedule="paper"``."""
        return cls(train_x, train_y, num_modes, **{**PAPER_OMGP, **kwargs})


def omgp_base_arguments(model: PolicyModel, num_modes, num_inducing, inducing_points,
                        lengthscale, outputscale, noise_std, init, **options) -> dict:
    """Validate the OMGP-base arguments of a model (shared by SparseOMGP and CGPFlow): the
    keyword arguments of :class:`OMGPBase` after its three positional ones, ``options``
    (``learn_inducing_locations``, ``mixing``, ...) passed through.

    ``num_modes="auto"`` fits the Dirichlet-process OMGP (:func:`cgp_gpytorch.dp.choose_num_modes`)
    to the training data and uses its effective number of modes; the choice is kept in
    ``model.num_modes_chosen`` and saved, so loading does not refit.
    """
    model.num_modes_chosen = None
    if isinstance(num_modes, str):
        if num_modes != "auto":
            raise ValueError(f"`num_modes` must be a positive integer or 'auto', got {num_modes!r}.")
        from ..dp import choose_num_modes

        num_modes = choose_num_modes(model.train_x, model.train_y, seed=model.seed)
        model.num_modes_chosen = num_modes
    num_modes = check_positive_int("num_modes", num_modes)
    if num_modes > model.num_data:
        raise ValueError(f"`num_modes` ({num_modes}) cannot exceed the number of data points ({model.num_data}).")
    if init not in INITIALISATIONS:
        raise ValueError(f"`init` must be one of {INITIALISATIONS}, got {init!r}.")
    if "gate_lr_ratio" in options:
        options["gate_lr_ratio"] = check_positive_float("gate_lr_ratio", options["gate_lr_ratio"],
                                                        allow_zero=True)
    if "gate_fit_iterations" in options:
        options["gate_fit_iterations"] = check_positive_int(
            "gate_fit_iterations", options["gate_fit_iterations"], minimum=0)
        if options["gate_fit_iterations"] and options.get("mixing") != "state":
            raise ValueError("`gate_fit_iterations` fits the state gate, so it needs mixing='state'; "
                             f"got mixing={options.get('mixing')!r}.")
    options["kernel"] = checked_kernel(options.get("kernel"))
    if inducing_points is not None:
        z = model._check_x(inducing_points, name="inducing_points")
        inducing = model.x_transform(z)
        num_inducing = z.shape[0]
    else:
        inducing = None
        num_inducing = min(model.num_data, 50) if num_inducing is None else num_inducing
    num_inducing = check_positive_int("num_inducing", num_inducing)
    if num_inducing > model.num_data:
        raise ValueError(
            f"`num_inducing` ({num_inducing}) cannot exceed the number of data points ({model.num_data})."
        )
    return {
        "num_modes": num_modes, "num_inducing": num_inducing, "inducing_points": inducing,
        "lengthscale": check_positive_float("lengthscale", lengthscale),
        "outputscale": check_positive_float("outputscale", outputscale),
        "noise_std": check_positive_float("noise_std", noise_std), **options,
    }
