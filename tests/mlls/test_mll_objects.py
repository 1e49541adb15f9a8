"""The objectives as GPyTorch marginal log likelihoods: a training loop written by hand with them
is the loop of ``cg.fit``; GPyTorch's own objects give the same values."""

import copy

import gpytorch
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.variational import _omgp_math as om
from tests.conftest import crossing_lines

SMALL_FLOW = {"hidden_dims": (16, 16), "rtol": 1e-6, "atol": 1e-6}


def _data(n=40, d=1):
    x, y, _ = crossing_lines(n=n, seed=3)
    if d > 1:
        y = torch.cat([y, 0.5 * y + 0.1 * x], dim=-1)
    return x, y


def _models():
    x, y = _data()
    return {
        "SparseOMGP": (lambda: cg.SparseOMGP(x, y, num_modes=2, num_inducing=10), x, y,
                       {"rounds": 2, "m_steps": 4, "lr": 0.02}),
        "CGPFlow": (lambda: cg.CGPFlow(x, y, num_modes=2, num_inducing=10, **SMALL_FLOW), x, y,
                    {"rounds": 2, "m_steps": 3, "lr": 0.01}),
        "ExactGPPolicy": (lambda: cg.ExactGPPolicy(x, y), x, y,
                          {"steps": 6, "lr": 0.05, "decay_every": 3, "lr_decay": 0.5}),
        "NGGP": (lambda: cg.NGGP(x, y, **SMALL_FLOW), x, y,
                 {"steps": 4, "lr": 0.01, "decay_every": 2, "lr_decay": 0.5}),
    }


