"""The K_uu Cholesky factor cached between predictions: reused while nothing changed, never stale."""

import torch

import cgp_gpytorch as cg
from cgp_gpytorch.variational import _omgp_math as om
from tests.conftest import crossing_lines


def _fitted(seed=0):
    x, y, _ = crossing_lines(60, seed=seed)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    cg.fit(model, rounds=1, m_steps=3, progress=False)
    return model


def _fresh_predictive(model, xs):
    """The predictive computed from scratch, without the cache."""
    s = model.base.strategy
    with torch.no_grad():
        kt = om.kernel_terms(model.base.gp.covar_module, s.inducing_points, xs, s.jitter)
        return om.predictive_moments(kt, *s.whitened_inducing_distribution())


def _cached_predictive(model, xs):
    with torch.no_grad():
        q = model.base.strategy.predictive(xs)
    return q.mean, q.variance


def _count_factorisations(monkeypatch):
    calls = []
    original = om.inducing_cholesky

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(om, "inducing_cholesky", counting)
    return calls


def test_predictions_reuse_the_factor_and_follow_every_change(monkeypatch):
    model = _fitted()
    model.eval()
    xs = torch.linspace(-2, 2, 7, dtype=torch.float64).unsqueeze(-1)
    calls = _count_factorisations(monkeypatch)
    first = model.predict(xs).mean
    assert torch.equal(model.predict(xs).mean, first) and len(calls) == 1  # reused

    def assert_fresh():
        mean, var = _fresh_predictive(model, xs)
        cached_mean, cached_var = _cached_predictive(model, xs)
        assert torch.allclose(cached_mean, mean.permute(2, 0, 1), rtol=1e-12, atol=1e-12)
        assert torch.allclose(cached_var[0], var, rtol=1e-12, atol=1e-12)

    kernel = model.base.gp.covar_module
    # GPyTorch's initialize writes through .data (no version bump): the cache must still see it
    kernel.base_kernel.lengthscale = kernel.base_kernel.lengthscale * 1.3
    n = len(calls)
    assert not torch.allclose(model.predict(xs).mean, first)
    assert len(calls) == n + 1
    assert_fresh()
    with torch.no_grad():  # an in-place edit of the inducing inputs
        model.base.strategy.inducing_points.add_(0.05)
    assert_fresh()
    state = model.snapshot()
    model.base.gp.covar_module.outputscale = 2.0
    assert_fresh()
    model.restore(state)  # load_state_dict, then the model's own cache clearing
    assert_fresh()


def test_a_differentiable_prediction_factorises_afresh(monkeypatch):
    model = _fitted(seed=1)
    xs = torch.zeros(3, 1, dtype=torch.float64)
    with torch.no_grad():
        model.base.strategy.predictive(xs)
    calls = _count_factorisations(monkeypatch)
    q = model.base.strategy.predictive(xs)  # grad enabled: gradients must reach the kernel
    q.mean.sum().backward()
    assert len(calls) == 1
    assert model.base.gp.covar_module.raw_outputscale.grad is not None
