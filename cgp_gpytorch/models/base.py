"""What every policy model shares: data handling, standardisation, ``predict``, save/load."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar

import torch
from gpytorch import Module
from gpytorch.models import GP

from .._validation import as_matrix, check_seed, check_training_data
from ..transforms import Standardizer

__all__ = ["PolicyModel"]


class PolicyModel(GP):
    """Base class of the policy models (``ExactGPPolicy``, ``SparseOMGP``, ``NGGP``, ``CGPFlow``),
    each a :class:`gpytorch.models.GP` (the OMGP-based ones ``ApproximateGP`` s; the exact ones
    give ``model(x)`` the meaning it has for an ``ExactGP``: the prior in training mode, the
    posterior in evaluation mode).

    Subclasses implement :meth:`latent` (standardised inputs → latent distribution), set
    ``self.likelihood`` (latent predictive → policy distribution in user units) and
    :meth:`_make_mll` (the training objective as a :mod:`cgp_gpytorch.mlls` object), and declare
    ``training_procedure`` (``"em"`` or ``"mle"``) and ``fit_defaults`` for :func:`cgp_gpytorch.fit`.

    ``train()`` / ``eval()`` mean what they mean in GPyTorch: models are built in training
    mode; :func:`cgp_gpytorch.fit` leaves them in evaluation mode; :meth:`predict` evaluates in
    evaluation mode whatever the mode.

    GPyTorch's settings: ``gpytorch.settings.cholesky_jitter`` sets the inducing-point jitter of
    the OMGP-based models (see :class:`cgp_gpytorch.settings.cholesky_jitter`) and the retry
    jitter of the exact GPs' factorisations. ``gpytorch.settings.fast_pred_var`` applies to the
    exact GPs (``ExactGPPolicy``, NGGP's base): their predictive variances come from GPyTorch's
    LOVE cache (:class:`~cgp_gpytorch.models._exact_core.ExactGPMethods`). It does not apply to
    ``SparseOMGP`` and ``CGPFlow``: their predictive variances are the sparse posterior's closed
    form from the test-independent factors that the strategy caches in evaluation mode, with no
    solve against the N training points to approximate.

    :param train_x: states ``[N, Dx]``.
    :param train_y: actions ``[N, D]`` (``[N]`` means D = 1).
    :param standardize: standardise inputs and outputs inside the model (recommended).
    :param dtype: floating dtype (default: ``train_x``'s dtype for tensors, float64 otherwise).
    :param device: device (default: ``train_x``'s).
    :param seed: seeds every random choice the model makes (network initialisation, noise).
    """

    training_procedure: ClassVar[str] = "mle"
    supports_minibatch: ClassVar[bool] = False
    fit_defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, train_x, train_y, *, standardize: bool = True,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None,
                 seed: int = 0):
        # gpytorch.Module's initialiser only: ApproximateGP / ExactGP state is set up by the
        # subclasses (their strategy and training data exist only after this)
        Module.__init__(self)
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"`dtype` must be a floating torch.dtype, got {dtype!r}.")
        if dtype is None and not (isinstance(train_x, torch.Tensor) and train_x.is_floating_point()):
            dtype = torch.float64
        x, y = check_training_data(train_x, train_y, dtype=dtype, device=device)
        if device is not None:
            x, y = x.to(device), y.to(device)
        self.register_buffer("train_x", x.clone())
        self.register_buffer("train_y", y.clone())
        self.x_transform = Standardizer(x, enabled=standardize)
        self.y_transform = Standardizer(y, enabled=standardize)
        self.seed = check_seed(seed)
        self._init_kwargs: dict[str, Any] = {"standardize": standardize, "seed": seed,
                                             "dtype": x.dtype}

    @contextmanager
    def _seeded(self) -> Iterator[None]:
        """Draw the initial weights from the model's ``seed``: two models built alike are alike,
        and the caller's global generator is left as it was."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            yield

    # ---------------------------------------------------------------- shapes and data
    @property
    def num_data(self) -> int:
        return self.train_x.shape[0]

    @property
    def num_inputs(self) -> int:
        return self.train_x.shape[1]

    @property
    def num_outputs(self) -> int:
        return self.train_y.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.train_x.dtype

    @property
    def device(self) -> torch.device:
        return self.train_x.device

    @property
    def train_inputs(self) -> torch.Tensor:
        """Standardised training inputs ``[N, Dx]`` (``ExactGPPolicy``: ``ExactGP``'s, see there)."""
        return self.x_transform(self.train_x)

    @property
    def train_targets(self) -> torch.Tensor:
        """Standardised training targets ``[N, D]`` (``ExactGPPolicy``: ``ExactGP``'s ``[D, N]``)."""
        return self.y_transform(self.train_y)

    def _remember(self, **kwargs) -> None:
        """Record constructor arguments so that :func:`cgp_gpytorch.load` can rebuild the model."""
        self._init_kwargs.update(kwargs)

    def _check_x(self, x, name: str = "x") -> torch.Tensor:
        return as_matrix(name, x, dtype=self.dtype, device=self.device, columns=self.num_inputs)

    # ---------------------------------------------------------------- the public contract
    def latent(self, x: torch.Tensor):
        """Latent predictive at standardised inputs ``[n, Dx]`` (subclasses)."""
        raise NotImplementedError

    def _make_mll(self):
        """The model's objective as a :mod:`cgp_gpytorch.mlls` object (subclasses)."""
        raise NotImplementedError

    @property
    def mll(self):
        """The training objective as a GPyTorch marginal log likelihood of this model and its
        likelihood (``cg.mlls.OMGPBound``, ``CGPFlowBound``, ``ExactGPMarginalLogLikelihood`` or
        ``NGGPMarginalLogLikelihood``, with ``num_data`` = N): ``mll(model(train_x), train_y)``
        is the per-point value that :func:`cgp_gpytorch.fit` maximises. Built on first use and
        not a registered submodule (it holds the model)."""
        mll = self.__dict__.get("_mll")
        if mll is None:
            mll = self._make_mll()
            object.__setattr__(self, "_mll", mll)
        return mll

    def training_rows(self, batch: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The user-unit training states and actions, all N or the rows ``batch``."""
        if batch is None:
            return self.train_x, self.train_y
        return self.train_x[batch], self.train_y[batch]

    def objective(self, batch: torch.Tensor | None = None) -> torch.Tensor:
        """The training objective (to maximise), total over the training set:
        N · ``mll(model(train_x), train_y)`` (with ``batch``, the mini-batch estimate on its rows)."""
        x, y = self.training_rows(batch)
        kwargs = {} if batch is None else {"batch": batch}
        return self.mll(self._training_output(x), y, **kwargs) * self.num_data

    def _training_output(self, x: torch.Tensor):
        """What the objective takes for training states ``x``: ``model(x)`` as in training mode."""
        return self(x)

    def __call__(self, x, *args, **kwargs):
        """The latent GP distribution(s) at states ``x`` ``[n, Dx]`` (user units)."""
        return self._latent_at(self._check_x(x), *args, **kwargs)

    def _latent_at(self, x: torch.Tensor, *args, **kwargs):
        """:meth:`latent` at checked user-unit states ``x`` ``[n, Dx]``."""
        return self.latent(self.x_transform(x), *args, **kwargs)

    def predict(self, x, **kwargs) -> torch.distributions.Distribution:
        """The policy p(a | s = x): a ``torch.distributions.Distribution`` with batch ``[n]`` and
        event ``[D]``, in the user's units. Equals ``model.likelihood(model(x), x=x)``.

        ``temperature=τ`` (τ > 0, default 1) scales the standard deviation of every base
        component (a tempered policy: the same means and weights, narrower modes). Flow models
        also accept ``rtol=``/``atol=`` to override the solver tolerances of the returned
        distribution's solves."""
        x = self._check_x(x)
        was_training = self.training
        if was_training:  # skip the module-tree walk when already in eval mode
            self.eval()
        try:
            with torch.no_grad():
                # (x is checked: the latent is what self(x) gives, without checking it again)
                return self.likelihood(self._latent_at(x), x=x, **kwargs)
        finally:
            if was_training:
                self.train()

    def as_policy(self, **kwargs):
        """This model as a deployable :class:`~cgp_gpytorch.Policy` (``policy(obs) -> action``);
        ``kwargs`` are the policy's options (``selection``, ``sticky``, ``action_space``, ...)."""
        from ..policy import Policy

        return Policy(self, **kwargs)

    def parameter_groups(self, lr: float) -> list[dict]:
        """Optimiser parameter groups for the M-step / MLE (subclasses may split learning rates)."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    # ---------------------------------------------------------------- persistence
    def snapshot(self) -> dict[str, torch.Tensor]:
        """A deep copy of the state (parameters and buffers) to restore with :meth:`restore`."""
        return {k: v.detach().clone() for k, v in self.state_dict().items()}

    def restore(self, state: dict[str, torch.Tensor]) -> None:
        """Load a state taken by :meth:`snapshot` and drop the caches that depend on it."""
        self.load_state_dict(state)
        self._after_state_change()

    def _after_state_change(self) -> None:
        """Hook: drop caches after parameters were replaced."""

    def save(self, path) -> None:
        """Write the model (class, constructor arguments, data and state) to ``path``."""
        from ..serialization import save

        save(self, path)

    def _constructor_kwargs(self) -> dict[str, Any]:
        return copy.copy(self._init_kwargs)

    def extra_repr(self) -> str:
        return f"N={self.num_data}, Dx={self.num_inputs}, D={self.num_outputs}"
