"""arviz InferenceData of the DP-OMGP: groups, shapes, loo/waic, and the pointwise log-likelihood."""

import arviz as az
import numpy as np
import pytest
import torch

# The draws of a short variational fit leave a few points with Pareto k > 0.6 and a large
# variance of their log density: arviz warns that PSIS-LOO / WAIC are then less reliable. These
# tests check the plumbing and a difference far beyond the standard errors, not that reliability.
pytestmark = [
    pytest.mark.filterwarnings("ignore:Estimated shape parameter of Pareto distribution:UserWarning"),
    pytest.mark.filterwarnings("ignore:For one or more samples the posterior variance:UserWarning"),
]


@pytest.fixture(scope="module")
def idata(fitted_branches):
    model, *_ = fitted_branches[2]
    return model, model.to_inference_data(num_samples=300, seed=0)


def test_groups_and_shapes(idata):
    model, data = idata
    n, t = model.num_data, model.truncation
    assert {"posterior", "log_likelihood", "observed_data", "constant_data"} <= set(data.groups())
    post = data.posterior
    assert post["stick_weights"].shape == (1, 300, t)
    assert post["stick_fractions"].shape == (1, 300, t - 1)
    assert post["alpha"].shape == (1, 300)
    assert post["noise_std"].shape == (1, 300, 1)
    assert post["lengthscale"].shape == (1, 300, t, 1)
    assert post["outputscale"].shape == (1, 300, t)
    assert data.log_likelihood["y"].shape == (1, 300, n)
    assert data.observed_data["y"].shape == (n, 1)
    assert data.constant_data["x"].shape == (n, 1)
    np.testing.assert_allclose(post["stick_weights"].sum("component"), 1.0, rtol=1e-10)
    # point estimates are constant draws, in user units
    noise = float(model.likelihood.noise.detach().sqrt() * model.y_transform.scale)
    np.testing.assert_allclose(post["noise_std"].values, noise)
    assert np.isfinite(data.log_likelihood["y"].values).all()


def test_loo_waic_and_summary_run(idata):
    _, data = idata
    loo = az.loo(data)
    waic = az.waic(data)
    assert np.isfinite(loo.elpd_loo) and np.isfinite(waic.elpd_waic)
    ll = data.log_likelihood["y"].values[0]  # [draw, N]
    lppd = float((np.logaddexp.reduce(ll, axis=0) - np.log(ll.shape[0])).sum())
    assert loo.elpd_loo < lppd and loo.p_loo > 0  # leaving a point out costs
    summary = az.summary(data, var_names=["stick_weights"], kind="stats")
    assert len(summary) == 10 and (summary["mean"] >= 0).all()


def test_pointwise_likelihood_averages_to_the_predictive(fitted_branches):
    """E_θ p(y_n | θ) over guide draws is the predictive density at the training point (the stick
    weights and the inducing values are independent under q, and the Gaussian integral over u is
    exact), so the log-mean-exp of the log-likelihood draws must match ``predict(x).log_prob(y)``."""
    model, x, y, *_ = fitted_branches[2]
    draws = model.pointwise_log_likelihood(num_samples=4000, seed=1)
    assert draws.shape == (4000, model.num_data)
    lppd = torch.logsumexp(draws, 0) - np.log(4000)
    exact = model.predict(x).log_prob(y)
    assert float((lppd - exact).abs().median()) < 0.01
    assert float((lppd - exact).abs().max()) < 0.1


def test_draws_are_seeded_and_leave_the_global_state_alone(fitted_branches):
    model, *_ = fitted_branches[2]
    state = torch.get_rng_state()
    a = model.to_inference_data(num_samples=20, seed=3)
    b = model.to_inference_data(num_samples=20, seed=3)
    assert torch.equal(torch.get_rng_state(), state)
    np.testing.assert_array_equal(a.log_likelihood["y"].values, b.log_likelihood["y"].values)
    c = model.to_inference_data(num_samples=20, seed=4)
    assert not np.array_equal(a.posterior["stick_weights"].values, c.posterior["stick_weights"].values)


def test_loo_prefers_two_modes_to_one_on_crossing_lines(idata):
    """A unimodal fit (T = 1) of two crossing lines is far worse out of sample."""
    import cgp_gpytorch as cg
    from cgp_gpytorch.dp import DirichletProcessOMGP

    model, data = idata
    torch.manual_seed(0)
    single = DirichletProcessOMGP(model.train_x, model.train_y, truncation=1)
    cg.fit(single, progress=False, steps=100)
    one = az.loo(single.to_inference_data(num_samples=300))
    two = az.loo(data)
    assert two.elpd_loo > one.elpd_loo + 3 * float(np.hypot(two.se, one.se))
