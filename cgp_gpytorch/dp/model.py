r"""The Dirichlet-process mixture of sparse GPs: an OMGP that infers how many modes there are."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from torch.distributions import Beta, Gamma

from .._validation import check_positive_float, check_positive_int
from ..distributions import MixtureOfGPs
from ..likelihoods import ComponentGaussianLikelihood
from ..models.base import PolicyModel
from ..variational import _omgp_math as om
from ..variational import initial_inducing_points
from .components import DPComponents
from .diagnostics import to_inference_data
from .initialization import INITIALISATIONS, initial_state
from .pyro_program import pyro_elbo
from .sticks import expected_log_stick_weights, expected_stick_weights, log_stick_weights, stick_kl
from .training import fit_svi

__all__ = ["DirichletProcessOMGP", "StickWeights", "EffectiveModes"]

INIT_LENGTHSCALE_FACTOR = 2.0  # the sequential assignment runs with a smoother kernel (as the OMGP's)
INIT_NOISE_STD = 0.2  # ... and a noise of at least this (standardised units)
INFERENCES = ("svi", "closed_form")
DEFAULT_PARTICLES = {"svi": 16, "closed_form": 4}
DEFAULT_THRESHOLD = 0.05  # the weight a component needs to count as a mode


@dataclass
class StickWeights:
    """Posterior of the stick weights: mean and an equal-tailed credible band per component."""

    mean: torch.Tensor  # [T]
    lower: torch.Tensor  # [T]
    upper: torch.Tensor  # [T]
    level: float


@dataclass
class EffectiveModes:
    """How many components carry more than ``threshold`` of the stick weight.

    ``count`` uses the posterior mean weights; ``probabilities[k]`` is the posterior probability
    (from draws of the stick fractions) that k components exceed the threshold; ``lower``/``upper``
    bound the equal-tailed credible interval of that count. Counts are at least 1.
    """

    count: int
    probabilities: torch.Tensor  # [T + 1]
    mean: float
    lower: int
    upper: int
    threshold: float
    level: float

    def __int__(self) -> int:
        return self.count


class DirichletProcessOMGP(PolicyModel):
    r"""A truncated stick-breaking Dirichlet-process mixture of sparse GPs (the OMGP with M inferred).

    Generative model (standardised units; T = ``truncation``):

    .. math::
        \alpha &\sim \mathrm{Gamma}(a_0, b_0)\ \text{(or fixed)},\qquad
        v_t \sim \mathrm{Beta}(1, \alpha),\quad w_t = v_t\textstyle\prod_{s<t}(1-v_s),\ v_T = 1,\\
        \mathbf u_{td} &\sim \mathcal N(0, \mathbf I_P),\qquad
        f_{td}(\cdot)\mid\mathbf u_{td} \sim \mathcal{GP}\ \text{conditioned on}\ \bar{\mathbf f}_{td} = \mathbf L_t\mathbf u_{td},\\
        z_n &\sim \mathrm{Categorical}(\mathbf w),\qquad
        \mathbf y_n\mid z_n = t \sim \mathcal N(\mathbf f_t(\mathbf x_n), \sigma^2\mathbf I_D),

    the D outputs of a point sharing its assignment :math:`z_n`. The guide is
    :math:`q(\alpha)q(\mathbf v)q(\mathbf u) = \mathrm{Gamma}(\alpha)\prod_t\mathrm{Beta}(v_t\mid a_t,b_t)
    \prod_{t,d}\mathcal N(\mathbf u_{td}\mid\mathbf m_{td},\mathbf S_{td})` with
    :math:`q(\mathbf f\mid\mathbf u) = p(\mathbf f\mid\mathbf u)`; kernel hyperparameters, inducing
    inputs and σ are point estimates. The assignments are **summed out exactly**, so the bound is

    .. math::
        \mathcal L = \sum_n\mathbb E_{q(\mathbf v)q(\mathbf f_n)}\Big[\log\sum_{t=1}^T w_t\,
            \mathcal N(\mathbf y_n\mid\mathbf f_t(\mathbf x_n),\sigma^2\mathbf I)\Big]
        - \mathrm{KL}(q(\mathbf u)\|p(\mathbf u))
        - \mathbb E_{q(\alpha)}\mathrm{KL}(q(\mathbf v)\|p(\mathbf v\mid\alpha)) - \mathrm{KL}(q(\alpha)\|p(\alpha)),

    which Pyro's ``TraceEnum_ELBO`` estimates on :func:`cgp_gpytorch.dp.model_program` /
    :func:`~cgp_gpytorch.dp.guide_program` (:meth:`pyro_elbo`) with every term by Monte Carlo.
    :meth:`objective` estimates the same quantity with the KL terms in closed form and the
    expectation over :math:`(\mathbf v,\mathbf f_n)` by ``num_particles`` reparameterised draws of
    the per-point marginals (q(f_n) only enters through its marginals), batched over components,
    points and particles, with a control variate built on the closed-form mean-field bound (see
    :meth:`data_term`).

    Initialisation breaks the symmetry between the components with the data (sequential
    assignment along the inputs, then stick-breaking coordinate ascent; see
    :mod:`cgp_gpytorch.dp.initialization`). ``cg.fit`` then trains every parameter (kernel
    hyperparameters, inducing inputs, σ and the guide) with ``inference``:

    * ``"svi"`` (default): :class:`pyro.infer.SVI` with :class:`pyro.infer.TraceEnum_ELBO` on the
      Pyro programs :func:`~cgp_gpytorch.dp.model_program` / :func:`~cgp_gpytorch.dp.guide_program`
      (all KL terms by Monte Carlo, ``num_particles`` vectorised particles, the assignment
      enumerated); see :mod:`cgp_gpytorch.dp.training`.
    * ``"closed_form"``: Adam on :meth:`objective`, the same bound with its KL terms in closed form
      and the control variate; cheaper per step and less noisy (the benchmark
      ``tasks/benchmarks/dp_bench.py`` compares the two in time and final bound).

    Example:

    .. code-block:: python

        model = cg.DirichletProcessOMGP(train_x, train_y, truncation=10)
        cg.fit(model, seed=0)                 # Pyro SVI, reproducible from the seed
        model.num_modes                       # the inferred number of modes
        idata = model.to_inference_data()     # az.summary(idata), az.loo(idata)

    :param train_x: states ``[N, Dx]``.
    :param train_y: actions ``[N, D]``; the D outputs of one point share its component.
    :param truncation: T, the number of sticks (an upper bound on the number of modes, >= 1).
    :param alpha: the concentration α (> 0, fixed), or ``"gamma"`` for α ~ Gamma(``alpha_prior``).
    :param alpha_prior: (shape, rate) of the Gamma prior on α when ``alpha="gamma"``.
    :param num_inducing: P, inducing inputs per component (default min(N, 20); at most N).
    :param inducing_points: explicit initial inducing inputs ``[P, Dx]`` in user units.
    :param lengthscale: initial lengthscale of every component (standardised units).
    :param outputscale: initial signal variance.
    :param noise_std: initial noise σ (standardised units); the initial coordinate ascent refines it.
    :param learn_inducing_locations: optimise the inducing inputs.
    :param num_particles: Monte-Carlo draws of :math:`(\mathbf v, \mathbf f_n)` per evaluation of the
        bound (the vectorised particles of ``TraceEnum_ELBO`` with ``inference="svi"``); default
        16 with ``inference="svi"`` (its estimate has no control variate), 4 with
        ``"closed_form"``.
    :param inference: ``"svi"`` (Pyro's SVI, default) or ``"closed_form"``: how ``cg.fit`` trains.
    :param init: ``"sequential"`` (deterministic, default) or ``"random"`` (seeded random
        responsibilities) for the assignment that starts the coordinate ascent.
    :param init_sweeps: at most this many coordinate-ascent sweeps at initialisation (0: none).
    :param jitter: Cholesky jitter for K_uu (default by dtype).
    :param kwargs: ``standardize``, ``dtype``, ``device``, ``seed`` (see ``PolicyModel``).
    """

    training_procedure = "svi"
    supports_minibatch = True
    fit_defaults = {"steps": 300, "lr": 0.01, "lr_decay": 0.7, "decay_every": 100}

    def __init__(self, train_x, train_y, truncation: int = 10, *, alpha: float | str = 1.0,
                 alpha_prior: tuple[float, float] = (1.0, 1.0), num_inducing: int | None = None,
                 inducing_points=None, lengthscale: float = 0.5, outputscale: float = 1.0,
                 noise_std: float = 0.2, learn_inducing_locations: bool = True,
                 num_particles: int | None = None, inference: str = "svi", init: str = "sequential",
                 init_sweeps: int = 200, jitter: float | None = None, **kwargs):
        super().__init__(train_x, train_y, **kwargs)
        truncation = check_positive_int("truncation", truncation)
        if truncation > self.num_data:
            raise ValueError(
                f"`truncation` ({truncation}) cannot exceed the number of data points ({self.num_data})."
            )
        alpha_value = _check_alpha(alpha)
        if not (isinstance(alpha_prior, (tuple, list)) and len(alpha_prior) == 2):
            raise ValueError(f"`alpha_prior` must be a (shape, rate) pair, got {alpha_prior!r}.")
        alpha_prior = (check_positive_float("alpha_prior", alpha_prior[0]),
                       check_positive_float("alpha_prior", alpha_prior[1]))
        if inducing_points is not None:
            z = self._check_x(inducing_points, name="inducing_points")
            num_inducing = z.shape[0]
            inducing = self.x_transform(z)
        else:
            num_inducing = min(self.num_data, 20) if num_inducing is None else num_inducing
            inducing = None
        num_inducing = check_positive_int("num_inducing", num_inducing)
        if num_inducing > self.num_data:
            raise ValueError(
                f"`num_inducing` ({num_inducing}) cannot exceed the number of data points ({self.num_data})."
            )
        lengthscale = check_positive_float("lengthscale", lengthscale)
        outputscale = check_positive_float("outputscale", outputscale)
        noise_std = check_positive_float("noise_std", noise_std)
        if inference not in INFERENCES:
            raise ValueError(f"`inference` must be one of {INFERENCES}, got {inference!r}.")
        if num_particles is None:
            num_particles = DEFAULT_PARTICLES[inference]
        num_particles = check_positive_int("num_particles", num_particles)
        init_sweeps = check_positive_int("init_sweeps", init_sweeps, minimum=0)
        if init not in INITIALISATIONS:
            raise ValueError(f"`init` must be one of {INITIALISATIONS}, got {init!r}.")
        self._remember(truncation=truncation, alpha=alpha, alpha_prior=alpha_prior,
                       num_inducing=num_inducing, lengthscale=lengthscale, outputscale=outputscale,
                       noise_std=noise_std, learn_inducing_locations=learn_inducing_locations,
                       num_particles=num_particles, inference=inference, init=init,
                       init_sweeps=init_sweeps, jitter=jitter)
        self.num_particles = num_particles
        self.inference = inference
        self.init_method = init
        t = truncation
        if inducing is None:
            inducing = initial_inducing_points(self.train_inputs, num_inducing)
        self.components = DPComponents(inducing.expand(t, *inducing.shape), self.num_outputs,
                                       lengthscale=lengthscale, outputscale=outputscale,
                                       learn_inducing_locations=learn_inducing_locations,
                                       jitter=jitter)
        self.likelihood = ComponentGaussianLikelihood(self.y_transform, noise_std=noise_std)
        # q(v_t) = Beta(exp(raw_a), exp(raw_b)), t < T
        self.raw_stick_a = torch.nn.Parameter(torch.zeros(t - 1, dtype=self.dtype))
        self.raw_stick_b = torch.nn.Parameter(torch.zeros(t - 1, dtype=self.dtype))
        self.learn_alpha = alpha_value is None
        if self.learn_alpha:
            self.register_buffer("alpha_prior_shape", torch.tensor(alpha_prior[0], dtype=self.dtype))
            self.register_buffer("alpha_prior_rate", torch.tensor(alpha_prior[1], dtype=self.dtype))
            # q(α) = Gamma(exp(raw_shape), exp(raw_rate))
            self.raw_alpha_shape = torch.nn.Parameter(torch.tensor(math.log(alpha_prior[0]), dtype=self.dtype))
            self.raw_alpha_rate = torch.nn.Parameter(torch.tensor(math.log(alpha_prior[1]), dtype=self.dtype))
        else:
            self.register_buffer("alpha_value", torch.tensor(alpha_value, dtype=self.dtype))
        self.to(device=self.device, dtype=self.dtype)
        self.initialize(init_sweeps)

    # ------------------------------------------------------------------ sizes and guide pieces
    @property
    def truncation(self) -> int:
        return self.components.num_components

    @property
    def stick_posterior(self) -> Beta | None:
        """q(v): independent Betas, batch ``[T-1]`` (``None`` when T = 1)."""
        if self.truncation == 1:
            return None
        return Beta(self.raw_stick_a.exp(), self.raw_stick_b.exp())

    @property
    def alpha_posterior(self) -> Gamma | None:
        """q(α) when α has a Gamma prior, else ``None``."""
        if not self.learn_alpha:
            return None
        return Gamma(self.raw_alpha_shape.exp(), self.raw_alpha_rate.exp())

    @property
    def alpha_prior(self) -> Gamma | None:
        if not self.learn_alpha:
            return None
        return Gamma(self.alpha_prior_shape, self.alpha_prior_rate)

    def alpha_mean(self) -> torch.Tensor:
        """:math:`\\mathbb E_q[\\alpha]` (or the fixed α)."""
        if self.learn_alpha:
            return self.alpha_posterior.mean
        return self.alpha_value

    @property
    def num_modes(self) -> int:
        """The inferred number of modes: :meth:`effective_modes` ``().count`` (components whose
        posterior mean weight exceeds 0.05, at least 1)."""
        with torch.no_grad():
            return max(1, int((self.expected_weights() > DEFAULT_THRESHOLD).sum()))

    def expected_weights(self) -> torch.Tensor:
        """Posterior mean stick weights :math:`\\mathbb E_q[w_t]` ``[T]`` (the predictive's mixing weights)."""
        if self.truncation == 1:
            return torch.ones(1, dtype=self.dtype, device=self.device)
        return expected_stick_weights(self.raw_stick_a.exp(), self.raw_stick_b.exp())

    # ------------------------------------------------------------------ initialisation
    @torch.no_grad()
    def initialize(self, sweeps: int = 200) -> None:
        """Break the symmetry between the components (see :mod:`cgp_gpytorch.dp.initialization`);
        ``self.init_bound`` keeps the mean-field bound of the chosen start."""
        x, y = self.train_inputs, self.train_targets
        comps = self.components
        smooth = _scaled_lengthscale_copy(comps.covar_module, INIT_LENGTHSCALE_FACTOR)
        kt_smooth = om.kernel_terms(smooth, comps.inducing_points, x, comps.jitter)
        alpha = None if self.learn_alpha else float(self.alpha_value)
        prior = (float(self.alpha_prior_shape), float(self.alpha_prior_rate)) if self.learn_alpha else (1.0, 1.0)
        state = initial_state(comps.kernel_terms(x), kt_smooth, x, y, self.likelihood.noise.clone(),
                              self.truncation, method=self.init_method, seed=self.seed, alpha=alpha,
                              alpha_prior=prior, sweeps=sweeps,
                              min_noise_for_assignment=INIT_NOISE_STD**2)
        self.init_bound = state.bound
        comps.set_whitened(state.whitened_mean.permute(2, 0, 1),
                           state.whitened_chol.unsqueeze(0))
        self.likelihood.noise = state.noise
        self.raw_stick_a.copy_(state.stick_a.log())
        self.raw_stick_b.copy_(state.stick_b.log())
        if self.learn_alpha:
            self.raw_alpha_shape.copy_(state.alpha_shape.log())
            self.raw_alpha_rate.copy_(state.alpha_rate.log())

    # ------------------------------------------------------------------ the bound
    def _stick_kl(self) -> torch.Tensor:
        r""":math:`\mathbb E_{q(\alpha)}\mathrm{KL}(q(\mathbf v)\|p(\mathbf v\mid\alpha)) + \mathrm{KL}(q(\alpha)\|p(\alpha))`."""
        a, b = self.raw_stick_a.exp(), self.raw_stick_b.exp()
        if self.learn_alpha:
            return stick_kl(a, b, q_alpha=self.alpha_posterior, p_alpha=self.alpha_prior)
        return stick_kl(a, b, alpha=self.alpha_value)

    def sample_log_weights(self, num_samples: int) -> torch.Tensor:
        """Reparameterised draws of :math:`\\log\\mathbf w` from q(v): ``[S, T]``."""
        q_v = self.stick_posterior
        if q_v is None:
            return torch.zeros(num_samples, 1, dtype=self.dtype, device=self.device)
        return log_stick_weights(q_v.rsample(torch.Size([num_samples])))

    def data_term(self, x: torch.Tensor, y: torch.Tensor, num_particles: int | None = None,
                  control_variate: bool = True) -> torch.Tensor:
        r"""Per-point :math:`\mathbb E_{q(\mathbf v)q(\mathbf f_n)}\log\sum_t w_t\mathcal N(\mathbf y_n\mid\mathbf f_{tn},\sigma^2\mathbf I)`
        estimated with ``num_particles`` reparameterised draws: ``[n]`` (standardised ``x``
        ``[n, Dx]``, ``y`` ``[n, D]``).

        With ``control_variate`` the zero-mean term

        .. math::
            c_n = \sum_t\bar r_{tn}\big[\log w_t + \log\mathcal N(\mathbf y_n\mid\mathbf f_{tn},\sigma^2\mathbf I)
                - \mathbb E_q\log w_t - \ell_{tn}\big],\qquad
            \bar r_{tn}\propto\exp(\mathbb E_q\log w_t + \ell_{tn}),

        with :math:`\ell_{tn} = \mathbb E_{q(f_{tn})}\log\mathcal N(\mathbf y_n\mid\mathbf f_{tn},\sigma^2\mathbf I)`
        in closed form and :math:`\bar r` held constant, is subtracted. The estimate is then the
        closed-form mean-field bound :math:`\log\sum_t\exp(\mathbb E\log w_t + \ell_{tn})` plus a
        Monte-Carlo estimate of the (small) gap to the enumerated bound: still unbiased, in value
        and gradient, but nearly noise-free where the assignment is clear.
        """
        s = num_particles or self.num_particles
        kt = self.components.kernel_terms(x)
        mean, var = self.components.marginals(kt)  # [T, n, D]
        noise = self.likelihood.noise
        f = mean + var.sqrt() * torch.randn(s, *mean.shape, dtype=mean.dtype, device=mean.device)
        log_norm = -0.5 * torch.log(2 * math.pi * noise)
        log_lik = (log_norm - 0.5 * (y - f).square() / noise).sum(-1)  # [S, T, n]
        log_w = self.sample_log_weights(s).unsqueeze(-1)  # [S, T, 1]
        value = torch.logsumexp(log_w + log_lik, dim=-2)  # [S, n]
        if control_variate:
            expected = (self.expected_log_weights().unsqueeze(-1)
                        + (log_norm - 0.5 * ((y - mean).square() + var) / noise).sum(-1))  # [T, n]
            r_bar = torch.softmax(expected.detach(), dim=-2)
            value = value - (r_bar * (log_w + log_lik - expected)).sum(-2)
        return value.mean(0)

    def expected_log_weights(self) -> torch.Tensor:
        r""":math:`\mathbb E_q[\log w_t]` ``[T]`` (closed form, digammas)."""
        if self.truncation == 1:
            return torch.zeros(1, dtype=self.dtype, device=self.device)
        return expected_log_stick_weights(self.raw_stick_a.exp(), self.raw_stick_b.exp())

    def objective(self, batch: torch.Tensor | None = None) -> torch.Tensor:
        """The ELBO estimate (total over the N points, standardised units); with ``batch``
        (indices ``[B]``) the unbiased mini-batch estimate."""
        x, y = self.train_inputs, self.train_targets
        scale = 1.0
        if batch is not None:
            x, y = x[batch], y[batch]
            scale = self.num_data / batch.shape[0]
        data = self.data_term(x, y).sum()
        return scale * data - self.components.kl_divergence() - self._stick_kl()

    def pyro_elbo(self, num_particles: int = 1, batch: torch.Tensor | None = None) -> torch.Tensor:
        """The same bound from Pyro: ``-TraceEnum_ELBO().differentiable_loss`` on
        :func:`~cgp_gpytorch.dp.model_program` and :func:`~cgp_gpytorch.dp.guide_program` (KL terms
        by Monte Carlo, assignments enumerated), what ``cg.fit`` maximises with
        ``inference="svi"``; with ``batch`` (indices ``[B]``) the mini-batch estimate.
        Differentiable in every parameter."""
        return pyro_elbo(self, num_particles=num_particles, subsample=batch)

    def fit_svi(self, opts: dict, **kwargs):
        """The training run of ``cg.fit`` for this model (``opts``: the options ``cg.fit``
        validated; ``kwargs``: its ``progress``, ``callback``, ``checkpoint``,
        ``checkpoint_every``, ``resume`` and ``trusted``); see
        :func:`cgp_gpytorch.dp.training.fit_svi`."""
        return fit_svi(self, opts, **kwargs)

    # ------------------------------------------------------------------ prediction
    def latent(self, x: torch.Tensor) -> MixtureOfGPs:
        """q(f_t(x)) for every component (batch ``[D, T]``) with the posterior mean stick weights."""
        return MixtureOfGPs(self.components(x), self.expected_weights())

    @torch.no_grad()
    def responsibilities(self, x=None, y=None) -> torch.Tensor:
        r"""Posterior assignment probabilities ``[n, T]`` of points ``(x, y)`` (user units; default
        the training set): :math:`q(z_n = t)\propto\mathbb E[w_t]\,
        \mathcal N(\mathbf y_n\mid\boldsymbol\mu_{tn}, (s^2_{tn}+\sigma^2)\mathbf I)`, the
        predictive's own component posterior."""
        if (x is None) != (y is None):
            raise ValueError("give both `x` and `y`, or neither (the training set).")
        if x is None:
            x, y = self.train_x, self.train_y
        x = self._check_x(x)
        y = self.y_transform(_as_targets(y, self))
        if y.shape[0] != x.shape[0]:
            raise ValueError(f"`x` has {x.shape[0]} rows but `y` has {y.shape[0]}; they must match.")
        kt = self.components.kernel_terms(self.x_transform(x))
        mean, var = self.components.marginals(kt)
        total = var + self.likelihood.noise
        ll = (-0.5 * torch.log(2 * math.pi * total) - 0.5 * (y - mean).square() / total).sum(-1)
        return torch.softmax(ll.mT + self.expected_weights().clamp_min(1e-300).log(), -1)

    # ------------------------------------------------------------------ posterior summaries
    @torch.no_grad()
    def sample_posterior(self, num_samples: int = 1000, *, seed: int = 0,
                         inducing: bool = False) -> dict[str, torch.Tensor]:
        """Draws from the guide: ``stick_fractions`` ``[S, T-1]``, ``stick_weights`` ``[S, T]``,
        ``alpha`` ``[S]`` (constant when fixed) and, with ``inducing``, the whitened inducing values
        ``u`` ``[S, D, T, P]``. Seeded by ``seed`` without touching the global random state."""
        num_samples = check_positive_int("num_samples", num_samples)
        s = torch.Size([num_samples])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            q_v = self.stick_posterior
            v = (q_v.sample(s) if q_v is not None
                 else torch.zeros(num_samples, 0, dtype=self.dtype, device=self.device))
            q_a = self.alpha_posterior
            alpha = q_a.sample(s) if q_a is not None else self.alpha_value.expand(s).clone()
            out = {"stick_fractions": v, "stick_weights": log_stick_weights(v).exp(), "alpha": alpha}
            if inducing:
                comps = self.components
                eps = torch.randn(num_samples, *comps.whitened_mean.shape, dtype=self.dtype,
                                  device=self.device)
                out["u"] = comps.whitened_mean + (comps.whitened_chol @ eps.unsqueeze(-1)).squeeze(-1)
        return out

    def stick_weights(self, num_samples: int = 2000, level: float = 0.9, seed: int = 0) -> StickWeights:
        """Posterior mean of the stick weights and an equal-tailed ``level`` credible band from draws."""
        level = _check_level(level)
        draws = self.sample_posterior(num_samples, seed=seed)["stick_weights"]
        q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=self.dtype, device=draws.device)
        lower, upper = torch.quantile(draws, q, dim=0)
        with torch.no_grad():
            mean = self.expected_weights().detach().clone()
        return StickWeights(mean, lower, upper, level)

    def effective_modes(self, threshold: float = DEFAULT_THRESHOLD, num_samples: int = 2000, level: float = 0.9,
                        seed: int = 0) -> EffectiveModes:
        """The number of components whose posterior mean weight exceeds ``threshold`` (at least 1),
        with its posterior distribution from draws of the stick fractions."""
        threshold = check_positive_float("threshold", threshold)
        if threshold >= 1:
            raise ValueError(f"`threshold` must be in (0, 1), got {threshold}.")
        level = _check_level(level)
        with torch.no_grad():
            count = max(1, int((self.expected_weights() > threshold).sum()))
        draws = self.sample_posterior(num_samples, seed=seed)["stick_weights"]
        counts = (draws > threshold).sum(-1).clamp_min(1)
        probs = torch.bincount(counts, minlength=self.truncation + 1).to(self.dtype) / num_samples
        cdf = probs.cumsum(0)
        lower = int(torch.searchsorted(cdf, cdf.new_tensor((1 - level) / 2)))
        upper = int(torch.searchsorted(cdf, cdf.new_tensor((1 + level) / 2)))
        return EffectiveModes(count, probs, float(counts.to(self.dtype).mean()), lower,
                              min(upper, self.truncation), threshold, level)

    @torch.no_grad()
    def pointwise_log_likelihood(self, num_samples: int = 500, *, seed: int = 0,
                                 chunk: int = 100) -> torch.Tensor:
        r""":math:`\log p(\mathbf y_n\mid\theta^{(s)}) = \log\sum_t w^{(s)}_t\,
        \mathcal N(\mathbf y_n\mid\tilde{\mathbf a}_{tn}^\top\mathbf u^{(s)}_t, (\sigma^2 + \lambda_{tn})\mathbf I)`
        for guide draws :math:`\theta^{(s)} = (\mathbf v^{(s)}, \mathbf u^{(s)})`, the assignment summed out
        and :math:`f\mid\mathbf u` integrated per point; in the user's units: ``[S, N]``."""
        return self.posterior_draws(num_samples, seed=seed, chunk=chunk)["log_likelihood"]

    @torch.no_grad()
    def posterior_draws(self, num_samples: int = 500, *, seed: int = 0,
                        chunk: int = 100) -> dict[str, torch.Tensor]:
        r"""Guide draws :math:`\theta^{(s)} = (\alpha^{(s)}, \mathbf v^{(s)}, \mathbf u^{(s)})` and what
        they imply at the N training points (seeded by ``seed``, the global random state left alone):

        * the entries of :meth:`sample_posterior` (``stick_fractions``, ``stick_weights``, ``alpha``);
        * ``log_likelihood`` ``[S, N]`` (user units), :meth:`pointwise_log_likelihood`;
        * ``assignment`` ``[S, N, T]``: the posterior assignment probabilities given the draw,
          :math:`p(z_n = t\mid\mathbf y_n,\theta^{(s)})\propto w^{(s)}_t\,
          \mathcal N(\mathbf y_n\mid\tilde{\mathbf a}_{tn}^\top\mathbf u^{(s)}_t, (\sigma^2 + \lambda_{tn})\mathbf I)`;
        * ``y_rep`` ``[S, N, D]`` (user units): a replicate of every training action from the
          draw's generative model, :math:`z_n\sim\mathrm{Categorical}(\mathbf w^{(s)})`,
          :math:`\mathbf y_n\sim\mathcal N(\tilde{\mathbf a}_{z_n n}^\top\mathbf u^{(s)}_{z_n}, (\sigma^2 + \lambda_{z_n n})\mathbf I)`.

        Averaged over the draws, ``y_rep[:, n]`` is distributed as ``predict(train_x)[n]``.
        """
        num_samples = check_positive_int("num_samples", num_samples)
        draws = self.sample_posterior(num_samples, seed=seed, inducing=True)
        x, y = self.train_inputs, self.train_targets
        kt = self.components.kernel_terms(x)
        total = self.likelihood.noise + kt.lam  # [T, N]
        log_w = draws["stick_weights"].clamp_min(1e-300).log()
        gen = torch.Generator(device=self.device).manual_seed(seed + 1)
        log_lik, assignment, y_rep = [], [], []
        for start in range(0, num_samples, chunk):
            u = draws["u"][start:start + chunk]  # [s, D, T, P]
            mean = torch.einsum("tpn,sdtp->stnd", kt.a, u)
            ll = (-0.5 * torch.log(2 * math.pi * total).unsqueeze(-1)
                  - 0.5 * (y - mean).square() / total.unsqueeze(-1)).sum(-1)  # [s, T, N]
            joint = log_w[start:start + chunk].unsqueeze(-1) + ll
            log_lik.append(torch.logsumexp(joint, dim=-2))
            assignment.append(torch.softmax(joint, dim=-2).mT)  # [s, N, T]
            probs = draws["stick_weights"][start:start + chunk]  # [s, T]
            z = torch.multinomial(probs, x.shape[0], replacement=True, generator=gen)  # [s, N]
            loc = mean.gather(1, z[:, None, :, None].expand(-1, 1, -1, mean.shape[-1]))[:, 0]
            scale = total.mT.gather(1, z.mT).mT.sqrt().unsqueeze(-1)  # [s, N, 1]
            eps = torch.randn(loc.shape, generator=gen, dtype=self.dtype, device=self.device)
            y_rep.append(self.y_transform.inverse(loc + scale * eps))
        draws.pop("u")
        draws["log_likelihood"] = torch.cat(log_lik) - self.y_transform.log_abs_det()
        draws["assignment"] = torch.cat(assignment)
        draws["y_rep"] = torch.cat(y_rep)
        return draws

    def to_inference_data(self, num_samples: int = 250, *, num_chains: int = 4, seed: int = 0,
                          assignments: bool = True):
        """An ``arviz.InferenceData`` of ``num_chains`` chains of ``num_samples`` guide draws each,
        with groups ``posterior``, ``log_likelihood``, ``posterior_predictive``, ``observed_data``
        and ``constant_data`` (see :func:`cgp_gpytorch.dp.to_inference_data`)."""
        return to_inference_data(self, num_samples=num_samples, num_chains=num_chains, seed=seed,
                                 assignments=assignments)

    # ------------------------------------------------------------------ persistence
    def _after_state_change(self) -> None:
        self.components.clear_cache()

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, T={self.truncation}, alpha={'gamma' if self.learn_alpha else float(self.alpha_value)}"


def _check_alpha(alpha) -> float | None:
    if isinstance(alpha, str):
        if alpha.lower() != "gamma":
            raise ValueError(f"`alpha` must be a positive number or 'gamma', got {alpha!r}.")
        return None
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real):
        raise TypeError(f"`alpha` must be a positive number or 'gamma', got {type(alpha).__name__}.")
    return check_positive_float("alpha", alpha)


def _as_targets(y, model: PolicyModel) -> torch.Tensor:
    from .._validation import as_matrix

    return as_matrix("y", y, dtype=model.dtype, device=model.device, columns=model.num_outputs)


def _check_level(level) -> float:
    level = check_positive_float("level", level)
    if level >= 1:
        raise ValueError(f"`level` must be in (0, 1), got {level}.")
    return level


def _scaled_lengthscale_copy(kernel, factor: float):
    import copy

    kernel = copy.deepcopy(kernel)
    kernel.base_kernel.lengthscale = kernel.base_kernel.lengthscale * factor
    return kernel
