"""fit's stopping rules (convergence, time limit, budget), held-out selection and named schedules."""

import time
import types

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch import presets
from cgp_gpytorch.training import loop
from tests.conftest import crossing_lines


def _gp(n=30, seed=0):
    x, y, _ = crossing_lines(n=n, seed=seed)
    return cg.ExactGPPolicy(x, torch.sin(3 * x) + 0.1 * y)


def test_a_plateaued_objective_stops_converged_after_patience_periods():
    # lr so small that the objective does not move: the first period sets the best, each later
    # one fails to beat it, and the run ends after exactly `patience` of them
    model = _gp()
    h = cg.fit(model, steps=100, decay_every=10, lr=1e-12, tol=1e-3, patience=2, progress=False)
    assert h.stop_reason == "converged" and h.stopped_early == "converged"
    assert len(h.round_objective) == 3 and len(h.objective) == 30


def test_without_a_tolerance_the_whole_budget_runs():
    model = _gp()
    h = cg.fit(model, steps=40, decay_every=10, lr=1e-12, tol=0, progress=False)
    assert h.stop_reason == "budget" and h.stopped_early is None
    assert len(h.objective) == 40


def test_the_paper_schedule_is_the_models_fit_defaults_without_stopping():
    model = _gp()
    opts = presets.schedule_for(model, "paper")
    assert {k: opts[k] for k in model.fit_defaults} == model.fit_defaults
    assert opts["tol"] is None
    h = cg.fit(model, schedule="paper", progress=False)
    assert len(h.objective) == model.fit_defaults["steps"] and h.stop_reason == "budget"
    assert presets.schedule_for(model)["tol"] > 0  # the user schedule stops on convergence


def test_flow_models_paper_constructors_use_the_paper_flow():
    x, y, _ = crossing_lines(n=20)
    for model in (cg.CGPFlow.paper(x, y), cg.NGGP.paper(x, y)):
        kwargs = model._constructor_kwargs()
        for key, value in presets.PAPER_FLOW.items():
            assert kwargs[key] == value
    assert cg.CGPFlow.paper(x, y)._constructor_kwargs()["base_lr_ratio"] == 0.1
    assert cg.SparseOMGP.paper(x, y).base.num_modes == 3


