"""``fit(optimizer=...)``: L-BFGS against Adam on the same objective, the rule that picks the
optimiser, bad input, and an L-BFGS run resumed from its checkpoint."""

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch import presets
from cgp_gpytorch.errors import CheckpointError
from cgp_gpytorch.serialization import read, write
from tests.conftest import crossing_lines
from tests.training.test_resume import _kill_at


def _gp():
    x, y, _ = crossing_lines(n=30, seed=0)
    return cg.ExactGPPolicy(x, torch.sin(3 * x) + 0.1 * y)


def _omgp(**kwargs):
    x, y, _ = crossing_lines(n=40, seed=6)
    return cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, **kwargs)


def _gradient_norm(model) -> float:
    """The largest |∂(objective / N)/∂θ| over the M-step's parameters at the model's state."""
    model.train()
    params = [p for g in model.parameter_groups(1.0) for p in g["params"]]
    grads = torch.autograd.grad(model.objective() / model.num_data, params)
    return max(float(g.abs().max()) for g in grads)


def test_lbfgs_reaches_the_exact_gp_optimum_of_a_long_adam_fit():
    adam, lbfgs = _gp(), _gp()
    h_adam = cg.fit(adam, optimizer="adam", schedule="paper", steps=3000, lr=0.02, decay_every=3000,
                    progress=False)
    h_lbfgs = cg.fit(lbfgs, optimizer="lbfgs", tol=0, steps=200, decay_every=50, progress=False)
    assert h_lbfgs.optimizer == "lbfgs" and h_adam.optimizer == "adam"
    with torch.no_grad():
        long_adam, ours = float(adam.objective()), float(lbfgs.objective())
    assert ours >= long_adam - 1e-6 * abs(long_adam)  # at least as high as 3000 Adam steps
    assert _gradient_norm(lbfgs) < 1e-4  # and a stationary point of the objective
    # L-BFGS's own stopping rule ends the periods early; the periods' objective never falls
    assert len(h_lbfgs.objective) < 200
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(h_lbfgs.round_objective,
                                                      h_lbfgs.round_objective[1:], strict=False))


def test_an_lbfgs_m_step_reaches_the_bound_of_a_long_adam_m_step():
    # one EM round: the same first E-step (the deterministic initialisation), then the M-step
    # alone on the bound at that q(Z)
    lbfgs = _omgp()
    h_adam = cg.fit(_omgp(), optimizer="adam", rounds=1, m_steps=3000, lr=0.01, tol=0,
                    progress=False)
    h = cg.fit(lbfgs, optimizer="lbfgs", rounds=1, m_steps=500, tol=0, progress=False)
    adam_bound = max(h_adam.objective)
    assert max(h.objective) >= adam_bound - 1e-5 * abs(adam_bound)
    assert h.round_objective[0] == max(h.objective)  # the run ends on its best point
    assert len(h.learning_rates) == 1 and h.learning_rates[0] != h.learning_rates[0]  # NaN
    # fit's final E-step can only raise the bound further
    with torch.no_grad():
        assert float(lbfgs.objective()) >= max(h.objective) - 1e-8 * abs(max(h.objective))


def test_the_schedule_names_the_optimizer_and_adams_options_keep_adam():
    omgp = _omgp()
    assert presets.schedule_for(omgp)["optimizer"] == "lbfgs"
    assert "optimizer" not in presets.schedule_for(omgp, "paper")
    assert cg.fit(_omgp(), rounds=1, m_steps=3, progress=False).optimizer == "lbfgs"
    assert cg.fit(_omgp(), schedule="paper", rounds=1, m_steps=3,
                  progress=False).optimizer == "adam"
    for adam_option in ({"lr": 0.01}, {"lr_decay": 0.9}, {"batch_size": 16}):
        h = cg.fit(_omgp(), rounds=1, m_steps=3, progress=False, **adam_option)
        assert h.optimizer == "adam" and len(h.objective) == 3
    # a state gate's own, slower rate is Adam's
    assert cg.fit(_omgp(mixing="state"), rounds=1, m_steps=3, progress=False).optimizer == "adam"
    assert cg.fit(_omgp(mixing="state"), rounds=1, m_steps=3, optimizer="lbfgs",
                  progress=False).optimizer == "lbfgs"
    assert cg.fit(_gp(), steps=10, progress=False).optimizer == "lbfgs"
    x, y, _ = crossing_lines(n=20)
    flow = cg.CGPFlow(x, y, num_modes=2, num_inducing=6, hidden_dims=(4,), rtol=1e-3, atol=1e-3)
    assert cg.fit(flow, rounds=1, m_steps=1, progress=False).optimizer == "adam"


