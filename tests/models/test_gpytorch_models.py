"""The models as GPyTorch models: base classes, model(x), any GPyTorch kernel, the accessors a
GPyTorch user reaches for, train()/eval(), GPyTorch's settings."""

import copy
import warnings

import gpytorch
import pytest
import torch
from gpytorch.kernels import MaternKernel, PeriodicKernel, RBFKernel, ScaleKernel
from gpytorch.utils.memoize import _is_in_cache_ignore_all_args

import cgp_gpytorch as cg
from cgp_gpytorch.distributions import MixtureOfGPs
from cgp_gpytorch.variational import _omgp_math as om
from tests.conftest import crossing_lines

SMALL_FLOW = {"hidden_dims": (16, 16), "rtol": 1e-5, "atol": 1e-5}
OMGP_BASED = (cg.SparseOMGP, cg.CGPFlow)
EXACT = (cg.ExactGPPolicy, cg.NGGP)
FAST = {cg.SparseOMGP: {"rounds": 2, "m_steps": 10, "lr": 0.02},
        cg.CGPFlow: {"rounds": 2, "m_steps": 4, "lr": 0.01},
        cg.ExactGPPolicy: {"steps": 10}, cg.NGGP: {"steps": 4, "lr": 0.01}}


def _make(cls, x, y, **kwargs):
    if cls in OMGP_BASED:
        kwargs.setdefault("num_modes", 2)
        kwargs.setdefault("num_inducing", 10)
    if cls in (cg.NGGP, cg.CGPFlow):
        kwargs = {**SMALL_FLOW, **kwargs}
    return cls(x, y, **kwargs)


def _kernels(batch):
    return {
        "matern": ScaleKernel(MaternKernel(nu=2.5, batch_shape=batch), batch_shape=batch),
        "periodic": ScaleKernel(PeriodicKernel()),
        "sum": ScaleKernel(RBFKernel()) + ScaleKernel(MaternKernel(nu=0.5)),
        "product": RBFKernel() * PeriodicKernel(),
        "ard": ScaleKernel(RBFKernel(ard_num_dims=2, batch_shape=batch), batch_shape=batch),
    }


@pytest.mark.parametrize("cls", [*OMGP_BASED, *EXACT], ids=lambda c: c.__name__)
def test_gpytorch_base_classes(cls):
    x, y, _ = crossing_lines(n=30, seed=1)
    model = _make(cls, x, y)
    assert isinstance(model, gpytorch.models.GP)
    if cls in OMGP_BASED:
        assert isinstance(model, gpytorch.models.ApproximateGP)
        strategy = model.variational_strategy
        assert isinstance(strategy, gpytorch.variational._VariationalStrategy)
        assert strategy is model.base.strategy
        out = model(x)
        assert isinstance(out, MixtureOfGPs)
        assert isinstance(out.components, gpytorch.distributions.MultivariateNormal)
        assert out.components.batch_shape == (1, 2) and out.components.event_shape == (30,)
        assert model.forward(model.train_inputs).batch_shape == (2,)
    elif cls is cg.ExactGPPolicy:  # the model is GPyTorch's ExactGP, batch [D]
        assert isinstance(model, gpytorch.models.ExactGP)
        assert model.gp is model
        assert isinstance(model.likelihood, gpytorch.likelihoods._GaussianLikelihoodBase)
        # train_inputs in user units (what model(x) takes), train_targets standardised [D, N]
        assert len(model.train_inputs) == 1 and torch.equal(model.train_inputs[0], model.train_x)
        assert torch.equal(model.train_targets, model.y_transform(model.train_y).mT)
        assert model(*model.train_inputs).batch_shape == (model.num_outputs,)
        assert dict(model.named_children())["covar_module"] is model.covar_module
    else:  # NGGP holds GPyTorch's ExactGP of its latents on the standardised data, batch [D]
        gp = model.gp
        assert isinstance(gp, gpytorch.models.ExactGP) and not isinstance(model, gpytorch.models.ExactGP)
        assert gp.likelihood is model.gaussian
        assert isinstance(gp.likelihood, gpytorch.likelihoods._GaussianLikelihoodBase)
        assert torch.equal(gp.train_inputs[0], model.train_inputs)
        assert torch.equal(gp.train_targets, model.train_latents.mT)
        assert gp(*gp.train_inputs).batch_shape == (model.num_outputs,)
    assert isinstance(model.likelihood, gpytorch.likelihoods.Likelihood)


