"""Oracle checks of the sparse OMGP bound and its closed-form E-step."""

import math

import gpytorch
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.variational import _omgp_math as om
from tests.conftest import crossing_lines


class _VanillaExactGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, kernel):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _gpytorch_exact_mll(model: cg.SparseOMGP) -> float:
    """GPyTorch's own exact marginal log likelihood with the OMGP component's hyperparameters."""
    x, y = model.train_inputs, model.train_targets[:, 0]
    omgp_kernel = model.base.gp.covar_module
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()
    kernel.outputscale = omgp_kernel.outputscale[0].detach()
    kernel.base_kernel.lengthscale = omgp_kernel.base_kernel.lengthscale[0].detach()
    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    lik.noise = model.likelihood.noise.detach()
    gp = _VanillaExactGP(x, y, lik, kernel)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, gp)
    gp.train()
    with torch.no_grad():
        return float(mll(gp(x), y)) * x.shape[0]


def _single_component(n, num_inducing):
    x, y, _ = crossing_lines(n=n, seed=3)
    y = torch.sin(3 * x) + 0.1 * y  # unimodal
    return cg.SparseOMGP(x, y, num_modes=1, num_inducing=num_inducing, noise_std=0.2,
                         lengthscale=0.15, learn_inducing_locations=False)


def test_bound_equals_exact_marginal_likelihood_at_one_component():
    # a well-conditioned K (short lengthscale) so that round-off stays far below the 1e-6 tolerance
    with cg.settings.cholesky_jitter(1e-10):
        model = _single_component(n=30, num_inducing=30)
        assert torch.equal(model.responsibilities, torch.ones(30, 1, dtype=torch.float64))
        ours = float(model.objective().detach())
    exact = _gpytorch_exact_mll(model)
    assert ours == pytest.approx(exact, rel=1e-6)


def test_bound_is_below_exact_with_fewer_inducing_points():
    for p in (3, 8, 15):
        model = _single_component(n=30, num_inducing=p)
        assert float(model.objective().detach()) < _gpytorch_exact_mll(model)


def _random_state(m=3, d=2, n=40, p=12, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 4 - 2
    y = torch.randn(n, d, generator=gen, dtype=torch.float64)
    model = cg.SparseOMGP(x, y, num_modes=m, num_inducing=p, init="random", seed=seed,
                          noise_std=0.3, learn_mixing_weights=False)
    resp = torch.softmax(3 * torch.randn(n, m, generator=gen, dtype=torch.float64), -1)
    model.base.strategy.responsibilities.copy_(resp)
    model.base.strategy.mixing_weights.copy_(torch.tensor([0.5, 0.3, 0.2][:m], dtype=torch.float64))
    return model


def _gpytorch_elbo(model) -> torch.Tensor:
    """The uncollapsed bound assembled from GPyTorch's predictive, likelihood and KL."""
    strategy = model.base.strategy
    x, y = model.train_inputs, model.train_targets
    strategy.clear_cache()
    qf = strategy(x)  # batch [D, M], event [N]
    ell = model.likelihood.expected_log_prob(y, qf)  # [N, M]
    r = strategy.responsibilities
    return (r * ell).sum() - strategy.kl_divergence().sum() - om.assignment_kl(r, strategy.mixing_weights)


def test_collapsed_bound_equals_gpytorch_elbo_at_optimal_q_f():
    model = _random_state()
    x, y = model.train_inputs, model.train_targets
    with torch.no_grad():
        collapsed = float(model.base.strategy.update_inducing_distribution(x, y, model.likelihood.noise))
        elbo = float(_gpytorch_elbo(model))
    # GPyTorch adds its jitter to the predictive variance; the agreement is to that level
    assert collapsed == pytest.approx(elbo, rel=1e-6, abs=1e-4)
    assert float(model.base.strategy.elbo(x, y, model.likelihood.noise).detach()) == pytest.approx(collapsed, rel=1e-8)


def test_q_f_update_is_the_exact_optimum():
    """Zero gradient of the (concave) ELBO in the variational parameters at the update."""
    model = _random_state(seed=1)
    x, y = model.train_inputs, model.train_targets
    with torch.no_grad():
        model.base.strategy.update_inducing_distribution(x, y, model.likelihood.noise)
    vd = model.base.strategy.base_strategy._variational_distribution
    elbo = _gpytorch_elbo(model)
    g_mean, g_chol = torch.autograd.grad(elbo, [vd.variational_mean, vd.chol_variational_covar])
    assert g_mean.abs().max() < 1e-6
    assert g_chol.tril().abs().max() < 1e-6
    # and any perturbation lowers it
    with torch.no_grad():
        vd.variational_mean.add_(1e-2 * torch.randn_like(vd.variational_mean))
        assert float(_gpytorch_elbo(model)) < float(elbo)


def test_q_z_update_is_the_exact_optimum():
    model = _random_state(seed=2)
    strategy = model.base.strategy
    x, y, noise = model.train_inputs, model.train_targets, model.likelihood.noise
    with torch.no_grad():
        strategy.update_inducing_distribution(x, y, noise)
        strategy.update_responsibilities(x, y, noise)
    logits = strategy.responsibilities.log().clone().requires_grad_(True)
    mean, chol = (t.detach() for t in strategy.whitened_inducing_distribution())
    kt = strategy.kernel_terms(x)
    with torch.no_grad():
        ell = om.expected_log_likelihood(kt, mean, chol, y, noise)

    def bound(lg):
        r = torch.softmax(lg, -1)
        return (r * ell).sum() - om.assignment_kl(r, strategy.mixing_weights)

    (grad,) = torch.autograd.grad(bound(logits), logits)
    assert grad.abs().max() < 1e-8
    with torch.no_grad():
        assert float(bound(logits + 0.1 * torch.randn_like(logits))) < float(bound(logits))


@pytest.mark.parametrize("learn_weights", [True, False])
def test_e_step_never_decreases_the_bound(learn_weights):
    x, y, _ = crossing_lines(n=80, seed=5)
    model = cg.SparseOMGP(x, y, num_modes=3, num_inducing=15, init="random",
                          learn_mixing_weights=learn_weights)
    bounds = model.e_step(max_iters=50, tol=0.0)
    diffs = torch.tensor(bounds).diff()
    assert len(bounds) > 5
    # round-off of an ill-conditioned K_uu (15 inducing points on a line) is ~1e-8 relative
    assert (diffs >= -1e-7 * abs(bounds[-1])).all(), diffs.min()
    assert bounds[-1] > bounds[0]


def test_empty_component_contributes_nothing():
    """A component that owns no point adds exactly 0 to the bound for any noise level — the
    normaliser term ½·D·Σ log(σ²/r) is accounted for (without it the bound grows as σ → 0)."""
    x, y, _ = crossing_lines(n=30, seed=1)
    one = cg.SparseOMGP(x, y, num_modes=1, num_inducing=10, learn_inducing_locations=False)
    two = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10, learn_inducing_locations=False,
                        learn_mixing_weights=False)
    s2 = two.base.strategy
    s2.responsibilities.copy_(torch.tensor([[1.0, 0.0]], dtype=torch.float64).expand(30, 2))
    s2.mixing_weights.copy_(torch.tensor([0.9, 0.1], dtype=torch.float64))
    two.base.gp.covar_module.outputscale = torch.tensor([1.0, 3.0])
    for noise in (1e-1, 1e-3, 1e-5):
        one.likelihood.noise = noise
        two.likelihood.noise = noise
        expected = float(one.objective().detach()) + 30 * math.log(0.9)
        assert float(two.objective().detach()) == pytest.approx(expected, rel=1e-9)


