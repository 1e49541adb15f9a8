"""The public contract of DESIGN.md, parametrised over every model class."""

import math

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from tests.conftest import crossing_lines

SMALL_FLOW = {"hidden_dims": (16, 16), "rtol": 1e-5, "atol": 1e-5}
# the paper's schedule, shortened: the records' tests read its learning-rate decay
FAST_FIT = {
    cg.ExactGPPolicy: {"schedule": "paper", "steps": 60},
    cg.SparseOMGP: {"schedule": "paper", "rounds": 2, "m_steps": 40, "lr": 0.01},
    cg.NGGP: {"schedule": "paper", "steps": 40, "lr": 0.01},
    cg.CGPFlow: {"schedule": "paper", "rounds": 2, "m_steps": 20, "lr": 0.01},
    cg.DirichletProcessOMGP: {"schedule": "paper", "steps": 60},
}
FLOWS = (cg.NGGP, cg.CGPFlow)


def _make(cls, x, y, **kwargs):
    if cls in (cg.SparseOMGP, cg.CGPFlow):
        kwargs.setdefault("num_modes", 2)
        kwargs.setdefault("num_inducing", 15)
    if cls is cg.DirichletProcessOMGP:
        kwargs.setdefault("truncation", 4)
    if cls in FLOWS:
        for k, v in SMALL_FLOW.items():
            kwargs.setdefault(k, v)
    return cls(x, y, **kwargs)


@pytest.fixture(scope="module", params=list(FAST_FIT), ids=lambda c: c.__name__)
def fitted(request):
    cls = request.param
    x, y, _ = crossing_lines(n=60, seed=2)
    model = _make(cls, x, y)
    history = cg.fit(model, progress=False, **FAST_FIT[cls])
    return cls, model, history


def test_predict_shapes_and_likelihood_identity(fitted):
    _, model, _ = fitted
    x = torch.linspace(-1, 1, 7, dtype=torch.float64).unsqueeze(-1)
    pred = model.predict(x)
    assert isinstance(pred, torch.distributions.Distribution)
    assert pred.batch_shape == torch.Size([7]) and pred.event_shape == torch.Size([1])
    assert pred.sample(torch.Size([5])).shape == (5, 7, 1)
    assert pred.log_prob(torch.zeros(7, 1, dtype=torch.float64)).shape == (7,)
    assert pred.log_prob(torch.zeros(3, 7, 1, dtype=torch.float64)).shape == (3, 7)
    with torch.no_grad():
        model.eval()
        again = model.likelihood(model(x), x=x)
    y = torch.randn(7, 1, dtype=torch.float64)
    assert torch.allclose(again.log_prob(y), pred.log_prob(y))


def test_numpy_inputs_and_one_dimensional_targets():
    x, y, _ = crossing_lines(n=30, seed=1)
    model = cg.SparseOMGP(x.numpy(), y[:, 0].numpy(), num_modes=2, num_inducing=10)
    assert model.num_outputs == 1 and model.dtype == torch.float64
    pred = model.predict(np.array([[0.1], [0.2]]))
    assert pred.batch_shape == (2,)


def test_samples_match_density(fitted):
    """A histogram of samples matches the density integrated over each bin."""
    cls, model, _ = fitted
    x = torch.tensor([[0.6]], dtype=torch.float64)
    pred = model.predict(x)
    torch.manual_seed(0)
    num = 4000 if cls in FLOWS else 40000
    samples = pred.sample(torch.Size([num]))[:, 0, 0]
    fine = torch.linspace(-2, 2, 801, dtype=torch.float64)
    dens = pred.log_prob(fine.reshape(-1, 1, 1)).exp()[:, 0]
    bins = 20
    counts = torch.histc(samples, bins=bins, min=-2, max=2) / num
    per = (fine.numel() - 1) // bins
    probs = torch.stack([torch.trapezoid(dens[i * per:(i + 1) * per + 1], fine[i * per:(i + 1) * per + 1])
                         for i in range(bins)])
    se = (probs * (1 - probs) / num).sqrt() + 2e-4
    assert ((counts - probs).abs() / se).max() < 5