@pytest.mark.parametrize("cls", [*OMGP_BASED, *EXACT], ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", ["matern", "periodic", "sum", "product", "ard"])
def test_any_gpytorch_kernel(cls, name):
    """Every model trains with any GPyTorch kernel, predicts, and saves/loads it exactly."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(30, 2, generator=gen, dtype=torch.float64) * 2 - 1
    y = torch.sign(torch.rand(30, 1, generator=gen, dtype=torch.float64) - 0.5) * x[:, :1]
    batch = torch.Size([2]) if cls in OMGP_BASED else torch.Size([1])
    kernel = _kernels(batch)[name]
    model = _make(cls, x, y, kernel=kernel)
    assert type(model.covar_module) is type(kernel) and model.covar_module is not kernel
    cg.fit(model, progress=False, **FAST[cls])
    pred = model.predict(x[:5])
    assert torch.isfinite(pred.log_prob(y[:5])).all()


def test_kernel_save_load(tmp_path):
    x, y, _ = crossing_lines(n=30, seed=1)
    kernel = ScaleKernel(MaternKernel(nu=1.5, batch_shape=torch.Size([2])), batch_shape=torch.Size([2]))
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10, kernel=kernel)
    cg.fit(model, progress=False, **FAST[cg.SparseOMGP])
    model.save(tmp_path / "m.pt")
    again = cg.load(tmp_path / "m.pt")  # safe loading: no trusted=True needed
    assert type(again.covar_module.base_kernel) is MaternKernel
    # GPyTorch's own load hooks are back where a fresh kernel has them
    fresh = ScaleKernel(MaternKernel(nu=1.5, batch_shape=torch.Size([2])), batch_shape=torch.Size([2]))
    hooked = [bool(m._load_state_dict_pre_hooks) for m in fresh.modules()]
    assert any(hooked)
    assert [bool(m._load_state_dict_pre_hooks) for m in again.covar_module.modules()] == hooked
    assert torch.equal(again.predict(x).log_prob(y), model.predict(x).log_prob(y))


def test_bad_kernels():
    x, y, _ = crossing_lines(n=30, seed=1)
    with pytest.raises(TypeError, match="kernel"):
        cg.SparseOMGP(x, y, kernel="rbf")
    with pytest.raises(TypeError, match="kernel"):
        cg.ExactGPPolicy(x, y, kernel=torch.nn.Linear(1, 1))
    with pytest.raises(ValueError, match="batch_shape"):
        cg.SparseOMGP(x, y, num_modes=2, kernel=RBFKernel(batch_shape=torch.Size([3])))


@pytest.mark.parametrize("batched", [False, True])
def test_fused_rbf_statistics_equal_the_generic_kernel_path(batched):
    """The default kernel's fused statistics against GPyTorch's kernel call under autograd
    (``settings.fused_rbf_statistics(False)``): the same bound and gradients to 1e-8."""
    x, y, _ = crossing_lines(n=50, seed=4)
    y = torch.cat([y, 0.3 * y - x], dim=-1)
    model = cg.SparseOMGP(x, y, num_modes=3, num_inducing=12)
    cg.fit(model, progress=False, rounds=1, m_steps=5, lr=0.02)
    batch = torch.arange(0, 50, 2) if batched else None
    params = model.base.hyperparameters()

    def value_and_grads():
        value = model.objective(batch=batch)
        return value.detach(), torch.autograd.grad(value, params)

    fused, g_fused = value_and_grads()
    with cg.settings.fused_rbf_statistics(False):
        plain, g_plain = value_and_grads()
    assert float(fused) == pytest.approx(float(plain), rel=1e-8)
    for a, b in zip(g_fused, g_plain, strict=True):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-8 * float(b.abs().max()))


@pytest.mark.parametrize("cls", OMGP_BASED, ids=lambda c: c.__name__)
def test_mixture_accessors(cls):
    x, y, _ = crossing_lines(n=30, seed=1)
    model = _make(cls, x, y, num_modes=3)
    assert model.num_modes == 3
    r = model.responsibilities
    assert r.shape == (30, 3) and torch.allclose(r.sum(-1), torch.ones(30, dtype=r.dtype))
    assert model.mixing_weights.shape == (3,)
    assert torch.equal(model.responsibilities, model.variational_strategy.responsibilities)


def test_num_modes_after_auto():
    x, y, _ = crossing_lines(n=60, seed=2)
    model = cg.SparseOMGP(x, y, num_modes="auto", num_inducing=10)
    assert model.num_modes == model.num_modes_chosen == model.responsibilities.shape[-1]


@pytest.mark.parametrize("cls", EXACT, ids=lambda c: c.__name__)
def test_train_and_eval_mean_what_they_mean_in_gpytorch(cls):
    """Exact models: model(x) is the prior in training mode, the posterior in evaluation mode."""
    x, y, _ = crossing_lines(n=30, seed=1)
    model = _make(cls, x, y)
    model.train()
    prior = model(x)
    assert torch.equal(prior.mean, torch.zeros_like(prior.mean))
    xs = model.x_transform(model.train_x)
    k = model.covar_module(xs.expand(model.num_outputs, -1, -1)).to_dense()
    assert torch.allclose(prior.covariance_matrix, k)
    model.eval()
    with torch.no_grad():
        posterior = model(x)
    assert not torch.allclose(posterior.mean, torch.zeros_like(posterior.mean))
    assert bool((posterior.variance < prior.variance.detach()).all())


def test_old_state_dicts_with_a_copy_of_the_bound_load():
    """A state dict with the components and likelihood copied under base.mll. loads into the
    same state."""
    x, y, _ = crossing_lines(n=30, seed=1)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    cg.fit(model, progress=False, **FAST[cg.SparseOMGP])
    state = model.state_dict()
    old = dict(state)
    for key, value in state.items():
        for part in ("base.gp.", "base.likelihood."):
            if key.startswith(part):
                old["base.mll." + ("model." if part == "base.gp." else "likelihood.")
                    + key[len(part):]] = value.clone() + 1.0
    fresh = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    fresh.load_state_dict(old)
    fresh.eval()
    assert torch.equal(fresh.predict(x).log_prob(y), model.predict(x).log_prob(y))


def test_nggp_state_dicts_without_the_gps_copy_of_the_likelihood_load(tmp_path):
    """A state dict with the likelihood only under the model's own key (no ``gp.likelihood.``
    entries: a model file that holds the likelihood once) loads into the same model and
    the same predictions; so does the model's own file."""
    x, y, _ = crossing_lines(n=30, seed=1)
    cls = cg.NGGP
    model = _make(cls, x, y)
    cg.fit(model, progress=False, **FAST[cls])
    old = {k: v for k, v in model.state_dict().items() if not k.startswith("gp.likelihood.")}
    assert len(old) < len(model.state_dict())
    fresh = _make(cls, x, y)
    fresh.load_state_dict(old)
    fresh._after_state_change()
    fresh.eval()
    assert torch.equal(fresh.predict(x).log_prob(y), model.predict(x).log_prob(y))
    model.save(tmp_path / "m.pt")
    loaded = cg.load(tmp_path / "m.pt")
    assert torch.equal(loaded.predict(x).log_prob(y), model.predict(x).log_prob(y))


