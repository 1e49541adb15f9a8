"""cg.Policy: a trained model as ``policy(obs) -> action``."""

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.distributions import FlowMixture


@pytest.fixture(scope="module")
def omgp():
    x, y, _ = cg.datasets.crossing_lines(n=60, seed=0)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    cg.fit(model, rounds=2, m_steps=5, progress=False)
    return model


@pytest.fixture(scope="module")
def flow():
    x, y, _ = cg.datasets.crossing_lines(n=40, seed=1)
    model = cg.CGPFlow(x, y, num_modes=2, num_inducing=8, hidden_dims=(8,), rtol=1e-6,
                       atol=1e-6)
    cg.fit(model, rounds=1, m_steps=5, lr=0.05, progress=False)
    return model


@pytest.fixture(scope="module")
def gated():
    x, y, _ = cg.datasets.changing_modality(n=80, seed=0)
    model = cg.SparseOMGP(x, y, num_modes=4, num_inducing=10, mixing="state",
                           gate_fit_iterations=50)
    cg.fit(model, rounds=2, m_steps=20, progress=False)
    return model


STATES = torch.linspace(-0.9, 0.9, 7, dtype=torch.float64).unsqueeze(-1)


def mixture_parts(model, x):
    pred = model.predict(x)
    base = pred.base if isinstance(pred, FlowMixture) else pred
    return pred, base


