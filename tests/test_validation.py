"""Bad input is answered with a clear error that names the argument."""

import pytest
import torch
from linear_operator.utils.errors import NotPSDError

import cgp_gpytorch as cg
from tests.conftest import crossing_lines

MODELS = [cg.ExactGPPolicy, cg.SparseOMGP]


@pytest.fixture
def data():
    x, y, _ = crossing_lines(n=20, seed=0)
    return x, y


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.__name__)
def test_bad_training_data(cls, data):
    x, y = data
    with pytest.raises(ValueError, match="train_x.*rows"):
        cls(x, y[:10])
    with pytest.raises(ValueError, match="train_x"):
        cls(x.unsqueeze(0), y)
    nan_y = y.clone()
    nan_y[3] = float("nan")
    with pytest.raises(ValueError, match="train_y.*NaN"):
        cls(x, nan_y)
    inf_x = x.clone()
    inf_x[0] = float("inf")
    with pytest.raises(ValueError, match="train_x.*NaN or Inf"):
        cls(inf_x, y)
    with pytest.raises(ValueError, match="at least 2"):
        cls(x[:1], y[:1])
    with pytest.raises(TypeError, match="dtype"):
        cls(x.float(), y)
    with pytest.raises(TypeError, match="device"):
        cls(x, y.to("meta"))
    with pytest.raises(TypeError, match="train_x.*numpy"):
        cls("not data", y)
    with pytest.raises(TypeError, match="`dtype`"):
        cls(x, y, dtype=torch.int64)


def test_bad_omgp_arguments(data):
    x, y = data
    with pytest.raises(ValueError, match="num_modes"):
        cg.SparseOMGP(x, y, num_modes=0)
    with pytest.raises(TypeError, match="num_modes"):
        cg.SparseOMGP(x, y, num_modes=2.5)
    with pytest.raises(ValueError, match="num_inducing"):
        cg.SparseOMGP(x, y, num_inducing=21)
    with pytest.raises(ValueError, match="init"):
        cg.SparseOMGP(x, y, init="kmeans")
    with pytest.raises(ValueError, match="noise_std"):
        cg.SparseOMGP(x, y, noise_std=-1.0)
    with pytest.raises(ValueError, match="inducing_points.*column"):
        cg.SparseOMGP(x, y, inducing_points=torch.zeros(3, 2, dtype=torch.float64))


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.__name__)
def test_bad_prediction_inputs(cls, data):
    model = cls(*data)
    with pytest.raises(ValueError, match="`x`.*1 column"):
        model.predict(torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="`x`.*NaN"):
        model.predict(torch.tensor([[float("nan")]], dtype=torch.float64))
    with pytest.raises(TypeError, match="`x`.*dtype"):
        model.predict(torch.zeros(3, 1))


def test_bad_fit_arguments(data):
    model = cg.SparseOMGP(*data)
    with pytest.raises(ValueError, match="steps"):
        cg.fit(model, steps=10)
    with pytest.raises(ValueError, match="lr"):
        cg.fit(model, lr=-1.0)
    with pytest.raises(ValueError, match="rounds"):
        cg.fit(model, rounds=-1)
    with pytest.raises(TypeError, match="model"):
        cg.fit(torch.nn.Linear(1, 1))


def test_load_rejects_foreign_and_corrupt_files(tmp_path, data):
    with pytest.raises(FileNotFoundError, match="path"):
        cg.load(tmp_path / "missing.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(cg.CheckpointError, match="not a cgp_gpytorch model file"):
        cg.load(foreign)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00\x01 not a torch file")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        cg.load(garbage)
    good = tmp_path / "good.pt"
    cg.SparseOMGP(*data).save(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(cg.CheckpointError):
        cg.load(truncated)
    payload = cg.serialization.read(good)
    payload["state_dict"].pop(next(iter(payload["state_dict"])))
    damaged = tmp_path / "damaged.pt"
    cg.serialization.write(payload, damaged)
    with pytest.raises(cg.CheckpointError, match="damaged"):
        cg.load(damaged)


def test_not_psd_during_fit_is_retried_with_more_jitter(data, monkeypatch):
    model = cg.SparseOMGP(*data, num_inducing=10)
    real = model.objective
    calls = {"n": 0}

    def flaky():
        calls["n"] += 1
        if calls["n"] == 3:
            raise NotPSDError("simulated failure")
        return real()

    monkeypatch.setattr(model, "objective", flaky)
    jitter = model.base.strategy.jitter
    history = cg.fit(model, rounds=1, m_steps=5, optimizer="adam", progress=False)
    assert len(history.objective) == 5
    assert model.base.strategy.jitter == pytest.approx(10 * jitter)


def test_persistent_numerical_failure_keeps_last_good_state(data, monkeypatch):
    model = cg.SparseOMGP(*data, num_inducing=10)
    cg.fit(model, rounds=1, m_steps=5, progress=False)
    good = model.snapshot()

    def broken():
        raise NotPSDError("always fails")

    monkeypatch.setattr(model, "objective", broken)
    with pytest.raises(cg.NumericalError, match="last good state"):
        cg.fit(model, rounds=1, m_steps=5, progress=False, keep_best=False)
    state = model.state_dict()
    for key, value in good.items():
        if "responsibilities" in key or "mixing" in key or "variational" in key:
            continue  # the E-step ran before the failure; it only improves the bound
        assert torch.equal(state[key], value), key


def test_psd_cholesky_error_says_what_to_change():
    from cgp_gpytorch._linalg import psd_cholesky

    bad = torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64))
    with pytest.raises(cg.NumericalError, match="float64"):
        psd_cholesky(bad, jitter=1e-8)


def test_with_diagonal_broadcasts_and_keeps_the_gradient():
    from cgp_gpytorch._linalg import psd_cholesky, with_diagonal

    k = torch.rand(4, 4, dtype=torch.float64, requires_grad=True)
    values = torch.tensor([[0.1], [0.2], [0.3]], dtype=torch.float64, requires_grad=True)  # [D, 1]
    out = with_diagonal(k, values)
    expected = k + values.unsqueeze(-1) * torch.eye(4, dtype=torch.float64)
    assert out.shape == (3, 4, 4) and torch.equal(out, expected)
    out.sum().backward()
    assert torch.equal(k.grad, torch.full((4, 4), 3.0, dtype=torch.float64))
    assert torch.equal(values.grad, torch.full((3, 1), 4.0, dtype=torch.float64))
    assert torch.equal(with_diagonal(k, 0.5), k + 0.5 * torch.eye(4, dtype=torch.float64))
    nan = torch.eye(3, dtype=torch.float64)
    nan[2, 0] = nan[0, 2] = float("nan")  # a NaN off the diagonal reaches the factor's diagonal
    with pytest.raises(cg.NumericalError):
        psd_cholesky(nan, jitter=0.0)
