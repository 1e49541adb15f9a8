"""State-dependent mixing weights (``mixing="state"``, :class:`StateGating`)."""

import math

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.variational.gating import StateGating
from tests.conftest import crossing_lines


def _ending_branch(n=120, seed=0):
    """Two branches for x < 0, one (y = 1) for x >= 0."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 4 - 2
    lower = (torch.rand(n, 1, generator=gen, dtype=torch.float64) < 0.5) & (x < 0)
    y = torch.where(lower, -1.0, 1.0) + 0.05 * torch.randn(n, 1, generator=gen, dtype=torch.float64)
    return x, y


def test_a_fresh_gate_is_the_constant_prior():
    """A new gate has no state dependence: uniform if Π is not learned, else the constant
    model's Π (its bias is fitted from the initial q(Z)); the bounds are then the same."""
    x, y, _ = crossing_lines(n=50, seed=1)
    fixed = cg.SparseOMGP(x, y, num_modes=3, num_inducing=10, mixing="state",
                          learn_mixing_weights=False)
    uniform = cg.SparseOMGP(x, y, num_modes=3, num_inducing=10, learn_mixing_weights=False)
    torch.testing.assert_close(fixed.mixing_matrix(x), torch.full((50, 3), 1 / 3, dtype=torch.float64))
    gated = cg.SparseOMGP(x, y, num_modes=3, num_inducing=10, mixing="state")
    constant = cg.SparseOMGP(x, y, num_modes=3, num_inducing=10)
    torch.testing.assert_close(gated.mixing_matrix(x), constant.mixing_weights.expand(50, -1))
    with torch.no_grad():
        assert float(fixed.objective()) == pytest.approx(float(uniform.objective()), rel=1e-10)
        assert float(gated.objective()) == pytest.approx(float(constant.objective()), rel=1e-10)


def test_e_step_never_decreases_the_bound_with_a_gate():
    x, y, _ = crossing_lines(n=60, seed=2)
    model = cg.SparseOMGP(x, y, num_modes=3, num_inducing=12, init="random", mixing="state")
    with torch.no_grad():
        for p in model.base.strategy.gating.parameters():
            p.normal_(0.0, 0.5)  # a non-trivial, fixed Π(x)
    bounds = torch.tensor(model.e_step(max_iters=40, tol=0.0))
    assert (bounds.diff() >= -1e-7 * bounds[-1].abs()).all()
    assert bounds[-1] > bounds[0]