def test_max_time_stops_at_a_step_and_ends_on_the_best_state(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(loop, "time", types.SimpleNamespace(perf_counter=lambda: clock[0],
                                                            process_time=time.process_time))
    snapshots = []

    def callback(model, history):
        snapshots.append(model.snapshot())
        if len(snapshots) == 2:  # two whole periods, then the limit passes
            clock[0] = 100.0

    model = _gp()
    h = cg.fit(model, steps=100, decay_every=10, lr=0.05, tol=0, max_time=50.0,
               callback=callback, progress=False)
    assert h.stop_reason == "time_limit"
    assert len(h.objective) == 21 and len(h.round_objective) == 3  # the third period: one step
    best = max(range(3), key=lambda i: h.round_objective[i])
    assert h.best_round == best
    for key, value in model.state_dict().items():
        assert torch.equal(value, snapshots[best][key])


def test_validation_fraction_rebuilds_on_the_rest_and_keeps_the_best_held_out_state():
    x, y, _ = crossing_lines(n=40)
    model = cg.ExactGPPolicy(x, torch.sin(3 * x) + 0.1 * y)
    h = cg.fit(model, validation=0.25, steps=60, decay_every=10, lr=0.1, tol=0, seed=3,
               progress=False)
    rows = h.validation_rows
    assert len(rows) == 10 and rows == sorted(rows) and model.num_data == 30
    keep = [i for i in range(40) if i not in rows]
    assert torch.equal(model.train_x, x[keep])
    assert len(h.validation_log_likelihood) == 6
    x_val, y_val = x[rows], (torch.sin(3 * x) + 0.1 * y)[rows]
    final = float(model.predict(x_val).log_prob(y_val).mean())
    assert final == pytest.approx(max(h.validation_log_likelihood), rel=1e-10)
    assert h.best_round == max(range(6), key=lambda i: h.validation_log_likelihood[i])
    # the same seed holds out the same rows
    again = cg.fit(cg.ExactGPPolicy(x, y), validation=0.25, steps=1, progress=False, seed=3)
    assert again.validation_rows == rows


def test_em_validation_never_ends_below_the_state_after_the_first_e_step():
    x, y, _ = crossing_lines(n=60)
    gen = torch.Generator().manual_seed(1)
    x_val = torch.rand(30, 1, generator=gen, dtype=x.dtype) * 2 - 1
    y_val = x_val * torch.where(torch.rand(30, 1, generator=gen) < 0.5, 1.0, -1.0).to(x.dtype)
    model = cg.CGPFlow(x, y, num_modes=2, num_inducing=10, hidden_dims=(8, 8), rtol=1e-3,
                       atol=1e-3)
    h = cg.fit(model, validation=(x_val, y_val), rounds=3, m_steps=5, tol=0, progress=False)
    assert model.num_data == 60 and h.validation_rows is None
    assert h.base_validation_log_likelihood is not None and len(h.validation_log_likelihood) == 3
    best = max([h.base_validation_log_likelihood, *h.validation_log_likelihood])
    final = float(model.predict(x_val).log_prob(y_val).mean())
    assert final == pytest.approx(best, abs=1e-3)
    assert h.best_round in (-1, 0, 1, 2)


@pytest.mark.parametrize("kwargs, error", [
    ({"schedule": "fast"}, ValueError), ({"validation": 1.5}, ValueError),
    ({"validation": "0.1"}, TypeError), ({"validation": (1, 2, 3)}, ValueError),
    ({"tol": -1.0}, ValueError), ({"patience": 0}, ValueError), ({"max_time": 0.0}, ValueError),
])
def test_bad_stopping_options_are_refused_by_name(kwargs, error):
    with pytest.raises(error, match=next(iter(kwargs))):
        cg.fit(_gp(), progress=False, **kwargs)


def test_a_converged_run_resumes_as_finished(tmp_path):
    path = str(tmp_path / "run.pt")
    schedule = {"steps": 100, "decay_every": 10, "lr": 1e-12, "tol": 1e-3, "patience": 2}
    first = cg.fit(_gp(), checkpoint=path, progress=False, **schedule)
    again = cg.fit(_gp(), checkpoint=path, resume=True, progress=False, **schedule)
    assert first.stop_reason == again.stop_reason == "converged"
    assert again.objective == first.objective


def test_the_dirichlet_process_omgp_refuses_the_stopping_options():
    x, y, _ = crossing_lines(n=20)
    with pytest.raises(ValueError, match="max_time"):
        cg.fit(cg.DirichletProcessOMGP(x, y, truncation=3), max_time=10.0, progress=False)
    with pytest.raises(ValueError, match="refit"):
        cg.fit(cg.DirichletProcessOMGP(x, y, truncation=3), refit=True, progress=False)


def _flow(n=40, **kwargs):
    x, y, _ = crossing_lines(n=n)
    return x, y, cg.CGPFlow(x, y, num_modes=2, num_inducing=8, hidden_dims=(8, 8), rtol=1e-4,
                            atol=1e-4, **kwargs)


def test_reset_flow_makes_the_flow_the_identity_with_zero_log_det():
    x, y, model = _flow()
    model.reset_flow()
    latents, logdet = model.head.inverse(model.train_targets, model.train_x)
    assert torch.equal(latents, model.train_targets.float().double())
    assert torch.equal(logdet, torch.zeros_like(logdet))


def test_base_schedule_fits_the_base_as_sparse_omgp_fits_the_same_model():
    # no M-step after the base fit: the CGP-Flow is then its base, the SparseOMGP that
    # cg.fit gives on the same data and initial values, the flow the identity
    x, y, model = _flow()
    h = cg.fit(model, base_schedule="default", validation=False, rounds=1, m_steps=0,
               progress=False)
    assert h.stop_reason == "budget" and model.num_data == 40
    omgp = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    cg.fit(omgp, progress=False)
    for _ in range(2):  # the CGP-Flow's run: its round's E-step and the final one
        omgp.e_step()
    grid = torch.linspace(-1, 1, 7, dtype=x.dtype).unsqueeze(-1)
    actions = torch.linspace(-1.5, 1.5, 7, dtype=x.dtype).unsqueeze(-1)
    torch.testing.assert_close(model.predict(grid).log_prob(actions),
                               omgp.predict(grid).log_prob(actions), rtol=1e-5, atol=1e-5)
    for name, value in omgp.base.state_dict().items():
        if name != "strategy.responsibilities":  # the flow's latents are the targets in float32
            torch.testing.assert_close(model.base.state_dict()[name], value, rtol=1e-4, atol=1e-6)


def test_refit_ends_on_all_rows_with_the_selected_base_refitted(monkeypatch):
    # the joint rounds score -inf on the held-out rows, so the trained base is selected: refit
    # then fits it again on all the rows, as SparseOMGP's default fit does
    monkeypatch.setattr(loop._Trainer, "_period_score", lambda self: float("-inf"))
    x, y, model = _flow()
    h = cg.fit(model, base_schedule="default", validation=0.25, refit=True, rounds=2,
               m_steps=3, progress=False)
    assert h.best_round == -1 and len(h.validation_rows) == 10
    assert model.num_data == 40 and torch.equal(model.train_x, x)
    omgp = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    cg.fit(omgp, progress=False)
    grid = torch.linspace(-1, 1, 7, dtype=x.dtype).unsqueeze(-1)
    torch.testing.assert_close(model.predict(grid).log_prob(grid), omgp.predict(grid).log_prob(grid),
                               rtol=1e-5, atol=1e-5)


def test_refit_keeps_the_selected_flow_and_sets_q_of_all_rows():
    x, y, model = _flow()
    seen = {}

    def callback(m, history):
        if history.best_round == len(history.round_seconds) - 1:
            seen["state"] = m.snapshot()

    h = cg.fit(model, base_schedule=False, validation=0.25, refit=True, rounds=2, m_steps=5,
               lr=0.05, tol=0, callback=callback, progress=False)
    assert model.num_data == 40 and torch.equal(model.train_y, y)
    state = model.state_dict()
    best = seen["state"] if h.best_round >= 0 else None
    if best is not None:  # hyperparameters and flow are the selected round's
        for name, value in best.items():
            if name.startswith("head.") or "raw_lengthscale" in name or "raw_noise" in name:
                assert torch.equal(state[name], value), name
    assert model.base.strategy.responsibilities.shape == (40, 2)
    bounds = model.e_step()  # q(Z), q(f̄) are already at the E-step's fixed point
    assert abs(bounds[-1] - bounds[0]) <= 1e-4 * (1 + abs(bounds[0]))


def _built_with_state(model, x, y, state):
    """A model of ``model``'s class and constructor arguments on ``(x, y)`` holding ``state``
    (every entry but the per-row ones), its GP conditioned on those rows."""
    other = type(model)(x, y, **model._constructor_kwargs())
    own = other.state_dict()
    other.load_state_dict({k: v for k, v in state.items() if v.shape == own[k].shape}, strict=False)
    other._after_state_change()
    if hasattr(other, "_cache_latents"):  # NGGP: the latents of these rows under the flow
        other._cache_latents()
    return other.eval()


@pytest.mark.parametrize("kind", ["NGGP", "ExactGPPolicy"])
def test_refit_of_an_mle_model_keeps_the_selected_state_and_conditions_on_all_rows(kind):
    x, y, _ = crossing_lines(n=40)
    if kind == "NGGP":
        model = cg.NGGP(x, y, hidden_dims=(8, 8), rtol=1e-4, atol=1e-4)
    else:
        model = cg.ExactGPPolicy(x, y)
    seen = {}

    def callback(m, history):  # the state of each period the held-out rows rate best
        if history.best_round == len(history.round_seconds) - 1:
            seen["state"] = m.snapshot()

    h = cg.fit(model, validation=0.25, refit=True, steps=6, decay_every=2, lr=0.05, tol=0,
               optimizer="adam", callback=callback, progress=False)
    assert len(h.validation_rows) == 10 and h.best_round >= 0
    assert model.num_data == 40 and torch.equal(model.train_x, x) and torch.equal(model.train_y, y)
    own = model.state_dict()
    for name, value in seen["state"].items():  # hyperparameters, flow, standardisation: selected
        if value.shape == own[name].shape:
            assert torch.equal(own[name], value), name
    grid = torch.linspace(-1, 1, 7, dtype=x.dtype).unsqueeze(-1)
    train = [i for i in range(40) if i not in set(h.validation_rows)]
    with torch.no_grad():
        refitted = model.predict(grid).log_prob(grid)
        torch.testing.assert_close(refitted, _built_with_state(model, x, y, seen["state"])
                                   .predict(grid).log_prob(grid))
        # without the refit the GP would condition on the 30 training rows only
        on_training_rows = _built_with_state(model, x[train], y[train], seen["state"])
        assert not torch.allclose(refitted, on_training_rows.predict(grid).log_prob(grid))


def test_the_default_cgp_flow_schedule_fits_the_base_holds_out_and_refits():
    opts = presets.schedule_for(cg.CGPFlow(*crossing_lines(n=20)[:2]))
    assert opts["base_schedule"] == "default" and opts["validation"] == 0.1 and opts["refit"]
    paper = presets.schedule_for(cg.CGPFlow.paper(*crossing_lines(n=20)[:2]), "paper")
    assert "base_schedule" not in paper and "validation" not in paper
    x, y, model = _flow(n=40)  # 0.1 of 40 rows is fewer than the schedule's minimum: none
    h = cg.fit(model, rounds=1, m_steps=2, progress=False)
    assert h.validation_rows is None and model.num_data == 40


def test_base_options_are_refused_where_they_do_not_apply():
    x, y, model = _flow()
    with pytest.raises(ValueError, match="base_schedule"):
        cg.fit(cg.SparseOMGP(x, y, num_modes=2), base_schedule="default", progress=False)
    with pytest.raises(ValueError, match="base_schedule"):
        cg.fit(model, base_schedule="fast", progress=False)
    with pytest.raises(TypeError, match="refit"):
        cg.fit(_gp(), refit="yes", progress=False)
