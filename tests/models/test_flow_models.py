"""NGGP and CGP-Flow: Algorithm 1, the flow likelihood, errors and options."""

import gpytorch
import pytest
import torch

import cgp_gpytorch as cg
from tests.conftest import crossing_lines

SMALL = {"hidden_dims": (16, 16)}
#: the CGP-Flow's joint EM rounds alone: without the default schedule's base fit and held-out rows
JOINT = {"base_schedule": False, "validation": False}


@pytest.fixture(scope="module")
def data():
    x, y, _ = crossing_lines(n=50, seed=7)
    return x, y


def test_em_bound_increases_over_rounds(data):
    model = cg.CGPFlow(*data, num_modes=2, num_inducing=12, **SMALL)
    history = cg.fit(model, rounds=4, m_steps=25, lr=0.01, progress=False, **JOINT)
    first_e = [b[-1] for b in history.e_step_bounds]
    assert history.round_objective[-1] > history.round_objective[0]
    assert first_e[-1] > first_e[0]
    for bounds in history.e_step_bounds:  # each E-step is monotone on fixed latents
        assert all(b2 >= b1 - 1e-6 * abs(b1) for b1, b2 in zip(bounds, bounds[1:], strict=False))


def test_objective_is_base_bound_plus_log_det(data):
    model = cg.CGPFlow(*data, num_modes=2, num_inducing=12, **SMALL)
    with torch.no_grad():
        latents, logdet = model.head.inverse(model.train_targets, model.train_x)
        noise = model.base.likelihood.noise
        expected = model.variational_strategy.collapsed_bound(model.train_inputs, latents, noise) + logdet.sum()
        assert float(model.objective()) == pytest.approx(float(expected), rel=1e-10)
    nggp = cg.NGGP(*data, **SMALL)
    with torch.no_grad():
        latents, logdet = nggp.head.inverse(nggp.train_targets, nggp.train_x)
        gp = nggp.gp  # GPyTorch's ExactGP of the latents, and GPyTorch's mll on it
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(gp.likelihood, gp)
        exact = mll(gp.forward(*gp.train_inputs), latents.mT).sum() * nggp.num_data
        assert float(nggp.objective()) == pytest.approx(float(exact + logdet.sum()), rel=1e-10)


def test_base_learning_rate_is_a_fraction_of_the_flows(data):
    model = cg.CGPFlow(*data, num_modes=2, base_lr_ratio=0.1, **SMALL)
    groups = model.parameter_groups(2e-3)
    assert [g["lr"] for g in groups] == pytest.approx([2e-3, 2e-4])
    flow_ids = {id(p) for p in model.head.parameters()}
    assert all(id(p) in flow_ids for p in groups[0]["params"])
    variational = {id(p) for p in model.base.strategy.base_strategy._variational_distribution.parameters()}
    assert not any(id(p) in variational for p in groups[1]["params"])  # q(f̄) is set by the E-step


def test_minibatch_m_step_runs_and_improves(data):
    model = cg.CGPFlow(*data, num_modes=2, num_inducing=12, **SMALL)
    before = float(model.objective().detach())
    cg.fit(model, rounds=2, m_steps=30, lr=0.01, batch_size=16, progress=False, **JOINT)
    assert float(model.objective().detach()) > before


def test_prediction_tolerance_override(data):
    model = cg.CGPFlow(*data, num_modes=2, **SMALL)
    cg.fit(model, rounds=1, m_steps=20, lr=0.02, progress=False, **JOINT)
    x = torch.zeros(5, 1, dtype=torch.float64)
    y = torch.ones(5, 1, dtype=torch.float64)
    counts = {}
    for tol in (1e-2, 1e-7):
        model.head.flow.reset_nfe()
        model.predict(x, rtol=tol, atol=tol).log_prob(y)
        counts[tol] = model.head.flow.nfe_forward
    assert counts[1e-2] < counts[1e-7]
    with cg.settings.ode_tolerance(rtol=1e-2, atol=1e-2):
        model.head.flow.reset_nfe()
        model.predict(x).log_prob(y)
        assert model.head.flow.nfe_forward == counts[1e-2]
    with pytest.raises(TypeError, match="flow models only"):
        cg.SparseOMGP(*data).predict(x, rtol=1e-3)