def test_the_gate_learns_where_a_branch_ends():
    x, y = _ending_branch()
    constant = cg.SparseOMGP(x, y, num_modes=2, num_inducing=15)
    gated = cg.SparseOMGP(x, y, num_modes=2, num_inducing=15, mixing="state")
    for model in (constant, gated):
        cg.fit(model, rounds=4, m_steps=150, lr=0.02, progress=False)
    states = torch.tensor([[-1.5], [1.5]], dtype=torch.float64)
    pi = gated.mixing_matrix(states)
    assert 0.25 < float(pi[0].min()) and float(pi[1].max()) > 0.85  # both modes left, one right
    # where one branch remains the constant Π wastes the ended component's share
    xt = torch.full((200, 1), 1.5, dtype=torch.float64)
    yt = 1.0 + 0.05 * torch.randn(200, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    nll_gated = -float(gated.predict(xt).log_prob(yt).mean())
    nll_constant = -float(constant.predict(xt).log_prob(yt).mean())
    assert nll_gated < nll_constant - 0.2


def test_gated_models_save_and_load_exactly(tmp_path):
    x, y = _ending_branch(n=40)
    for model in (cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state"),
                  cg.CGPFlow(x, y, num_modes=2, num_inducing=8, mixing="state", hidden_dims=(8,),
                             rtol=1e-3, atol=1e-3)):
        cg.fit(model, rounds=1, m_steps=5, progress=False)
        path = tmp_path / f"{type(model).__name__}.pt"
        model.save(path)
        loaded = cg.load(path)
        xs = torch.linspace(-2, 2, 5, dtype=torch.float64).unsqueeze(-1)
        torch.testing.assert_close(loaded.mixing_matrix(xs), model.mixing_matrix(xs))
        ys = torch.zeros(5, 1, dtype=torch.float64)
        with torch.no_grad():
            torch.testing.assert_close(loaded.predict(xs).log_prob(ys), model.predict(xs).log_prob(ys))


def test_gating_errors():
    x, y, _ = crossing_lines(n=30, seed=0)
    with pytest.raises(ValueError, match="mixing"):
        cg.SparseOMGP(x, y, num_modes=2, mixing="per-state")
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state")
    model.base.strategy.gating = StateGating(1, 3).double()  # wrong number of modes
    with pytest.raises(ValueError, match="gating"):
        model.objective()


def test_the_e_step_fits_a_fresh_gates_bias_as_it_fits_the_constant_weights():
    """With the state dependence still zero, the gate's bias update is the constant Π's
    closed-form update: same E-step, same bounds, Π(x) = Π at every state."""
    x, y = _ending_branch(n=60, seed=4)  # branch sizes ≈ 3 : 1
    constant = cg.SparseOMGP(x, y, num_modes=2, num_inducing=12, init="random")
    gated = cg.SparseOMGP(x, y, num_modes=2, num_inducing=12, init="random", mixing="state")
    b_constant = constant.e_step(max_iters=30, tol=0.0)
    b_gated = gated.e_step(max_iters=30, tol=0.0)
    common = min(len(b_gated), len(b_constant))  # both stop once a sweep changes nothing
    assert common > 5
    assert b_gated[:common] == pytest.approx(b_constant[:common], rel=1e-9, abs=1e-9)
    expected = constant.mixing_weights.expand(60, -1)
    assert float(constant.mixing_weights.min()) < 0.4  # Π moved away from uniform
    torch.testing.assert_close(gated.mixing_matrix(x), expected, rtol=1e-8, atol=1e-10)


def test_a_gate_at_learning_rate_ratio_zero_is_the_paper_model():
    x, y = _ending_branch(n=80)
    constant = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    gated = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10, mixing="state", gate_lr_ratio=0.0)
    for model in (constant, gated):
        cg.fit(model, rounds=2, m_steps=20, lr=0.02, progress=False)
    with torch.no_grad():
        assert float(gated.objective()) == pytest.approx(float(constant.objective()), rel=1e-8)
    # and at the default ratio the gate does learn the state dependence
    learning = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10, mixing="state")
    cg.fit(learning, rounds=2, m_steps=20, lr=0.02, progress=False)
    pi = learning.mixing_matrix(torch.tensor([[-1.5], [1.5]], dtype=torch.float64))
    assert float((pi[0] - pi[1]).abs().max()) > 0.05
    with pytest.raises(ValueError, match="lr_ratio"):
        StateGating(1, 2, lr_ratio=-1.0)


@pytest.mark.parametrize("cls", [cg.SparseOMGP, cg.CGPFlow])
def test_the_gate_learning_rate_ratio_sets_the_gate_group_and_survives_saving(cls, tmp_path):
    """``gate_lr_ratio``: the gate's parameter group runs at that fraction of the base's rate
    (in a CGP-Flow the base's is ``base_lr_ratio`` of the flow's); a saved model keeps it."""
    x, y = _ending_branch(n=40)
    extra = {"hidden_dims": (8,)} if cls is cg.CGPFlow else {}
    model = cls(x, y, num_modes=2, num_inducing=8, mixing="state", gate_lr_ratio=2.5, **extra)
    gate = {id(p) for p in model.base.strategy.gating.parameters()}
    groups = model.parameter_groups(0.01)
    gate_lr = [g["lr"] for g in groups if {id(p) for p in g["params"]} == gate]
    base = 0.01 * (model.base_lr_ratio if cls is cg.CGPFlow else 1.0)
    assert gate_lr == [pytest.approx(2.5 * base)]
    model.save(tmp_path / "gated.pt")
    assert cg.load(tmp_path / "gated.pt").base.strategy.gating.lr_ratio == 2.5
    with pytest.raises(ValueError, match="gate_lr_ratio"):
        cls(x, y, num_modes=2, num_inducing=8, mixing="state", gate_lr_ratio=-1.0, **extra)