def _hand_written_loop(model, x, y, opts):
    """The training loop a GPyTorch user writes: E-step (EM models), then Adam on -mll."""
    mll = {cg.SparseOMGP: cg.mlls.OMGPBound, cg.CGPFlow: cg.mlls.CGPFlowBound,
           cg.ExactGPPolicy: cg.mlls.ExactGPMarginalLogLikelihood,
           cg.NGGP: cg.mlls.NGGPMarginalLogLikelihood}[type(model)]
    if isinstance(model, (cg.SparseOMGP, cg.CGPFlow)):
        mll = mll(model.likelihood, model, num_data=y.shape[0])
        periods = [(r, opts["m_steps"]) for r in range(opts["rounds"])]
    else:
        mll = mll(model.likelihood, model)
        periods = [(r, opts["decay_every"]) for r in range(opts["steps"] // opts["decay_every"])]
    values = []
    model.train()
    if isinstance(model, cg.ExactGPPolicy):  # GPyTorch's loop: the model is an ExactGP
        assert isinstance(model, gpytorch.models.ExactGP)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    for index, steps in periods:
        if isinstance(model, (cg.SparseOMGP, cg.CGPFlow)):
            model.e_step()
        lr = opts["lr"] * opts.get("lr_decay", 0.9) ** index
        optimizer = torch.optim.Adam(model.parameter_groups(lr), fused=True)
        for _ in range(steps):
            optimizer.zero_grad()
            if isinstance(model, cg.ExactGPPolicy):
                output = model(*model.train_inputs)
                loss = -mll(output, model.train_targets).sum()
            else:
                loss = -mll(model(x), y)
            loss.backward()
            optimizer.step()
            values.append(-float(loss.detach()) * y.shape[0])
    return values


@pytest.mark.parametrize(("name", "fused"), [
    ("SparseOMGP", True), ("CGPFlow", True), ("ExactGPPolicy", True), ("ExactGPPolicy", False),
    ("NGGP", True)])
def test_a_hand_written_gpytorch_loop_is_cg_fit(name, fused):
    """For ExactGPPolicy the hand-written loop is GPyTorch's ExactMarginalLogLikelihood on the
    model's ExactGP; cg.fit with the closed-form path (``fused_exact_gp`` on) or GPyTorch's
    (off) matches it."""
    make, x, y, opts = _models()[name]
    by_fit, by_hand = make(), make()
    opts = dict(opts)
    if name in ("SparseOMGP", "CGPFlow"):
        opts["lr_decay"] = 0.9
    # the CGP-Flow's joint EM rounds, without the default schedule's base fit and held-out rows
    extra = {"base_schedule": False, "validation": False} if name == "CGPFlow" else {}
    with cg.settings.fused_exact_gp(fused):
        history = cg.fit(by_fit, progress=False, keep_best=False, **opts, **extra)
    values = _hand_written_loop(by_hand, x, y, opts)
    assert len(values) == len(history.objective)
    assert values == pytest.approx(history.objective, rel=1e-8, abs=1e-8)


@torch.no_grad()
def test_mll_is_the_objective_per_point():
    x, y = _data()
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    mll = cg.mlls.OMGPBound(model.likelihood, model, num_data=x.shape[0])
    assert float(mll(model(x), y)) * x.shape[0] == pytest.approx(float(model.objective()), rel=1e-12)
    batch = torch.arange(0, 40, 3)
    value = mll(model(x[batch]), y[batch], batch=batch)
    assert float(value) * x.shape[0] == pytest.approx(float(model.objective(batch=batch)), rel=1e-12)


@pytest.mark.parametrize("flow", [False, True], ids=["OMGP", "CGPFlow"])
def test_uncollapsed_bound_from_gpytorch_pieces_equals_the_fused_one(flow):
    """The uncollapsed bound from the likelihood's responsibility-weighted expected_log_prob
    and the strategy's kl_divergence (GPyTorch's route) equals the fused statistics' value, on
    all points and on a mini-batch; right after an E-step it equals the collapsed bound."""
    x, y = _data(d=2)
    if flow:
        model = cg.CGPFlow(x, y, num_modes=2, num_inducing=10, **SMALL_FLOW)
        cls = cg.mlls.CGPFlowBound
    else:
        model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
        cls = cg.mlls.OMGPBound
    model.e_step()
    plain = cls(model.likelihood, model, collapsed=False)
    collapsed = cls(model.likelihood, model)
    with torch.no_grad():
        a = float(plain(model(x), y))
        b = float(collapsed(model(x), y))
        assert a == pytest.approx(b, rel=1e-8)
        batch = torch.tensor([0, 5, 7, 11, 30, 33])
        minibatch = float(plain(model(x[batch]), y[batch], batch=batch))
        assert minibatch == pytest.approx(float(collapsed(model(x[batch]), y[batch], batch=batch)),
                                          rel=1e-8)


def test_gpytorch_variational_elbo_with_the_assignment_kl_is_the_uncollapsed_bound():
    """GPyTorch's own VariationalELBO on the OMGP (the responsibilities passed to the
    likelihood), minus the assignment KL per point, is OMGPBound(collapsed=False)."""
    x, y = _data()
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    model.e_step()
    n = x.shape[0]
    strategy = model.variational_strategy
    elbo = gpytorch.mlls.VariationalELBO(model.likelihood, model, num_data=n)
    with torch.no_grad():
        q = model(x).components
        theirs = elbo(q, model.train_targets, responsibilities=strategy.responsibilities)
        theirs = theirs - om.assignment_kl(strategy.responsibilities, strategy.mixing_weights) / n
        ours = cg.mlls.OMGPBound(model.likelihood, model, collapsed=False)(model(x), y)
    assert float(theirs) == pytest.approx(float(ours), rel=1e-10)


@pytest.mark.parametrize("d", [1, 2])
def test_gpytorch_exact_marginal_log_likelihood_agrees(d):
    """ExactGPPolicy is a gpytorch ExactGP: GPyTorch's ExactMarginalLogLikelihood on it
    (batch [D]) gives the model's objective and its gradients, both on the fused and on
    GPyTorch's path, and its posterior in evaluation mode is the closed-form Cholesky
    predictive."""
    x, y = _data(d=d)
    model = cg.ExactGPPolicy(x, y)
    with torch.no_grad():
        model.covar_module.base_kernel.lengthscale = torch.linspace(0.3, 0.6, d).reshape(d, 1, 1)
    assert isinstance(model, gpytorch.models.ExactGP)
    assert model.train_inputs[0].shape == (x.shape[0], x.shape[1])
    assert model.train_targets.shape == (d, x.shape[0])
    assert torch.equal(model.train_inputs[0], x)
    assert torch.equal(model.train_targets, model.y_transform(y).mT)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    theirs = mll(model(*model.train_inputs), model.train_targets).sum() * x.shape[0]
    g_theirs = torch.autograd.grad(theirs, params)
    for fused in (True, False):
        with cg.settings.fused_exact_gp(fused):
            assert float(model.mll(model(x), y).detach()) * x.shape[0] == pytest.approx(float(theirs.detach()), rel=1e-10)
            ours = model.objective()  # what cg.fit maximises
            assert float(ours.detach()) == pytest.approx(float(theirs.detach()), rel=1e-8)
            for a, b in zip(torch.autograd.grad(ours, params), g_theirs, strict=True):
                assert torch.allclose(a, b, rtol=1e-8, atol=1e-10)
    with torch.no_grad():
        # the posterior against the closed form  K_*ᵀ(K + σ²I)⁻¹y,  k_** - K_*ᵀ(K + σ²I)⁻¹K_*
        model.eval()
        xs = torch.linspace(-1.0, 1.0, 7, dtype=x.dtype).unsqueeze(-1).expand(7, x.shape[1])
        post = model(xs)
        xt, xq = model.x_transform(x), model.x_transform(xs)
        k = model.covar_module(xt.expand(d, *xt.shape)).to_dense()
        k_s = model.covar_module(xt.expand(d, *xt.shape), xq.expand(d, *xq.shape)).to_dense()
        k_ss = model.covar_module(xq.expand(d, *xq.shape), diag=True)
        a = k + model.likelihood.noise.reshape(-1, 1, 1) * torch.eye(x.shape[0], dtype=x.dtype)
        mean = (k_s.mT @ torch.linalg.solve(a, model.train_targets.unsqueeze(-1))).squeeze(-1)
        var = k_ss - (k_s * torch.linalg.solve(a, k_s)).sum(-2)
    assert torch.allclose(post.mean, mean, rtol=1e-8, atol=1e-10)
    assert torch.allclose(post.variance, var, rtol=1e-8, atol=1e-10)


def test_exact_gp_predictions_use_cholesky_above_max_cholesky_size():
    """Above GPyTorch's default max_cholesky_size (800) predict and the objective still go
    through the Cholesky factor: the same numbers as with the size raised by hand."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(900, 1, generator=g, dtype=torch.float64)
    y = torch.sin(6 * x) + 0.1 * torch.randn(900, 1, generator=g, dtype=torch.float64)
    model = cg.ExactGPPolicy(x, y)
    xs = torch.linspace(0.0, 1.0, 5, dtype=torch.float64).unsqueeze(-1)
    with cg.settings.fused_exact_gp(False), torch.no_grad():
        objective = float(model.objective())
        pred = model.predict(xs)
        with gpytorch.settings.max_cholesky_size(10_000):
            model.clear_cache()
            assert float(model.objective()) == pytest.approx(objective, rel=1e-12)
            again = model.predict(xs)
    assert torch.allclose(pred.mean, again.mean, rtol=1e-12, atol=1e-12)
    assert torch.allclose(pred.variance, again.variance, rtol=1e-12, atol=1e-14)


def test_mll_needs_the_models_output():
    x, y = _data()
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    with pytest.raises(TypeError, match="model\\(x\\)"):
        model.mll(torch.zeros(3), y)
    with pytest.raises(ValueError, match="rows"):
        model.mll(model(x[:10]), y[:10])
    with pytest.raises(ValueError, match="num_data"):
        cg.mlls.OMGPBound(model.likelihood, model, num_data=0)
    exact = cg.ExactGPPolicy(x, y)
    with pytest.raises(TypeError, match="MultivariateNormal"):
        exact.mll(model(x), y)


def test_fit_keeps_the_mll_of_the_model():
    x, y = _data()
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    assert isinstance(model.mll, cg.mlls.OMGPBound) and model.mll is model.mll
    assert "mll" not in dict(model.named_children())
    copied = copy.deepcopy(model)
    assert copied.mll.model is copied