def _with_the_gps_in_a_submodule(state):
    """An ExactGPPolicy state dict in the layout with the GPs in a submodule ``gp``: the kernel
    under ``gp.covar_module.``, the likelihood under ``likelihood.`` and again under
    ``gp.likelihood.``."""
    old = {}
    for key, value in state.items():
        if key.startswith("covar_module."):
            old["gp." + key] = value
        else:
            old[key] = value
            if key.startswith("likelihood."):
                old["gp." + key] = value.clone()
    return old


def test_exact_gp_policy_files_with_the_gps_in_a_submodule_load(tmp_path):
    """Model files and state dicts of the layout with the GPs in a submodule ``gp`` load into
    the same state and predictions (``gp.covar_module.*`` become ``covar_module.*``); a key of
    neither layout is reported."""
    x, y, _ = crossing_lines(n=30, seed=1)
    model = cg.ExactGPPolicy(x, y)
    cg.fit(model, progress=False, **FAST[cg.ExactGPPolicy])
    state = model.state_dict()
    old = _with_the_gps_in_a_submodule(state)
    assert any(k.startswith("gp.covar_module.") for k in old) and not any(
        k.startswith("covar_module.") for k in old)
    fresh = cg.ExactGPPolicy(x, y)
    fresh.load_state_dict(old)
    fresh._after_state_change()
    assert fresh.state_dict().keys() == state.keys()
    assert all(torch.equal(fresh.state_dict()[k], v) for k, v in state.items())
    fresh.eval()
    assert torch.equal(fresh.predict(x).log_prob(y), model.predict(x).log_prob(y))
    # a file written with that layout (the same file format, only the state's keys differ)
    writer = copy.deepcopy(model)
    writer.state_dict = lambda: old
    writer.save(tmp_path / "old.pt")
    loaded = cg.load(tmp_path / "old.pt")
    assert torch.equal(loaded.predict(x).log_prob(y), model.predict(x).log_prob(y))
    with pytest.raises(RuntimeError, match="gp.mean_module"):
        cg.ExactGPPolicy(x, y).load_state_dict({**old, "gp.mean_module.raw_constant": torch.zeros(1)})


