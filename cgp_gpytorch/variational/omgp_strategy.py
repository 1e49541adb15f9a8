"""The sparse Overlapping Mixture of GPs as a GPyTorch variational strategy."""

from __future__ import annotations

import math

import torch
from gpytorch import Module
from gpytorch.distributions import MultivariateNormal
from gpytorch.variational import CholeskyVariationalDistribution, VariationalStrategy
from gpytorch.variational._variational_strategy import _VariationalStrategy
from linear_operator.operators import DiagLinearOperator

from .. import settings
from .._linalg import flush_negligible
from .._validation import check_positive_int
from . import _omgp_math as om
from ._prediction_cache import InducingCholeskyCache

__all__ = ["OMGPVariationalStrategy"]


class OMGPVariationalStrategy(_VariationalStrategy):
    r"""M sparse GPs that share their inputs, each data point owned by one of them.

    A GPyTorch variational strategy that wraps a base strategy, as
    :class:`gpytorch.variational.LMCVariationalStrategy` does: a whitened
    :class:`gpytorch.variational.VariationalStrategy` (``base_variational_strategy``) whose
    variational distribution is batched over ``[D, M]`` (D outputs, M components; the D outputs of
    a component share its kernel and its covariance). ``prior_distribution``,
    ``variational_distribution`` and :meth:`kl_divergence` are the base strategy's, batch
    ``[D, M]``; :meth:`kl_divergence` sums over them (as ``LMCVariationalStrategy`` sums over its
    latent functions), so GPyTorch's objectives see the usual pieces. On top it holds

    * ``responsibilities`` — q(Z) as an ``[N, M]`` buffer, :math:`r_{nm} = q(z_{nm} = 1)`;
    * ``mixing_weights`` — the prior :math:`\Pi` as an ``[M]`` buffer (constant over inputs), or,
      with ``gating``, :math:`\Pi(\mathbf x) = \mathrm{softmax}(g(\mathbf x))` per input
      (:meth:`mixing_matrix`; the paper's :math:`\Pi` is an :math:`N \times M` matrix, "typically
      constant for all the inputs");
    * the closed-form E-step of the paper's Appendix B (each update is the exact optimum of its
      factor, so the bound never decreases) and the collapsed bound :math:`J^*` used by the M-step.

    The math is in :mod:`cgp_gpytorch.variational._omgp_math`. Calling the strategy on ``x``
    ``[n, Dx]`` returns q(f(x)): a :class:`gpytorch.distributions.MultivariateNormal` with batch
    shape ``[D, M]`` and event shape ``[n]`` (``prior=True``: the components' prior p(f(x))).

    Example (the strategy of a fitted :class:`~cgp_gpytorch.SparseOMGP`)::

        >>> strategy = model.variational_strategy
        >>> strategy(model.train_inputs).batch_shape      # torch.Size([D, M])
        >>> strategy.kl_divergence().shape                # torch.Size([]): summed over [D, M]
        >>> strategy.responsibilities.shape               # torch.Size([N, M])

    :param model: the :class:`gpytorch.models.ApproximateGP` holding ``covar_module`` (batch ``[M]``).
    :param inducing_points: ``[P, Dx]`` (copied to every component) or ``[M, P, Dx]``.
    :param num_modes: M.
    :param num_outputs: D.
    :param num_data: N, the size of q(Z).
    :param learn_inducing_locations: whether the M-step moves the inducing inputs.
    :param learn_mixing_weights: whether the E-step sets :math:`\Pi` to its optimum
        :math:`\Pi_m = \frac1N\sum_n r_{nm}`; otherwise it stays uniform.
    :param mixing_concentration: :math:`\alpha \ge 1` of a symmetric Dirichlet prior on
        :math:`\Pi`; the E-step then sets :math:`\Pi` to its MAP value
        :math:`\Pi_m = (\sum_n r_{nm} + \alpha - 1) / (N + M(\alpha - 1))`, which keeps a
        component that loses its data from being switched off for good (:math:`\Pi_m = 0` makes
        its responsibilities 0 at every later E-step). 1 (the default) is the maximum-likelihood
        update of the paper.
    :param gating: ``None`` (Π constant over the inputs) or an ``nn.Module`` mapping inputs
        ``[N, Dx]`` to logits ``[N, M]``: then :math:`\Pi_{nm} = \mathrm{softmax}_m g(\mathbf x_n)`,
        the E-step's q(Z) update uses it as the prior and the M-step fits the gate through the
        bound's :math:`-\mathrm{KL}(q(Z)\,\|\,p(Z \mid \mathbf X))` term (a cross-entropy to the
        responsibilities). ``learn_mixing_weights`` concerns the constant Π only;
        ``mixing_concentration`` α > 1 smooths the gate's weights with the same pseudo-counts,
        :math:`\Pi \leftarrow (\Pi + (\alpha - 1)/N) / (1 + M(\alpha - 1)/N)`.
    :param jitter: diagonal jitter for :math:`\mathbf K_{\bar X\bar X}` (default: by dtype at
        the time of each call, see :class:`cgp_gpytorch.settings.cholesky_jitter`).
    """

    def __init__(self, model, inducing_points: torch.Tensor, num_modes: int, num_outputs: int,
                 num_data: int, *, learn_inducing_locations: bool = True,
                 learn_mixing_weights: bool = True, mixing_concentration: float = 1.0,
                 gating: torch.nn.Module | None = None, jitter: float | None = None):
        Module.__init__(self)  # the base strategy holds the inducing points and q(f̄)
        m = check_positive_int("num_modes", num_modes)
        d = check_positive_int("num_outputs", num_outputs)
        n = check_positive_int("num_data", num_data)
        if inducing_points.dim() == 2:
            inducing_points = inducing_points.expand(m, *inducing_points.shape)
        if inducing_points.dim() != 3 or inducing_points.shape[0] != m:
            raise ValueError(
                f"`inducing_points` must have shape [P, Dx] or [{m}, P, Dx], got {list(inducing_points.shape)}."
            )
        num_inducing = inducing_points.shape[-2]
        dtype = inducing_points.dtype
        self._jitter = None if jitter is None else float(jitter)
        variational = CholeskyVariationalDistribution(num_inducing, batch_shape=torch.Size([d, m]))
        self.base_strategy = VariationalStrategy(
            model, inducing_points.clone(), variational,
            learn_inducing_locations=learn_inducing_locations,
            jitter_val=self._jitter if jitter is not None else settings.cholesky_jitter.for_dtype(dtype),
        )
        self.learn_mixing_weights = bool(learn_mixing_weights)
        if (isinstance(mixing_concentration, bool) or not isinstance(mixing_concentration, (int, float))
                or not 1.0 <= mixing_concentration < float("inf")):
            raise ValueError(
                f"`mixing_concentration` must be a finite float >= 1 (1: no prior), got {mixing_concentration!r}."
            )
        self.mixing_concentration = float(mixing_concentration)
        if gating is not None and not isinstance(gating, torch.nn.Module):
            raise TypeError(f"`gating` must be None or an nn.Module [N, Dx] -> [N, M], got {type(gating).__name__}.")
        self.gating = gating
        self.register_buffer("responsibilities", torch.full((n, m), 1.0 / m, dtype=dtype))
        self.register_buffer("mixing_weights", torch.full((m,), 1.0 / m, dtype=dtype))
        self._prediction_cholesky = InducingCholeskyCache()

    # ------------------------------------------------------------------ shapes and GPyTorch API
    @property
    def model(self):
        return self.base_strategy.model

    @property
    def base_variational_strategy(self) -> VariationalStrategy:
        """The wrapped :class:`gpytorch.variational.VariationalStrategy` (batch ``[D, M]``)."""
        return self.base_strategy

    @property
    def prior_distribution(self) -> MultivariateNormal:
        """p(ū) of the whitened inducing values: standard normal, batch ``[D, M]``, event ``[P]``."""
        return self.base_strategy.prior_distribution

    @property
    def variational_distribution(self) -> MultivariateNormal:
        """q(ū) (whitened), batch ``[D, M]``, event ``[P]``: set in closed form by the E-step."""
        return self.base_strategy.variational_distribution

    @property
    def variational_params_initialized(self) -> torch.Tensor:
        return self.base_strategy.variational_params_initialized

    @property
    def jitter(self) -> float:
        """The Cholesky jitter of :math:`\\mathbf K_{\\bar X\\bar X}`: the constructor's ``jitter``
        (or a value set later, e.g. raised by :func:`cgp_gpytorch.fit` after a failed
        factorisation), else :class:`cgp_gpytorch.settings.cholesky_jitter` at the time of the
        call (which defers to ``gpytorch.settings.cholesky_jitter``)."""
        if self._jitter is not None:
            return self._jitter
        return settings.cholesky_jitter.for_dtype(self.responsibilities.dtype)

    @jitter.setter
    def jitter(self, value: float) -> None:
        self._jitter = float(value)

    @property
    def jitter_val(self) -> float:
        """The Cholesky jitter of :math:`\\mathbf K_{\\bar X\\bar X}` (GPyTorch's name for ``jitter``)."""
        return self.jitter

    @jitter_val.setter
    def jitter_val(self, value: float) -> None:
        self.jitter = float(value)

    @property
    def inducing_points(self) -> torch.Tensor:
        """Inducing inputs :math:`\\bar X` ``[M, P, Dx]``."""
        return self.base_strategy.inducing_points

    @property
    def num_modes(self) -> int:
        return self.mixing_weights.shape[0]

    @property
    def num_outputs(self) -> int:
        return self.base_strategy._variational_distribution.variational_mean.shape[0]

    def __call__(self, x: torch.Tensor, prior: bool = False, **kwargs):
        """q(f(x)) (or the prior with ``prior=True``): batch ``[D, M]``, event ``[n]``."""
        return self.base_strategy(x, prior=prior, **kwargs)

    def predictive(self, x: torch.Tensor) -> MultivariateNormal:
        """q(f(x)) computed directly from the closed-form pieces (marginal variances): the same
        distribution as ``strategy(x)`` without GPyTorch's lazy-tensor overhead (a few ms per call,
        which dominates predicting one action). Batch ``[D, M]``, event ``[n]``."""
        kt = self.kernel_terms(x)
        mean, var = om.predictive_moments(kt, *self.whitened_inducing_distribution())
        d = mean.shape[-1]
        return MultivariateNormal(mean.permute(2, 0, 1),
                                  DiagLinearOperator(var.unsqueeze(0).expand(d, *var.shape)))

    def kl_divergence(self) -> torch.Tensor:
        r""":math:`\sum_{m,d}\mathrm{KL}(q(\bar f^{(m)}_d)\,\|\,p(\bar f^{(m)}_d))`, a scalar: the
        KL term of the OMGP bound (the base strategy's ``[D, M]`` KLs, GPyTorch's own
        :func:`torch.distributions.kl_divergence` of the whitened q(ū) and p(ū), summed)."""
        return self.base_strategy.kl_divergence().sum()

    def clear_cache(self) -> None:
        """Forget GPyTorch's cached Cholesky factors (after hyperparameters or q(f̄) changed)."""
        self.base_strategy._clear_cache()
        self._prediction_cholesky.clear()

    def _clear_cache(self) -> None:
        self.clear_cache()

    # ------------------------------------------------------------------ closed-form pieces
    def kernel_terms(self, x: torch.Tensor) -> om.KernelTerms:
        """Kernel quantities at standardised inputs ``x`` ``[N, Dx]``. Without gradient recording
        (predictions, E-steps) the factor of K_uu is reused while the kernel and the inducing
        inputs are unchanged (:mod:`._prediction_cache`)."""
        chol = None
        if not torch.is_grad_enabled():
            chol = self._prediction_cholesky(self.model.covar_module, self.inducing_points, self.jitter)
        return om.kernel_terms(self.model.covar_module, self.inducing_points, x, self.jitter, chol)

    def whitened_inducing_distribution(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current q(f̄) in whitened form: mean ``[M, P, D]``, covariance Cholesky ``[M, P, P]``."""
        vd = self.base_strategy._variational_distribution
        mean = vd.variational_mean.permute(1, 2, 0)
        chol = vd.chol_variational_covar[0].tril()
        return mean, chol

    @torch.no_grad()
    def set_inducing_distribution(self, pt: om.PosteriorTerms) -> None:
        """Write a whitened q(f̄) (from :func:`_omgp_math.posterior_terms`) into the base strategy."""
        vd = self.base_strategy._variational_distribution
        mean = pt.whitened_mean.permute(2, 0, 1)  # [D, M, P]
        chol = pt.whitened_covariance_cholesky()
        vd.variational_mean.copy_(mean)
        vd.chol_variational_covar.copy_(chol.expand_as(vd.chol_variational_covar))
        self.base_strategy.variational_params_initialized.fill_(1)
        self.clear_cache()

    def collapsed_bound(self, x: torch.Tensor, y: torch.Tensor, noise: torch.Tensor,
                        batch: torch.Tensor | None = None) -> torch.Tensor:
        """:math:`J^*` with q(f̄) at its optimum for the current q(Z) (the M-step objective).

        With ``batch`` (indices ``[B]``; ``x``, ``y`` its rows) the collapsed bound of the batch
        with each point counted N/B times (responsibilities scaled by s = N/B, and the assignment
        KL s times the batch's): q(f̄) optimal for the batch, a biased estimate of J* that equals
        it at B = N (see :class:`cgp_gpytorch.settings.minibatch_bound`)."""
        r, mixing = self.responsibilities, self.mixing_matrix(x)
        if batch is None:
            stats = om.weighted_statistics(self.model.covar_module, self.inducing_points, x, r, y,
                                           self.jitter)
            return om.collapsed_bound(*stats, r, mixing, y, noise)
        r = r[batch]
        s = self.responsibilities.shape[0] / batch.shape[0]
        stats = om.weighted_statistics(self.model.covar_module, self.inducing_points, x, s * r, y,
                                       self.jitter)
        # collapsed_bound subtracts KL(s r) = s KL(r) + s log(s) sum(r); keep s KL(r)
        return (om.collapsed_bound(*stats, s * r, mixing, y, noise)
                + s * math.log(s) * r.sum())

    def elbo(self, x: torch.Tensor, y: torch.Tensor, noise: torch.Tensor,
             batch: torch.Tensor | None = None) -> torch.Tensor:
        r"""The uncollapsed bound J(q(f̄), q(Z)) at the stored q(f̄) and q(Z).

        With ``batch`` (indices ``[B]`` into the N points; ``x`` ``[B, Dx]`` and ``y`` ``[B, D]``
        are then the batch's rows) it is the unbiased mini-batch estimate
        :math:`\frac NB\sum_{n\in b}\big[\sum_m r_{nm}\,\mathbb E\log\mathcal N - \mathrm{KL}(q(z_n)\|p(z_n))\big]
        - \mathrm{KL}(q(\bar f)\|p(\bar f))`. (The collapsed bound couples all points and cannot
        be mini-batched; this one is a sum over points for a fixed whitened q(f̄).)

        q(f̄) enters as a constant (detached): the E-step sets it in closed form and the M-step
        does not optimise it, so its gradient would be wasted work.
        """
        r = self.responsibilities
        scale = 1.0
        if batch is not None:
            r = r[batch]
            scale = self.responsibilities.shape[0] / batch.shape[0]
        mean, chol = (t.detach() for t in self.whitened_inducing_distribution())
        stats = om.weighted_statistics(self.model.covar_module, self.inducing_points, x, r, y,
                                       self.jitter)
        data = (om.uncollapsed_data_term(*stats, r, y, noise, mean, chol)
                - om.assignment_kl(r, self.mixing_matrix(x)))
        return scale * data - om.whitened_kl(mean, chol)

    # ------------------------------------------------------------------ E-step
    @torch.no_grad()
    def update_inducing_distribution(self, x, y, noise, kt: om.KernelTerms | None = None):
        """q(f̄) ← its exact optimum given q(Z) (paper Eq. B.1). Returns the bound after it, J*,
        from the whitened pieces (:func:`~._omgp_math.whitened_collapsed_bound`: the value of
        :meth:`collapsed_bound`, with less round-off when K_uu is ill-conditioned)."""
        kt = kt if kt is not None else self.kernel_terms(x)
        pt = om.posterior_terms(kt, self.responsibilities, y, noise)
        self.set_inducing_distribution(pt)
        return om.whitened_collapsed_bound(kt, pt, self.responsibilities, self.mixing_matrix(x), y,
                                           noise)

    @torch.no_grad()
    def update_responsibilities(self, x, y, noise, kt: om.KernelTerms | None = None) -> None:
        r"""q(Z) ← its exact optimum given q(f̄) (paper Eq. B.2):
        :math:`r_{nm} \propto \Pi_m \exp\mathbb E_{q(f^{(m)}_n)}\log\mathcal N(\mathbf y_n\mid\mathbf f^{(m)}_n,\sigma^2)`;
        then :math:`\Pi` ← its optimum if ``learn_mixing_weights``.
        """
        kt = kt if kt is not None else self.kernel_terms(x)
        mean, chol = self.whitened_inducing_distribution()
        ell = om.expected_log_likelihood(kt, mean, chol, y, noise)
        self.responsibilities.copy_(_softmax_with_prior(ell, self.mixing_matrix(x)))
        self.update_mixing_weights(x)

    def mixing_matrix(self, x: torch.Tensor) -> torch.Tensor:
        r"""The prior :math:`\Pi` at inputs ``x`` ``[n, Dx]``: ``[n, M]`` with a gate, else the
        constant ``[M]`` (which broadcasts)."""
        if self.gating is None:
            return self.mixing_weights
        logits = self.gating(x)
        if logits.shape != (x.shape[0], self.num_modes):
            raise ValueError(
                f"`gating` must map [n, Dx] inputs to [n, {self.num_modes}] logits, got {list(logits.shape)}."
            )
        weights = torch.softmax(logits, dim=-1)
        if self.mixing_concentration > 1.0:  # the pseudo-counts of the constant Π's MAP update
            pseudo = (self.mixing_concentration - 1.0) / self.responsibilities.shape[0]
            weights = (weights + pseudo) / (1.0 + self.num_modes * pseudo)
        return weights

    @torch.no_grad()
    def update_mixing_weights(self, x: torch.Tensor | None = None) -> None:
        r"""Π ← its optimum given q(Z) (MAP under the Dirichlet prior), if ``learn_mixing_weights``.

        With a gate (and its inputs ``x``), the gate's output bias b — the constant part of the
        logits — is moved towards its optimum instead: the condition
        :math:`\sum_n \Pi_m(\mathbf x_n) = \sum_n r_{nm}` is solved by iterative scaling,
        :math:`b_m \leftarrow b_m + \log\bar r_m - \log\overline{\Pi_m(\mathbf x)}` (a fresh gate
        then reaches the constant update's Π in one step), and the result is kept only if it
        raises :math:`\sum_{nm} r_{nm}\log\Pi_m(\mathbf x_n)`, so the E-step stays monotone.
        Without this the weights could follow q(Z) only once per M-step, and EM would settle
        where a uniform Π leads it.
        """
        if not self.learn_mixing_weights:
            return
        if self.gating is None:
            counts = self.responsibilities.sum(0) + (self.mixing_concentration - 1.0)
            self.mixing_weights.copy_(counts / counts.sum())
            return
        bias = getattr(self.gating, "output_bias", None)
        if x is None or bias is None:
            return
        r = self.responsibilities

        # Σ r log Π(x) up to q(Z)'s entropy, fixed here: assignment_log_prior without the 1/N
        # and the entropy, kept in this form so the accept test rounds as in the recorded runs
        def fit() -> torch.Tensor:
            return -om.assignment_kl(r, self.mixing_matrix(x))

        start, best = bias.detach().clone(), fit()
        logits = self.gating(x) - bias  # the state-dependent part, fixed here
        target = r.mean(0).clamp_min(1e-12).log()
        for _ in range(GATE_BIAS_ITERATIONS):
            average = torch.softmax(logits + bias, dim=-1).mean(0)
            bias.add_(target - average.clamp_min(1e-300).log())
        if not fit() > best:
            bias.copy_(start)

    def assignment_log_prior(self, x: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        r""":math:`F = \frac1{|R|}\sum_{n\in R}\sum_m r_{nm}\log\Pi_m(\mathbf x_n)`, the mean
        log-prior of the assignments over the rows R (all N by default): the part of
        :math:`-\mathrm{KL}(q(Z)\,\|\,p(Z))` that Π moves. Differentiable in the gate.

        :param x: the standardised training inputs ``[N, Dx]``.
        :param rows: indices into them.
        """
        r = self.responsibilities
        if rows is not None:
            x, r = x[rows], r[rows]
        return (r * self.mixing_matrix(x).clamp_min(1e-300).log()).sum() / r.shape[0]

    def fit_gate(self, x: torch.Tensor, max_iter: int | None = None,
                 rows: torch.Tensor | None = None) -> tuple[float, float]:
        r"""Fit the whole gate to the current q(Z): the gate's M-step, run towards its optimum.

        The gate enters the bound only through :math:`-\mathrm{KL}(q(Z)\,\|\,p(Z\mid\mathbf X))`,
        so with q(Z) fixed its optimum maximises :math:`F` (:meth:`assignment_log_prior`, a
        negative cross-entropy to the responsibilities). L-BFGS with a strong-Wolfe line search
        runs on every trainable parameter of the gate; the result is kept only if :math:`F`
        rose (else the gate is put back), so this never lowers the bound. The constant Π's
        E-step update is this optimum in closed form. A flexible gate can raise :math:`F` far
        past what generalises (it learns which of several valid modes each demonstration took),
        so the iterations are a regulariser: hold rows out (``rows``) to choose them.

        :param x: the standardised training inputs ``[N, Dx]`` (the rows of q(Z)).
        :param max_iter: L-BFGS iterations (default: the gate's ``fit_iterations``; 0 or a model
            without a gate: nothing is done).
        :param rows: fit to these rows of q(Z) only (default: all).
        :returns: :math:`F` on ``rows`` before and after (equal when nothing changed).
        """
        gate = self.gating
        if max_iter is None:
            max_iter = getattr(gate, "fit_iterations", 0)
        max_iter = check_positive_int("max_iter", max_iter, minimum=0)

        def fit() -> torch.Tensor:
            return self.assignment_log_prior(x, rows)

        with torch.no_grad():
            start = float(fit())
        params = [] if gate is None else [p for p in gate.parameters() if p.requires_grad]
        if not max_iter or not params:
            return start, start
        saved = [p.detach().clone() for p in params]
        optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, history_size=GATE_FIT_HISTORY,
                                      line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            loss = -fit()
            loss.backward()
            return loss

        with torch.enable_grad():
            optimizer.step(closure)
        for p in params:
            p.grad = None
        with torch.no_grad():
            end = float(fit())
            if not end > start:  # NaN included
                for p, old in zip(params, saved, strict=True):
                    p.copy_(old)
                end = start
        return start, end

    @torch.no_grad()
    def e_step(self, x: torch.Tensor, y: torch.Tensor, noise: torch.Tensor, *,
               max_iters: int = 100, tol: float = 1e-6) -> list[float]:
        """Alternate the two updates until the bound changes by less than ``tol`` (relative).

        Ends on a q(f̄) update, so q(f̄) is optimal for the final q(Z). Returns the bound after each
        sweep (non-decreasing up to round-off).
        """
        kt = self.kernel_terms(x)
        bounds = [float(self.update_inducing_distribution(x, y, noise, kt))]
        for _ in range(max_iters):
            self.update_responsibilities(x, y, noise, kt)
            bounds.append(float(self.update_inducing_distribution(x, y, noise, kt)))
            if abs(bounds[-1] - bounds[-2]) <= tol * (1.0 + abs(bounds[-1])):
                break
        return bounds


GATE_BIAS_ITERATIONS = 20  # iterative-scaling sweeps per E-step update (each a softmax on [N, M])
GATE_FIT_HISTORY = 20  # L-BFGS memory of fit_gate (the gate has ~1.2k parameters)


def _softmax_with_prior(ell: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    logits = ell + weights.clamp_min(1e-300).log()
    return flush_negligible(torch.softmax(logits, dim=-1))  # no subnormal q(Z): see negligible()
