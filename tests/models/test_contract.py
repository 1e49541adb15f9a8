"""The public contract of DESIGN.md, parametrised over every model class."""

import math

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from tests.conftest import crossing_lines

FAST_FIT = {
    cg.ExactGPPolicy: {"steps": 60},
    cg.SparseOMGP: {"rounds": 2, "m_steps": 40, "lr": 0.01},
}


def _make(cls, x, y, **kwargs):
    if cls is cg.SparseOMGP:
        kwargs.setdefault("num_modes", 2)
        kwargs.setdefault("num_inducing", 15)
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
    """A histogram of 40k samples matches the density integrated over each bin."""
    _, model, _ = fitted
    x = torch.tensor([[0.6]], dtype=torch.float64)
    pred = model.predict(x)
    torch.manual_seed(0)
    samples = pred.sample(torch.Size([40000]))[:, 0, 0]
    edges = torch.linspace(-2, 2, 41, dtype=torch.float64)
    fine = torch.linspace(-2, 2, 4001, dtype=torch.float64)
    dens = pred.log_prob(fine.reshape(-1, 1, 1).expand(-1, 1, 1)).exp()[:, 0]
    counts = torch.histc(samples, bins=40, min=-2, max=2) / samples.numel()
    probs = torch.stack([torch.trapezoid(dens[i * 100:(i + 1) * 100 + 1], fine[i * 100:(i + 1) * 100 + 1])
                         for i in range(40)])
    assert float(probs.sum()) == pytest.approx(1.0, abs=5e-3)  # integrates to ~1 on the range
    se = (probs * (1 - probs) / samples.numel()).sqrt() + 1e-4
    assert ((counts - probs).abs() / se).max() < 5
    assert edges.numel() == 41


def test_density_integrates_to_one(fitted):
    _, model, _ = fitted
    grid = torch.linspace(-6, 6, 6001, dtype=torch.float64)
    pred = model.predict(torch.tensor([[-0.3]], dtype=torch.float64))
    dens = pred.log_prob(grid.reshape(-1, 1, 1)).exp()[:, 0]
    assert float(torch.trapezoid(dens, grid)) == pytest.approx(1.0, abs=1e-6)


def test_save_load_identical_predictions(fitted, tmp_path):
    cls, model, _ = fitted
    path = tmp_path / "model.pt"
    model.save(path)
    loaded = cg.load(path)
    assert type(loaded) is cls
    x = torch.linspace(-1, 1, 9, dtype=torch.float64).unsqueeze(-1)
    y = torch.randn(9, 1, dtype=torch.float64)
    assert torch.equal(loaded.predict(x).log_prob(y), model.predict(x).log_prob(y))
    assert torch.equal(loaded.predict(x).mean, model.predict(x).mean)


def test_history_records_the_run(fitted):
    cls, _, history = fitted
    assert history.total_seconds > 0
    assert all(math.isfinite(v) for v in history.objective)
    if cls is cg.SparseOMGP:
        assert len(history.e_step_bounds) == 2 and len(history.objective) == 80
        assert history.learning_rates == pytest.approx([0.01, 0.009])
        assert len(history.round_seconds) == 2
    else:
        assert len(history.objective) == 60
        assert history.objective[-1] > history.objective[0]


@pytest.mark.parametrize("cls", list(FAST_FIT), ids=lambda c: c.__name__)
def test_predictions_are_in_user_units(cls):
    """Scaling and shifting the data scales and shifts the predictive exactly (standardisation)."""
    x, y, _ = crossing_lines(n=40, seed=3)
    a = _make(cls, x, y)
    b = _make(cls, 10 * x + 3, 100 * y - 7)
    xs = torch.tensor([[0.2], [-0.5]], dtype=torch.float64)
    pa, pb = a.predict(xs), b.predict(10 * xs + 3)  # closed-form path: exact up to round-off
    assert torch.allclose(pb.mean, 100 * pa.mean - 7, rtol=1e-8, atol=1e-8)
    assert torch.allclose(pb.variance, 1e4 * pa.variance, rtol=1e-8)
    for m in (a, b):
        cg.fit(m, progress=False, **FAST_FIT[cls])
    pa, pb = a.predict(xs), b.predict(10 * xs + 3)  # Adam amplifies round-off a little
    assert torch.allclose(pb.mean, 100 * pa.mean - 7, rtol=1e-3, atol=1e-2)
    assert torch.allclose(pb.variance, 1e4 * pa.variance, rtol=1e-2)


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