def test_models_with_a_gate_built_alike_are_alike():
    """The gate's hidden layers are initialised from the model's ``seed`` (the same model twice,
    the same fit), and building one leaves the caller's global generator where it was."""
    x, y = _ending_branch(n=40)
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a, b = (cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state", seed=3)
            for _ in range(2))
    assert torch.equal(torch.random.get_rng_state(), before)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    other = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state", seed=4)
    assert not torch.equal(other.base.strategy.gating.net[0].weight, a.base.strategy.gating.net[0].weight)
    histories = [cg.fit(m, rounds=2, m_steps=5, progress=False).objective for m in (a, b)]
    assert histories[0] == histories[1]


def _step_responsibilities(x):
    """q(Z) that is a function of the state: mode 0 left of 0, mode 1 right of it."""
    left = (x[:, 0] < 0).to(x.dtype)
    return torch.stack([left, 1 - left], dim=-1)


def test_fit_gate_fits_the_gate_to_the_responsibilities_and_never_lowers_their_log_prior():
    """The gate's exact M-step: with q(Z) fixed to a step in the state, a fresh (uniform) gate
    fitted by ``fit_gate`` follows the step; the mean log-prior F of the assignments rises from
    log(1/2), a second fit never lowers it, and 0 iterations change nothing."""
    x, y = _ending_branch(n=80, seed=5)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10, mixing="state",
                          learn_mixing_weights=False)
    strategy = model.base.strategy
    strategy.responsibilities.copy_(_step_responsibilities(model.train_inputs))
    before = [p.detach().clone() for p in strategy.gating.parameters()]
    assert model.fit_gate(0) == pytest.approx((math.log(0.5), math.log(0.5)))
    assert all(torch.equal(p, q) for p, q in zip(strategy.gating.parameters(), before, strict=True))
    start, end = model.fit_gate(200)
    assert start == pytest.approx(math.log(0.5)) and end > -0.05
    pi = model.mixing_matrix(torch.tensor([[-1.0], [1.0]], dtype=torch.float64))
    assert float(pi[0, 0]) > 0.97 and float(pi[1, 1]) > 0.97
    again = model.fit_gate(20)
    assert again[0] == pytest.approx(end) and again[1] >= again[0]


@pytest.mark.parametrize("cls", [cg.SparseOMGP, cg.CGPFlow])
def test_gate_fit_iterations_fit_the_gate_once_training_has_ended(cls, tmp_path):
    """``gate_fit_iterations``: the same training as without it up to the final E-step (the
    same q(Z)), then a gate whose assignments' log-prior is higher; a saved model keeps the
    fitted gate and the option."""
    x, y = _ending_branch(n=60, seed=6)
    extra = {"hidden_dims": (8,), "rtol": 1e-3, "atol": 1e-3} if cls is cg.CGPFlow else {}
    plain, fitted = (cls(x, y, num_modes=2, num_inducing=8, mixing="state", seed=1,
                         gate_fit_iterations=k, **extra) for k in (0, 50))
    for model in (plain, fitted):
        cg.fit(model, rounds=2, m_steps=10, lr=0.02, progress=False)
    torch.testing.assert_close(fitted.responsibilities, plain.responsibilities)
    with torch.no_grad():
        f_plain, f_fitted = (float(m.base.strategy.assignment_log_prior(m.train_inputs)) for m in (plain, fitted))
    assert f_fitted > f_plain
    fitted.save(tmp_path / "fitted.pt")
    loaded = cg.load(tmp_path / "fitted.pt")
    assert loaded.base.strategy.gating.fit_iterations == 50
    torch.testing.assert_close(loaded.mixing_matrix(x), fitted.mixing_matrix(x))


def test_gate_fit_errors():
    x, y = _ending_branch(n=30)
    with pytest.raises(ValueError, match="gate_fit_iterations.*mixing='state'"):
        cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, gate_fit_iterations=10)
    with pytest.raises(ValueError, match="gate_fit_iterations"):
        cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state", gate_fit_iterations=-1)
    with pytest.raises(ValueError, match="mixing='constant'"):
        cg.SparseOMGP(x, y, num_modes=2, num_inducing=8).fit_gate(10)
    with pytest.raises(ValueError, match="max_iter"):
        cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state").fit_gate(-3)