def test_learned_noise_stays_finite_and_sensible(lines):
    x, y, _ = lines
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=20)
    cg.fit(model, rounds=4, m_steps=150, lr=0.02, progress=False)
    noise_std = float(model.likelihood.noise.detach().sqrt()) * float(model.y_transform.scale)
    assert 0.05 < noise_std < 0.2  # true noise 0.1


def test_direct_predictive_matches_gpytorch_strategy():
    model = _random_state(seed=4)
    strategy = model.base.strategy
    x, y = model.train_inputs, model.train_targets
    with torch.no_grad():
        strategy.update_inducing_distribution(x, y, model.likelihood.noise)
        xs = torch.linspace(-3, 3, 11, dtype=torch.float64).unsqueeze(-1)
        ours, theirs = strategy.predictive(xs), strategy(xs)
    assert ours.mean.shape == theirs.mean.shape == (2, 3, 11)
    assert torch.allclose(ours.mean, theirs.mean, atol=1e-7)
    assert torch.allclose(ours.variance, theirs.variance, atol=1e-6)  # GPyTorch adds its jitter


def test_dirichlet_prior_on_the_mixing_weights():
    """α = 1 is the ML update Π = mean r; α > 1 is the MAP value under Dir(α), which maximises
    Σ_nm r_nm log Π_m + (α - 1) Σ_m log Π_m, and keeps an emptied component's weight positive."""
    x, y, _ = crossing_lines(n=40, seed=2)
    ml = cg.SparseOMGP(x, y, num_modes=3, num_inducing=10)
    resp = torch.tensor([[0.7, 0.3, 0.0]], dtype=torch.float64).expand(40, 3).clone()
    ml.base.strategy.responsibilities.copy_(resp)
    ml.base.strategy.update_mixing_weights()
    torch.testing.assert_close(ml.mixing_weights, resp.mean(0))
    alpha = 5.0
    mp = cg.SparseOMGP(x, y, num_modes=3, num_inducing=10, mixing_concentration=alpha)
    strategy = mp.base.strategy
    strategy.responsibilities.copy_(resp)
    strategy.update_mixing_weights()
    pi = mp.mixing_weights
    assert float(pi[2]) == pytest.approx((alpha - 1) / (40 + 3 * (alpha - 1)))

    def log_posterior(weights):
        return float((resp.sum(0) * weights.log()).sum() + (alpha - 1) * weights.log().sum())

    for delta in ([0.01, -0.01, 0.0], [0.0, 0.01, -0.01], [-0.02, 0.0, 0.02]):
        assert log_posterior(pi) > log_posterior(pi + torch.tensor(delta, dtype=torch.float64))
    with pytest.raises(ValueError, match="mixing_concentration"):
        cg.SparseOMGP(x, y, num_modes=2, mixing_concentration=0.5)
    with pytest.raises(ValueError, match="mixing_concentration"):
        cg.CGPFlow(x, y, num_modes=2, hidden_dims=(8,), mixing_concentration=float("inf"))