def test_solver_failure_raises_typed_error_and_keeps_last_good_state(data):
    # a tolerance that needs more than 2 solver steps
    model = cg.CGPFlow(*data, num_modes=2, **{**SMALL, "rtol": 1e-5, "atol": 1e-5})
    cg.fit(model, rounds=1, m_steps=5, progress=False, **JOINT)
    good = model.snapshot()
    model.head.flow.max_num_steps = 2
    with pytest.raises(cg.SolverError, match="max_num_steps"):
        cg.fit(model, rounds=1, m_steps=5, progress=False, **JOINT)
    for key, value in good.items():
        assert torch.equal(model.state_dict()[key], value), key


def test_nan_dynamics_raise_solver_error(data, monkeypatch):
    model = cg.NGGP(*data, **SMALL)
    with torch.no_grad():  # every evaluation of the dynamics returns NaN
        model.head.flow.dynamics.layers[-1].linear.bias.fill_(float("nan"))
    with pytest.raises(cg.SolverError):
        cg.fit(model, steps=3, progress=False)


@pytest.mark.parametrize("condition", ["mlp", "function"])
def test_condition_extractors(data, condition):
    x, y = data
    if condition == "mlp":
        cond = cg.MLPCondition(1, 3, hidden=(8,))
    else:
        cond = cg.FunctionCondition(lambda s: torch.cat([s, s.square()], -1), out_dim=2)
    model = cg.CGPFlow(x, y, num_modes=2, condition=cond, **SMALL)
    assert model.head.flow.context_dim == cond.out_dim
    cg.fit(model, rounds=1, m_steps=5, progress=False, **JOINT)
    if condition == "mlp":
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in cond.parameters())
    assert model.predict(x[:3]).log_prob(y[:3]).shape == (3,)


def test_flow_model_bad_arguments(data):
    x, y = data
    with pytest.raises(ValueError, match="num_modes"):
        cg.CGPFlow(x, y, num_modes=0)
    with pytest.raises(TypeError, match="rnode"):
        cg.NGGP(x, y, rnode="strong")
    with pytest.raises(ValueError):
        cg.NGGP(x, y, rtol=-1.0)
    with pytest.raises(ValueError, match="activation"):
        cg.CGPFlow(x, y, activation="sigmoidal")
    with pytest.raises(ValueError, match="method"):
        cg.NGGP(x, y, method="rk4")  # the flow solves with dopri5 only
    with pytest.raises(ValueError, match="condition"):
        cg.NGGP(x, y, condition=cg.FunctionCondition(lambda s: s.sum(), out_dim=1))
    with pytest.raises(ValueError, match="batch_size"):
        cg.fit(cg.NGGP(x, y, **SMALL), batch_size=8)


def test_rnode_regularisation_enters_the_objective(data):
    plain = cg.NGGP(*data, **SMALL, seed=3)
    reg = cg.NGGP(*data, **SMALL, seed=3, rnode=1.0)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # the same dynamics in both, with enough motion for positive penalties
        for p in plain.head.flow.dynamics.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    reg.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a, b = float(plain.objective()), float(reg.objective())
        penalty = float(reg.head.regularization())
    assert penalty > 0
    assert b == pytest.approx(a - reg.num_data * penalty, rel=1e-6)