def test_density_integrates_to_one(fitted):
    cls, model, _ = fitted
    grid = torch.linspace(-6, 6, 3001, dtype=torch.float64)
    pred = model.predict(torch.tensor([[-0.3]], dtype=torch.float64))
    dens = pred.log_prob(grid.reshape(-1, 1, 1)).exp()[:, 0]
    tol = 1e-3 if cls in FLOWS else 1e-6  # the flow's density carries the solver's error
    assert float(torch.trapezoid(dens, grid)) == pytest.approx(1.0, abs=tol)


def test_temperature_scales_every_base_component_and_keeps_a_density(fitted):
    """``predict(x, temperature=τ)``: the base components' standard deviations times τ, the
    means and weights as they were; the tempered policy still integrates to one, and is
    narrower; bad temperatures are refused by name."""
    cls, model, _ = fitted
    x = torch.tensor([[-0.3], [0.5]], dtype=torch.float64)
    plain, cold = model.predict(x), model.predict(x, temperature=0.5)
    base, cold_base = (plain.base, cold.base) if cls in FLOWS else (plain, cold)
    torch.testing.assert_close(cold_base.component_means, base.component_means)
    torch.testing.assert_close(cold_base.weights, base.weights)
    torch.testing.assert_close(cold_base.component_variances, 0.25 * base.component_variances)
    grid = torch.linspace(-6, 6, 3001, dtype=torch.float64)
    dens = cold.log_prob(grid.reshape(-1, 1, 1).expand(-1, 2, 1)).exp()
    tol = 1e-3 if cls in FLOWS else 1e-6
    assert torch.trapezoid(dens, grid, dim=0).tolist() == pytest.approx([1.0, 1.0], abs=tol)
    torch.manual_seed(0)
    spread = plain.sample(torch.Size([2000])).std(0)
    torch.manual_seed(0)
    assert (cold.sample(torch.Size([2000])).std(0) < spread).all()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="temperature"):
            model.predict(x, temperature=bad)
    with pytest.raises(TypeError, match="temperature"):
        model.predict(x, temperature="cold")


def test_save_load_identical_predictions(fitted, tmp_path):
    cls, model, _ = fitted
    path = tmp_path / "model.pt"
    model.save(path)
    loaded = cg.load(path)
    assert type(loaded) is cls
    x = torch.linspace(-1, 1, 9, dtype=torch.float64).unsqueeze(-1)
    y = torch.randn(9, 1, dtype=torch.float64)
    assert torch.equal(loaded.predict(x).log_prob(y), model.predict(x).log_prob(y))
    torch.manual_seed(1)
    a = model.predict(x).sample(torch.Size([4]))
    torch.manual_seed(1)
    assert torch.equal(loaded.predict(x).sample(torch.Size([4])), a)


def test_history_records_the_run(fitted):
    cls, model, history = fitted
    opts = FAST_FIT[cls]
    assert history.total_seconds > 0
    assert all(math.isfinite(v) for v in history.objective)
    if model.training_procedure == "em":
        assert len(history.e_step_bounds) == opts["rounds"]
        assert len(history.objective) == opts["rounds"] * opts["m_steps"]
        assert history.learning_rates == pytest.approx([opts["lr"] * 0.9**r for r in range(opts["rounds"])])
        assert len(history.round_seconds) == opts["rounds"]
    else:
        assert len(history.objective) == opts["steps"]
        assert history.objective[-1] > history.objective[0]
    if cls in FLOWS:
        assert all(n > 0 for n in history.extras["nfe_forward"])
        assert all(n > 0 for n in history.extras["nfe_backward"])