@pytest.mark.parametrize("num_inputs", [1, 3])
def test_direct_kernel_matrices_equal_gpytorchs_kernel_with_gradients(num_inputs):
    """The default scaled RBF evaluated directly = GPyTorch's kernel call, values and gradients."""
    from cgp_gpytorch.models._kernels import default_kernel

    torch.manual_seed(0)
    kernel = default_kernel(num_inputs, torch.Size([3]), lengthscale=0.7, outputscale=1.3,
                            dtype=torch.float64)
    kernel.base_kernel.lengthscale = torch.rand(3, 1, num_inputs, dtype=torch.float64) + 0.3
    inducing = torch.randn(3, 6, num_inputs, dtype=torch.float64, requires_grad=True)
    x = torch.randn(9, num_inputs, dtype=torch.float64)
    direct = om.kernel_matrices(kernel, inducing, x)
    xb = x.expand(3, *x.shape)
    reference = (kernel(inducing).to_dense(), kernel(inducing, xb).to_dense(), kernel(xb, diag=True))
    for a, b in zip(direct, reference, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    weights = [torch.randn_like(t) for t in direct]
    params = [inducing, kernel.raw_outputscale, kernel.base_kernel.raw_lengthscale]
    g1 = torch.autograd.grad(sum((w * t).sum() for w, t in zip(weights, direct, strict=True)), params)
    g2 = torch.autograd.grad(sum((w * t).sum() for w, t in zip(weights, reference, strict=True)), params)
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_fast_predictive_equals_gpytorchs_variational_strategy_after_changes():
    x, y, _ = crossing_lines(n=40, seed=3)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=12)
    strategy = model.base.strategy
    xs = torch.linspace(-1.5, 1.5, 7, dtype=torch.float64).unsqueeze(-1)

    def check():
        with torch.no_grad():
            fast = strategy.predictive(xs)
            strategy.clear_cache()
            reference = strategy(xs)  # GPyTorch's own q(f(x))
        torch.testing.assert_close(fast.mean, reference.mean, rtol=1e-8, atol=1e-8)
        torch.testing.assert_close(fast.variance, reference.variance, rtol=1e-8, atol=1e-8)
        return fast.mean

    before = check()
    model.base.gp.covar_module.base_kernel.lengthscale = torch.tensor(0.9)  # hyperparameters change
    model.e_step()
    assert not torch.allclose(check(), before)


def test_collapsed_batch_bound_is_the_bound_of_the_batch_replicated_n_over_b_times():
    """With s = N/B an integer, the batch's collapsed bound with weights s equals J* on a data
    set holding each batch point s times (the oracle); at B = N it is J* itself."""
    model = _random_state(n=12, seed=5)
    strategy, noise = model.base.strategy, model.likelihood.noise
    x, y = model.train_inputs, model.train_targets
    batch = torch.tensor([1, 4, 7, 10])
    with torch.no_grad():
        ours = float(strategy.collapsed_bound(x[batch], y[batch], noise, batch=batch))
        whole = float(strategy.collapsed_bound(x, y, noise, batch=torch.arange(12)))
        assert whole == pytest.approx(float(strategy.collapsed_bound(x, y, noise)), rel=1e-12)
        rows = batch.repeat(3)
        replicated = cg.SparseOMGP(x[rows], y[rows], num_modes=3, num_inducing=12, init="random",
                                   seed=5, noise_std=0.3, learn_mixing_weights=False,
                                   standardize=False)
        replicated.load_state_dict(model.state_dict(), strict=False)
        other = replicated.base.strategy
        other.responsibilities.copy_(strategy.responsibilities[rows])
        reference = float(other.collapsed_bound(x[rows], y[rows], noise))
    assert ours == pytest.approx(reference, rel=1e-7)  # K_uu is ill-conditioned: round-off


def test_minibatch_bound_setting_picks_the_estimate():
    model = _random_state(n=12, seed=6)
    batch = torch.tensor([0, 3, 5, 8])
    with torch.no_grad():
        default = float(model.objective(batch=batch))
        with cg.settings.minibatch_bound("collapsed"):
            collapsed = float(model.objective(batch=batch))
        assert default == pytest.approx(float(model.base.strategy.elbo(
            model.train_inputs[batch], model.train_targets[batch], model.likelihood.noise,
            batch=batch)))
    assert collapsed != pytest.approx(default)
    with pytest.raises(ValueError, match="minibatch_bound"):
        cg.settings.minibatch_bound("exact")