def test_gpytorch_cholesky_jitter_is_honoured():
    x, y, _ = crossing_lines(n=30, seed=1)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    strategy = model.variational_strategy
    assert strategy.jitter == 1e-8
    with gpytorch.settings.cholesky_jitter(double_value=1e-3):
        assert strategy.jitter == 1e-3
        wide = model.predict(x).log_prob(y)
    assert not torch.allclose(wide, model.predict(x).log_prob(y))
    explicit = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10, jitter=1e-6)
    with gpytorch.settings.cholesky_jitter(double_value=1e-3):
        assert explicit.variational_strategy.jitter == 1e-6


@pytest.mark.parametrize("cls", EXACT, ids=lambda c: c.__name__)
def test_fast_pred_var_takes_loves_cache(cls):
    """Under gpytorch.settings.fast_pred_var the exact GPs' posterior variances come from
    GPyTorch's LOVE cache, built once and reused: at this size (Cholesky root) equal to the plain
    posterior to round-off; with Lanczos (max_cholesky_size below N) within LOVE's tolerance,
    the means still the Cholesky solve."""
    x, y, _ = crossing_lines(n=60, seed=2)
    model = _make(cls, x, y)
    cg.fit(model, progress=False, **FAST[cls])
    gp = model.gp
    model.eval()
    xs = torch.linspace(-1.0, 1.0, 11, dtype=x.dtype).unsqueeze(-1)
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(0)  # Lanczos' initial vector
        plain = model(xs)
        assert not _is_in_cache_ignore_all_args(gp.prediction_strategy, "covar_cache")
        with gpytorch.settings.fast_pred_var():
            fast = model(xs)
            strategy = gp.prediction_strategy
            assert _is_in_cache_ignore_all_args(strategy, "covar_cache")
            cache = strategy.covar_cache
            pred = model.predict(xs[:3])  # predict takes it too
            assert gp.prediction_strategy is strategy and strategy.covar_cache is cache
        assert torch.allclose(fast.mean, plain.mean, rtol=1e-12, atol=1e-14)
        assert torch.allclose(fast.variance, plain.variance, rtol=1e-8, atol=1e-12)
        assert torch.allclose(pred.log_prob(y[:3]), model.predict(xs[:3]).log_prob(y[:3]), rtol=1e-8)
        gp.clear_cache()
        with gpytorch.settings.fast_pred_var(), gpytorch.settings.max_cholesky_size(10):
            love = model(xs)
            assert _is_in_cache_ignore_all_args(gp.prediction_strategy, "covar_cache")
    assert torch.allclose(love.mean, plain.mean, rtol=1e-10, atol=1e-12)
    assert torch.allclose(love.variance, plain.variance, rtol=1e-3)
    assert not torch.allclose(love.variance, plain.variance, rtol=1e-12, atol=0.0)  # Lanczos ran