@pytest.mark.parametrize("kind", ["NGGP", "CGPFlow"])
def test_flow_models_built_alike_are_alike_and_leave_the_global_generator(data, kind):
    cls = getattr(cg, kind)
    extra = {"num_modes": 2, "num_inducing": 12} if kind == "CGPFlow" else {}
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a, b = (cls(*data, seed=5, **extra, **SMALL) for _ in range(2))
    assert torch.equal(torch.random.get_rng_state(), before)  # the caller's stream is untouched
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    other = cls(*data, seed=6, **extra, **SMALL)
    weight = "head.flow.odefunc.dynamics.layers.0.linear.weight"
    assert not torch.equal(other.state_dict()[weight], a.state_dict()[weight])


@pytest.mark.parametrize("cls, kwargs, schedule", [
    (cg.CGPFlow, {"num_modes": 2, "num_inducing": 12}, {"rounds": 2, "m_steps": 3, **JOINT}),
    (cg.NGGP, {}, {"steps": 6, "decay_every": 3}),
])
def test_round_nfe_records_count_every_training_evaluation(cls, kwargs, schedule, data, monkeypatch):
    """``History.extras`` NFE per round add up to every flow evaluation of ``fit`` except the one
    solve of the training points that ends it (the final E-step's or the NGGP's cached latents)."""
    from cgp_gpytorch.flows.odefunc import CNFODEFunc

    tally = [0, 0]
    reset = CNFODEFunc.reset_nfe

    def counting_reset(self):
        tally[0] += self.nfe_forward
        tally[1] += self.nfe_backward
        reset(self)

    model = cls(*data, **kwargs, **SMALL)
    monkeypatch.setattr(CNFODEFunc, "reset_nfe", counting_reset)
    model.head.flow.reset_nfe()  # construction's evaluations
    tally[:] = [0, 0]
    history = cg.fit(model, lr=0.01, progress=False, **schedule)
    assert sum(history.extras["nfe_forward"]) == tally[0]
    assert sum(history.extras["nfe_backward"]) == tally[1]
    after = (model.head.flow.nfe_forward, model.head.flow.nfe_backward)  # after the last round
    model.head.flow.reset_nfe()
    with torch.no_grad():  # what fit does after it: one solve of the training points
        model.head.inverse(model.train_targets, model.train_x)
    assert after == (model.head.flow.nfe_forward, 0)


def test_component_samples_are_the_base_components_pushed_through_the_flow(data):
    """``FlowMixture.component_sample``: pulled back through the flow (each with its own state's
    condition), every column is the draw of its base component that the same random numbers
    give; the OMGP's ``GaussianMixture.component_sample`` draws each component."""
    model = cg.CGPFlow(*data, num_modes=2, num_inducing=12, **SMALL)
    cg.fit(model, rounds=1, m_steps=15, lr=0.02, progress=False, **JOINT)
    x = torch.linspace(-0.9, 0.9, 5, dtype=torch.float64).unsqueeze(-1)
    policy = model.predict(x)
    torch.manual_seed(3)
    actions = policy.component_sample(torch.Size([4]))
    assert actions.shape == (4, 5, 2, 1)
    torch.manual_seed(3)
    latents = policy.base.component_sample(torch.Size([4]))  # [4, n, M, D], standardised
    head = model.head
    y_std = (actions - policy.shift) / policy.scale
    context = policy.context.unsqueeze(-2).expand(4, 5, 2, -1)  # state i's condition in row i
    back, _ = head.flow.inverse(y_std.to(head.flow_dtype), context.to(head.flow_dtype))
    torch.testing.assert_close(back.to(latents.dtype), latents, atol=1e-4, rtol=0)
    assert not torch.allclose(y_std, latents, atol=1e-3)  # the trained flow is not the identity
    # push: the same map for latents of any leading shape, in standardised units
    torch.testing.assert_close(policy.push(latents.movedim(-2, -3)).movedim(-3, -2), y_std,
                               atol=1e-10, rtol=1e-8)
    omgp = cg.SparseOMGP(*data, num_modes=2, num_inducing=12)
    mixture = omgp.predict(x)
    draws = mixture.component_sample(torch.Size([4000]))
    torch.testing.assert_close(draws.mean(0), mixture.component_means, atol=0.1, rtol=0)
