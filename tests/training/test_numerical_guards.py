"""``fit`` refuses a step whose gradient is not finite, and keeps the last good state."""

import pytest
import torch

import cgp_gpytorch as cg
from tests.conftest import crossing_lines


def test_a_non_finite_gradient_stops_the_run_in_the_last_good_state(monkeypatch):
    x, y, _ = crossing_lines(n=30, seed=2)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=6)
    objective, calls = cg.SparseOMGP.objective, [0]

    def poisoned(self, *args, **kwargs):
        value = objective(self, *args, **kwargs)
        calls[0] += 1
        if calls[0] < 12:  # eleven good steps first
            return value
        # a finite value whose gradient is infinite: d sqrt(|u|)/du at u = 0
        p = next(self.parameters())
        return value + (p - p.detach()).abs().sqrt().sum()

    monkeypatch.setattr(cg.SparseOMGP, "objective", poisoned)
    with pytest.raises(cg.NumericalError, match="gradient became NaN/Inf"):
        cg.fit(model, rounds=1, m_steps=30, lr=0.01, progress=False)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert torch.isfinite(model.predict(x).sample()).all()  # the last good state, usable