@pytest.mark.parametrize("options, match", [
    ({"optimizer": "sgd"}, "`optimizer` must be one of"),
    ({"optimizer": 1}, "`optimizer` must be one of"),
    ({"optimizer": "LBFGS"}, "`optimizer` must be one of"),
    ({"optimizer": "lbfgs", "batch_size": 16}, "`optimizer='lbfgs'`.*full-batch.*batch_size"),
    ({"optimizer": "lbfgs", "lr": 0.1}, "`lr` and `lr_decay`.*optimizer='lbfgs'"),
    ({"optimizer": "lbfgs", "lr_decay": 0.9}, "`lr` and `lr_decay`.*optimizer='lbfgs'"),
])
def test_bad_optimizer_options_are_refused_before_training(options, match):
    model = _omgp()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match=match):
        cg.fit(model, rounds=1, m_steps=2, progress=False, **options)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())


def test_lbfgs_is_refused_for_models_with_a_flow_and_for_svi():
    x, y, _ = crossing_lines(n=20)
    small = {"hidden_dims": (4,), "rtol": 1e-3, "atol": 1e-3}
    for model in (cg.CGPFlow(x, y, num_modes=2, num_inducing=6, **small), cg.NGGP(x, y, **small),
                  cg.DirichletProcessOMGP(x, y, truncation=2, num_inducing=6)):
        with pytest.raises(ValueError, match="`optimizer='lbfgs'` needs a deterministic objective"):
            cg.fit(model, optimizer="lbfgs", progress=False)




@pytest.mark.parametrize("make, schedule", [
    (_omgp, {"rounds": 3, "m_steps": 6, "tol": 0}),
    (_gp, {"steps": 12, "decay_every": 4, "tol": 0}),
], ids=["SparseOMGP", "ExactGPPolicy"])
def test_an_lbfgs_run_killed_mid_period_resumes_to_the_uninterrupted_run(make, schedule, tmp_path,
                                                                         monkeypatch):
    reference = make()
    per_period = []
    expected = cg.fit(reference, optimizer="lbfgs", progress=False,
                      callback=lambda m, h: per_period.append(len(h.objective)), **schedule)
    assert len(expected.round_objective) == 3
    # in the second period, whose L-BFGS run is then redone from the checkpoint written at the
    # first's end: the first period's evaluations, keep_best's of its end state, and 2 more
    kill_at = per_period[0] + 1 + 2
    assert per_period[1] - per_period[0] > 2

    first = make()
    path = tmp_path / "run.pt"
    _kill_at(monkeypatch, type(first), kill_at)
    with pytest.raises(KeyboardInterrupt):
        cg.fit(first, optimizer="lbfgs", progress=False, checkpoint=path, checkpoint_every=0,
               **schedule)
    monkeypatch.undo()
    stored = read(path)["training"]
    assert stored["period"] >= 1 and stored["step"] == 0 and stored["optimizer"] is None

    resumed = make()
    history = cg.fit(resumed, optimizer="lbfgs", progress=False, checkpoint=path, resume=True,
                     **schedule)
    assert history.optimizer == "lbfgs"
    assert history.objective == expected.objective
    assert history.round_objective == expected.round_objective
    for key, value in reference.state_dict().items():
        assert torch.equal(resumed.state_dict()[key], value), key
    # the run cannot be continued by the other optimiser
    with pytest.raises(CheckpointError, match="optimizer='lbfgs' there, 'adam' here"):
        cg.fit(make(), optimizer="adam", progress=False, checkpoint=path, resume=True, **schedule)