def test_exact_gp_cholesky_jitter_is_gpytorchs_rule():
    """A factorisation of K + σ²I that fails is retried with gpytorch.settings.cholesky_jitter
    on the diagonal, on the fused path as on GPyTorch's: the objective is that of
    K + σ²I + jitter·I, and another jitter gives another value."""
    x, y = crossing_lines(n=40, seed=3)[:2]
    model = cg.ExactGPPolicy(x, y, outputscale=1e14, lengthscale=3.0)  # not p.d. in float64
    xs = model.x_transform(x).expand(1, -1, -1)
    with torch.no_grad():
        a = model.covar_module(xs).to_dense() + model.likelihood.noise.reshape(-1, 1, 1) * torch.eye(
            40, dtype=x.dtype)
        assert int(torch.linalg.cholesky_ex(a).info.max()) > 0
        values = {}
        for jitter in (10.0, 100.0):
            reference = torch.distributions.MultivariateNormal(
                torch.zeros(40, dtype=x.dtype), a[0] + jitter * torch.eye(40, dtype=x.dtype)
            ).log_prob(model.train_targets[0])
            with gpytorch.settings.cholesky_jitter(double_value=jitter), warnings.catch_warnings():
                warnings.simplefilter("ignore", gpytorch.utils.warnings.NumericalWarning)
                for fused in (True, False):
                    with cg.settings.fused_exact_gp(fused):
                        values[jitter, fused] = float(model.objective())
                        assert values[jitter, fused] == pytest.approx(float(reference), rel=1e-4)
        assert values[10.0, True] != pytest.approx(values[100.0, True], rel=1e-2)
    # the closed form on its own: a singular covariance and no noise
    ones = torch.ones(5, 5, dtype=torch.float64)
    t = torch.linspace(-1.0, 1.0, 5, dtype=torch.float64).unsqueeze(0)
    for jitter in (1e-3, 1e-1):
        with gpytorch.settings.cholesky_jitter(double_value=jitter):
            value = cg.mlls.exact_log_marginal(ones, t, torch.zeros(()))
        reference = torch.distributions.MultivariateNormal(
            torch.zeros(5, dtype=torch.float64), ones + jitter * torch.eye(5, dtype=torch.float64)
        ).log_prob(t[0])
        assert float(value) == pytest.approx(float(reference), rel=1e-10)


def test_strategy_kl_is_gpytorchs():
    x, y, _ = crossing_lines(n=30, seed=1)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    strategy = model.variational_strategy
    with torch.no_grad():
        kl = torch.distributions.kl_divergence(strategy.variational_distribution,
                                               strategy.prior_distribution)
        assert kl.shape == (1, 2)
        assert float(strategy.kl_divergence()) == pytest.approx(float(kl.sum()), rel=1e-12)
        mean, chol = strategy.whitened_inducing_distribution()
        assert float(strategy.kl_divergence()) == pytest.approx(float(om.whitened_kl(mean, chol)),
                                                               rel=1e-8)