@pytest.mark.parametrize("cls", list(FAST_FIT), ids=lambda c: c.__name__)
def test_predictions_are_in_user_units(cls):
    """Scaling and shifting the data transforms the predictive exactly (standardisation):
    log p_b(100 y - 7 | 10 x + 3) = log p_a(y | x) - log 100."""
    x, y, _ = crossing_lines(n=40, seed=3)
    a = _make(cls, x, y)
    b = _make(cls, 10 * x + 3, 100 * y - 7)
    xs = torch.tensor([[0.2], [-0.5]], dtype=torch.float64)
    ys = torch.tensor([[0.1], [0.4]], dtype=torch.float64)

    def compare(rtol):
        la = a.predict(xs).log_prob(ys)
        lb = b.predict(10 * xs + 3).log_prob(100 * ys - 7)
        assert torch.allclose(lb, la - math.log(100), rtol=rtol, atol=rtol)

    compare(1e-6)  # before training: closed-form path, exact up to round-off
    if cls is cg.SparseOMGP or cls is cg.ExactGPPolicy:
        for m in (a, b):
            cg.fit(m, progress=False, **FAST_FIT[cls])
        compare(2e-2)  # Adam amplifies round-off a little


def test_gp_averages_modes_while_omgp_separates_them(lines):
    x, y, _ = lines
    gp, omgp = cg.ExactGPPolicy(x, y), cg.SparseOMGP(x, y, num_modes=2)
    cg.fit(gp, progress=False, steps=100)
    cg.fit(omgp, progress=False, rounds=3, m_steps=100, lr=0.01)
    xs = torch.tensor([[0.8], [0.8]], dtype=torch.float64)
    means = omgp.predict(xs[:1]).component_means[0, :, 0].sort().values
    assert torch.allclose(means, torch.tensor([-0.8, 0.8], dtype=torch.float64), atol=0.1)
    both_branches = torch.tensor([[0.8], [-0.8]], dtype=torch.float64)
    assert float(omgp.predict(xs).log_prob(both_branches).sum()) > float(
        gp.predict(xs).log_prob(both_branches).sum()) + 1.0


def test_keep_best_compares_rounds_by_the_full_objective():
    """With mini-batches the last step's value is one noisy batch; keep_best must rank rounds by
    the full-data objective of the state each round ended in."""
    x, y, _ = crossing_lines(n=60, seed=4)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    seen = []

    def record(m, history):
        with torch.no_grad():
            seen.append(float(m.objective()))

    history = cg.fit(model, rounds=3, m_steps=10, batch_size=16, progress=False, callback=record)
    assert history.round_objective == pytest.approx(seen, rel=1e-12)
    assert history.best_round == max(range(3), key=lambda i: seen[i])


def test_full_batch_rounds_take_the_last_rounds_on_all_points(monkeypatch):
    """``full_batch_rounds=k`` with ``batch_size``: the first rounds' M-steps see mini-batches,
    the last k rounds' see all N points; k = rounds is the full-batch fit itself."""
    x, y, _ = crossing_lines(n=60, seed=4)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
    calls = []
    objective = type(model).objective

    def record(self, batch=None):
        calls.append(None if batch is None else int(batch.shape[0]))
        return objective(self, batch=batch)

    monkeypatch.setattr(type(model), "objective", record)
    # the paper's schedule: no convergence stopping, so keep_best=False evaluates nothing more
    cg.fit(model, schedule="paper", rounds=3, m_steps=4, batch_size=16, full_batch_rounds=1,
           progress=False, keep_best=False)
    assert calls == [16] * 8 + [None] * 4
    monkeypatch.undo()

    def fitted(**kwargs):
        m = cg.SparseOMGP(x, y, num_modes=2, num_inducing=10)
        return cg.fit(m, rounds=2, m_steps=5, progress=False, **kwargs).objective

    assert fitted(batch_size=16, full_batch_rounds=2) == fitted(optimizer="adam")


def test_full_batch_rounds_are_checked():
    x, y, _ = crossing_lines(n=30, seed=4)
    omgp = cg.SparseOMGP(x, y, num_modes=2, num_inducing=5)
    with pytest.raises(ValueError, match="full_batch_rounds"):
        cg.fit(omgp, rounds=2, m_steps=1, batch_size=8, full_batch_rounds=3, progress=False)
    with pytest.raises(ValueError, match="full_batch_rounds"):
        cg.fit(omgp, rounds=2, m_steps=1, batch_size=8, full_batch_rounds=-1, progress=False)
    with pytest.raises(ValueError, match="full_batch_rounds"):
        cg.fit(cg.ExactGPPolicy(x, y), steps=1, full_batch_rounds=1, progress=False)