@pytest.mark.parametrize("name", ["omgp", "flow"])
def test_mode_is_the_most_probable_components_action(name, request):
    model = request.getfixturevalue(name)
    pred, base = mixture_parts(model, STATES)
    top = base.weights.argmax(-1)
    latent = base.component_means[torch.arange(len(STATES)), top]
    want = pred.push(latent) * pred.scale + pred.shift if isinstance(pred, FlowMixture) else latent
    got = model.as_policy(selection="mode")(STATES)
    torch.testing.assert_close(got, want)
    # deterministic, and one state at a time gives the same actions (to the flow solver's
    # error: a solve of one state chooses its own steps)
    single = model.as_policy(selection="mode")
    tol = {} if not isinstance(pred, FlowMixture) else {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(torch.stack([single(s) for s in STATES]), want, **tol)


def test_sample_draws_the_predictive_distribution(omgp):
    x = torch.full((4000, 1), 0.6, dtype=torch.float64)
    draws = omgp.as_policy(seed=3)(x)[:, 0]
    pred = omgp.predict(x[:1])
    # the two branches y = ±x are drawn in proportion to their weights
    w = pred.weights[0]
    means = pred.component_means[0, :, 0]
    near = (draws[:, None] - means).abs().argmin(-1)
    for m in range(2):
        share = (near == m).double().mean()
        assert abs(share - w[m]) < 5 * (w[m] * (1 - w[m]) / len(x)).sqrt()
    assert abs(draws.mean() - pred.mean[0, 0]) < 5 * pred.variance[0, 0].sqrt() / len(x) ** 0.5


@pytest.mark.parametrize("selection", ["sample", "mode"])
def test_sticky_keeps_the_component_while_it_is_valid(gated, selection):
    policy = gated.as_policy(selection=selection, sticky=True, min_weight=0.2, seed=1)
    x = torch.linspace(0.05, 3.95, 30, dtype=torch.float64)
    episodes = torch.zeros(16, 1, dtype=torch.float64)  # 16 episodes in lock-step
    previous, switched = None, 0
    for s in x:
        policy(episodes + s)
        m = policy.components
        weights = gated.mixing_matrix(episodes + s)
        valid = weights >= torch.minimum(torch.tensor(0.2, dtype=weights.dtype),
                                         weights.max(-1, keepdim=True).values)
        assert valid.gather(-1, m[:, None]).all()  # the chosen components are valid
        if previous is not None:
            kept = valid.gather(-1, previous[:, None])[:, 0]
            assert torch.equal(m[kept], previous[kept])  # a valid component is kept
            switched += int((~kept).sum())
        previous = m
    assert switched > 0  # the gate does turn components off along x (the rule was exercised)
    policy.reset()
    assert policy.components is None


def test_sticky_with_constant_weights_keeps_the_first_component(omgp):
    policy = omgp.as_policy(sticky=True, seed=0)
    batch = torch.zeros(50, 1, dtype=torch.float64)
    policy(batch - 0.8)
    first = policy.components.clone()
    assert 0 < first.float().mean() < 1  # both components were drawn
    for s in torch.linspace(-0.7, 0.9, 9):
        actions = policy(batch + s)
        assert torch.equal(policy.components, first)
        means = omgp.predict(batch[:1] + s).component_means[0, :, 0]
        # every action is near its kept component's mean (the branches are far apart here)
        if abs(float(s)) > 0.5:
            assert torch.equal((actions[:, 0, None] - means).abs().argmin(-1), first)
    with pytest.raises(ValueError, match="`obs`.*call reset"):
        policy(batch[:3])


@pytest.mark.parametrize("name", ["omgp", "flow"])
@pytest.mark.parametrize("selection,sticky", [("sample", False), ("sample", True), ("mode", True)])
def test_save_load_gives_identical_actions(name, selection, sticky, request, tmp_path):
    model = request.getfixturevalue(name)
    policy = model.as_policy(selection=selection, sticky=sticky, action_space=(-0.5, 0.7),
                             seed=4, info={"note": [1, 2]})
    path = tmp_path / "policy.pt"
    policy.save(path)
    loaded = cg.load(path)
    assert isinstance(loaded, cg.Policy) and loaded.settings() == policy.settings()
    for p in (policy, loaded):
        p.reset(seed=9)
    for s in (-0.5, 0.1, 0.8):
        obs = np.full((5, 1), s)
        np.testing.assert_array_equal(policy(obs), loaded(obs))
    # a model file without policy settings still loads as the model
    model.save(tmp_path / "model.pt")
    assert isinstance(cg.load(tmp_path / "model.pt"), cg.PolicyModel)


@pytest.mark.parametrize("name", ["omgp", "flow"])
def test_temperature_scales_every_draws_deviation_from_its_components_mean(name, request):
    model = request.getfixturevalue(name)
    pred, base = mixture_parts(model, STATES)
    rows = torch.arange(len(STATES))
    deviations = {}
    for tau in (1.0, 0.3):
        policy = model.as_policy(temperature=tau, seed=2)
        policy(STATES)  # the latent draw is mean + tau * sigma * eps with the same eps, m
        m = policy.components
        policy.reset(seed=2)
        if isinstance(pred, FlowMixture):  # compare in the latent space: invert the flow
            y = (policy(STATES) - pred.shift) / pred.scale
            latent, _ = model.head.inverse(y, STATES)
        else:
            latent = policy(STATES)
        deviations[tau] = latent - base.component_means[rows, m]
    torch.testing.assert_close(deviations[0.3], 0.3 * deviations[1.0], rtol=1e-3, atol=1e-5)


def test_clipping_and_output_kinds(omgp):
    from gymnasium.spaces import Box

    policy = omgp.as_policy(action_space=Box(-0.3, 0.2, (1,), np.float32), seed=0)
    obs = np.linspace(-1, 1, 200)[:, None]
    out = policy(obs)
    assert out.dtype == np.float32 and out.shape == (200, 1)
    assert out.min() >= -0.3 and out.max() <= 0.2
    unclipped = omgp.as_policy(seed=0)(obs)
    np.testing.assert_allclose(out, np.clip(unclipped, -0.3, 0.2).astype(np.float32))
    one = policy(np.array([0.5]))
    assert isinstance(one, np.ndarray) and one.shape == (1,)
    t = policy(torch.tensor([[0.5], [0.1]], dtype=torch.float64))
    assert isinstance(t, torch.Tensor) and t.shape == (2, 1) and t.dtype == torch.float64


def test_observation_selection_reads_raw_observations(omgp):
    policy = omgp.as_policy(selection="mode", observation={"state": [1]})
    plain = omgp.as_policy(selection="mode")
    raw = {"state": np.array([9.0, 0.4, -3.0]), "other": np.zeros(2)}
    np.testing.assert_array_equal(policy(raw), plain(np.array([0.4])))
    batch = {"state": np.array([[9.0, 0.4, -3.0], [1.0, -0.2, 0.0]])}
    np.testing.assert_array_equal(policy(batch), plain(np.array([[0.4], [-0.2]])))
    indexed = omgp.as_policy(selection="mode", observation=[2])
    np.testing.assert_array_equal(indexed(np.array([5.0, 5.0, 0.4])), plain(np.array([0.4])))
    # a tensor is selected on its own device, as the array is
    rows = torch.tensor([[5.0, 5.0, 0.4], [1.0, 2.0, -0.2]], dtype=torch.float64)
    np.testing.assert_array_equal(indexed(rows).numpy(), indexed(rows.numpy()))
    np.testing.assert_array_equal(indexed(rows[0]).numpy(), plain(np.array([0.4])))


def test_bad_options_name_the_argument(omgp):
    with pytest.raises(ValueError, match="`selection`"):
        omgp.as_policy(selection="mean")
    with pytest.raises(TypeError, match="`sticky`"):
        omgp.as_policy(sticky=1)
    with pytest.raises(ValueError, match="`min_weight`"):
        omgp.as_policy(min_weight=1.0)
    with pytest.raises(ValueError, match="`temperature`"):
        omgp.as_policy(temperature=0)
    with pytest.raises(ValueError, match="`action_space`.*low <= high"):
        omgp.as_policy(action_space=(1.0, 0.0))
    with pytest.raises(TypeError, match="`action_space`"):
        omgp.as_policy(action_space="box")
    with pytest.raises(TypeError, match="`model`"):
        cg.Policy(object())
    policy = omgp.as_policy()
    with pytest.raises(ValueError, match="`obs` must give states"):
        policy(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="`obs`.*NaN"):
        policy(np.array([np.nan]))