def test_a_checkpoint_without_an_optimizer_entry_resumes_as_adam(tmp_path):
    path = tmp_path / "run.pt"
    cg.fit(_omgp(), optimizer="adam", rounds=2, m_steps=2, progress=False, checkpoint=path)
    payload = read(path)
    del payload["training"]["schedule"]["optimizer"]
    write(payload, path)
    cg.fit(_omgp(), optimizer="adam", rounds=2, m_steps=2, progress=False, checkpoint=path,
           resume=True)
    with pytest.raises(CheckpointError, match="optimizer='adam' there, 'lbfgs' here"):
        cg.fit(_omgp(), optimizer="lbfgs", rounds=2, m_steps=2, progress=False, checkpoint=path,
               resume=True)


def test_max_time_ends_an_lbfgs_run_on_its_best_point(monkeypatch):
    import time
    import types

    from cgp_gpytorch.training import loop

    clock = [0.0]
    monkeypatch.setattr(loop, "time", types.SimpleNamespace(perf_counter=lambda: clock[0],
                                                            process_time=time.process_time))
    model = _gp()
    original = type(model).objective
    calls = [0]

    def ticking(self, *args, **kwargs):
        calls[0] += 1
        clock[0] += 1.0
        return original(self, *args, **kwargs)

    monkeypatch.setattr(type(model), "objective", ticking)
    h = cg.fit(model, optimizer="lbfgs", steps=100, decay_every=100, tol=0, max_time=4.5,
               progress=False)
    monkeypatch.undo()
    assert h.stop_reason == "time_limit"
    assert len(h.objective) == 5  # stopped after the evaluation that passed the limit
    with torch.no_grad():
        assert float(model.objective()) == pytest.approx(max(h.objective), rel=1e-12)


def test_an_lbfgs_failure_retries_from_its_best_point_with_more_jitter(monkeypatch):
    from cgp_gpytorch.training import resume

    model = _omgp()
    jitters = resume.jitters(model)
    original, points = cg.SparseOMGP.objective, []

    def failing_once(self, *args, **kwargs):
        points.append([p.detach().clone() for p in self.parameter_groups(1.0)[0]["params"]])
        if len(points) == 4:
            raise torch.linalg.LinAlgError("not positive definite (injected)")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cg.SparseOMGP, "objective", failing_once)
    h = cg.fit(model, optimizer="lbfgs", rounds=1, m_steps=20, tol=0, progress=False)
    assert resume.jitters(model) == [10.0 * j for j in jitters]
    # the retry (evaluation 5) starts at the best of the three good evaluations before the failure
    best = max(range(3), key=lambda i: h.objective[i])
    assert all(torch.equal(a, b) for a, b in zip(points[4], points[best], strict=True))
    assert len(h.objective) > 4 and h.round_objective[0] >= max(h.objective[3:])


def test_a_persistent_lbfgs_failure_stops_in_the_best_state(monkeypatch):
    model = _omgp()
    original, calls = cg.SparseOMGP.objective, [0]

    def poisoned(self, *args, **kwargs):
        value = original(self, *args, **kwargs)
        calls[0] += 1
        if calls[0] < 5:
            return value
        p = next(self.parameters())  # a finite value whose gradient is infinite
        return value + (p - p.detach()).abs().sqrt().sum()

    monkeypatch.setattr(cg.SparseOMGP, "objective", poisoned)
    with pytest.raises(cg.NumericalError, match="gradient became NaN/Inf in L-BFGS"):
        cg.fit(model, optimizer="lbfgs", rounds=1, m_steps=20, progress=False)
    monkeypatch.undo()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert torch.isfinite(model.predict(model.train_x).sample()).all()
