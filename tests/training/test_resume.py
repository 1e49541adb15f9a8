"""``fit(checkpoint=..., resume=True)``: a run killed mid-round and resumed from its checkpoint
ends on exactly the model of the run that was never interrupted."""

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.dp import training as dp_training
from cgp_gpytorch.errors import CheckpointError
from cgp_gpytorch.serialization import read, write
from tests.conftest import crossing_lines

SMALL_FLOW = {"hidden_dims": (8, 8), "rtol": 1e-4, "atol": 1e-4}
CASES = {
    # batches exercise the mini-batch generator; the Hutchinson trace exercises torch's RNG
    "SparseOMGP": (cg.SparseOMGP, {"num_modes": 2, "num_inducing": 8},
                   {"rounds": 3, "m_steps": 6, "lr": 0.02, "batch_size": 16, "full_batch_rounds": 1}),
    "CGPFlow": (cg.CGPFlow, {"num_modes": 2, "num_inducing": 8, "trace": "hutchinson", **SMALL_FLOW},
                {"rounds": 2, "m_steps": 5, "lr": 0.01, "batch_size": 16}),
    # the default fit's parts: the base fitted first, a held-out quarter scoring the rounds
    # against it (the base's held-out points travel in the checkpoint)
    "CGPFlow-base-validation": (cg.CGPFlow, {"num_modes": 2, "num_inducing": 8, **SMALL_FLOW},
                                {"rounds": 3, "m_steps": 4, "lr": 0.05, "base_schedule": "default",
                                 "validation": 0.25, "refit": False, "tol": 0}),
    "NGGP": (cg.NGGP, SMALL_FLOW, {"steps": 9, "decay_every": 4, "lr": 0.01}),
    "ExactGPPolicy": (cg.ExactGPPolicy, {}, {"steps": 12, "decay_every": 5, "lr": 0.05}),
    # Pyro's SVI (its Adam states, Monte-Carlo particles) and Adam on the closed-form bound
    **{f"DirichletProcessOMGP-{inference}": (
        cg.DirichletProcessOMGP, {"truncation": 3, "num_inducing": 8, "inference": inference},
        {"steps": 9, "decay_every": 4, "lr": 0.02, "batch_size": 16})
       for inference in ("svi", "closed_form")},
}


def _data():
    """Two action dimensions, so that a Hutchinson probe is random (in 1-D ε² = 1)."""
    x, y, _ = crossing_lines(n=40, seed=6)
    return x, torch.cat([y, 0.3 * y.flip(0)], dim=-1)


def _kill_at(monkeypatch, cls, call: int):
    """Make the ``call``-th objective evaluation raise KeyboardInterrupt (a kill mid-run); for the
    Dirichlet-process OMGP, whose SVI steps do not evaluate ``objective``, the ``call``-th step."""
    owner, name = (dp_training, "_batch") if cls is cg.DirichletProcessOMGP else (cls, "objective")
    original = getattr(owner, name)
    count = [0]

    def dying(*args, **kwargs):
        count[0] += 1
        if count[0] == call:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, dying)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("kill_at", [8, 2])
def test_resumed_run_equals_the_uninterrupted_run(name, kill_at, tmp_path, monkeypatch):
    cls, kwargs, schedule = CASES[name]
    x, y = _data()
    torch.manual_seed(3)
    reference = cls(x, y, **kwargs)
    expected = cg.fit(reference, progress=False, **schedule)

    torch.manual_seed(3)
    first = cls(x, y, **kwargs)
    path = tmp_path / "run.pt"
    _kill_at(monkeypatch, cls, kill_at)
    with pytest.raises(KeyboardInterrupt):
        cg.fit(first, progress=False, checkpoint=path, checkpoint_every=0, **schedule)
    monkeypatch.undo()
    # a checkpoint is a model file too (of the training rows, without the held-out ones)
    assert cg.load(path).num_data == 40 - round(40 * schedule.get("validation", 0))
    cpu_before = read(path)["training"]["total_cpu_seconds"]

    torch.manual_seed(99)  # the resumed run must not depend on the global RNG at the restart
    resumed = cls(x, y, **kwargs)
    history = cg.fit(resumed, progress=False, checkpoint=path, resume=True, **schedule)
    assert history.objective == expected.objective
    assert history.round_objective == expected.round_objective
    assert history.extras == expected.extras  # per-round records, e.g. the flows' NFE counts
    assert history.best_round == expected.best_round and history.stopped_early is None
    assert len(history.round_seconds) == len(expected.round_seconds)
    # the run's CPU time counts the interrupted part too
    assert 0 < cpu_before < history.total_cpu_seconds
    for key, value in reference.state_dict().items():
        assert torch.equal(resumed.state_dict()[key], value), key


FINISHED_CASES = {
    "SparseOMGP": (cg.SparseOMGP, {"num_modes": 2, "num_inducing": 8},
                   {"rounds": 2, "m_steps": 3, "optimizer": "adam"}),
    "SparseOMGP-lbfgs": (cg.SparseOMGP, {"num_modes": 2, "num_inducing": 8},
                         {"rounds": 2, "m_steps": 3, "optimizer": "lbfgs"}),
    "ExactGPPolicy-lbfgs": (cg.ExactGPPolicy, {}, {"steps": 6, "decay_every": 3,
                                                   "optimizer": "lbfgs"}),
    # a Hutchinson E-step draws new probes and the gate's fit moves its parameters: re-running
    # the end of training on re-reading would change the model
    "CGPFlow": (cg.CGPFlow, {"num_modes": 2, "num_inducing": 8, "trace": "hutchinson",
                             "mixing": "state", **SMALL_FLOW}, {"rounds": 2, "m_steps": 2}),
    "NGGP": (cg.NGGP, SMALL_FLOW, {"steps": 4, "decay_every": 2}),
    **{f"DirichletProcessOMGP-{inference}": (
        cg.DirichletProcessOMGP, {"truncation": 3, "num_inducing": 8, "inference": inference},
        {"steps": 4, "decay_every": 2}) for inference in ("svi", "closed_form")},
}


@pytest.mark.parametrize("name", list(FINISHED_CASES))
def test_resume_without_a_file_starts_and_a_finished_run_ends_at_once(name, tmp_path, monkeypatch):
    cls, kwargs, schedule = FINISHED_CASES[name]
    x, y = _data()
    path = tmp_path / "run.pt"
    model = cls(x, y, **kwargs)
    first = cg.fit(model, progress=False, checkpoint=path, resume=True, **schedule)
    steps = schedule.get("steps") or schedule["rounds"] * schedule["m_steps"]
    if schedule.get("optimizer") != "lbfgs":  # (L-BFGS records every function evaluation)
        assert len(first.objective) == steps
    stored = cg.load(path)  # after the run, the file holds the model fit returned
    for key, value in model.state_dict().items():
        assert torch.equal(stored.state_dict()[key], value), key
    again = cls(x, y, **kwargs)
    _kill_at(monkeypatch, cls, 1)  # a finished run must not take a step
    monkeypatch.setattr(cls, "e_step", _fails, raising=False)  # nor repeat its final E-step
    monkeypatch.setattr(cls, "objective", _fails)  # nor evaluate the bound (keep_best)
    # nor anything else of the end
    monkeypatch.setattr(cls, "_end_of_training", _fails, raising=False)
    stored_bytes = path.read_bytes()
    second = cg.fit(again, progress=False, checkpoint=path, resume=True, **schedule)
    monkeypatch.undo()
    assert second.objective == first.objective  # nothing left to train: the stored run's record
    # its times too (re-reading is not training), and the file is left as it was
    assert (second.total_seconds, second.total_cpu_seconds) == (first.total_seconds,
                                                                first.total_cpu_seconds)
    assert path.read_bytes() == stored_bytes
    for key, value in model.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key


def _fails(*args, **kwargs):
    raise AssertionError("re-reading a finished run repeated the end of its training")


def test_resume_refuses_another_run(tmp_path):
    x, y = _data()
    path = tmp_path / "run.pt"
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    cg.fit(model, rounds=1, m_steps=2, progress=False, checkpoint=path)
    with pytest.raises(ValueError, match="checkpoint"):
        cg.fit(model, rounds=1, m_steps=2, progress=False, resume=True)
    with pytest.raises(CheckpointError, match="schedule.*m_steps=2 there, 3 here"):
        cg.fit(model, rounds=1, m_steps=3, progress=False, checkpoint=path, resume=True)
    with pytest.raises(CheckpointError, match="other training data"):
        other = cg.SparseOMGP(x, y + 1.0, num_modes=2, num_inducing=8)
        cg.fit(other, rounds=1, m_steps=2, progress=False, checkpoint=path, resume=True)
    with pytest.raises(CheckpointError, match=r"other arguments \(num_inducing\)"):
        cg.fit(cg.SparseOMGP(x, y, num_modes=2, num_inducing=9), rounds=1, m_steps=2,
               progress=False, checkpoint=path, resume=True)
    with pytest.raises(CheckpointError, match=r"other arguments \(mixing\)"):
        cg.fit(cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, mixing="state"), rounds=1,
               m_steps=2, progress=False, checkpoint=path, resume=True)
    with pytest.raises(CheckpointError, match="written for a SparseOMGP"):
        cg.fit(cg.ExactGPPolicy(x, y), steps=2, progress=False, checkpoint=path, resume=True)
    model.save(tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match="without a training state"):
        cg.fit(model, rounds=1, m_steps=2, progress=False, checkpoint=tmp_path / "plain.pt", resume=True)
    with pytest.raises(ValueError, match="checkpoint_every"):
        cg.fit(model, rounds=1, m_steps=2, progress=False, checkpoint=path, checkpoint_every=-1)


def test_a_checkpoint_from_before_an_argument_existed_resumes_at_its_default(tmp_path):
    """A checkpoint whose constructor arguments lack one added since (here ``gate_lr_ratio``)
    was built with that argument's default: it resumes under the default and loads, and is
    refused under another value."""
    x, y = _data()
    path = tmp_path / "run.pt"
    cg.fit(cg.SparseOMGP(x, y, num_modes=2, num_inducing=8), rounds=2, m_steps=2,
           progress=False, checkpoint=path)
    payload = read(path)
    del payload["kwargs"]["gate_lr_ratio"]
    write(payload, path)
    again = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    cg.fit(again, rounds=2, m_steps=2, progress=False, checkpoint=path, resume=True)
    assert cg.load(path).base.strategy.gating is None
    with pytest.raises(CheckpointError, match=r"other arguments \(gate_lr_ratio\)"):
        cg.fit(cg.SparseOMGP(x, y, num_modes=2, num_inducing=8, gate_lr_ratio=0.5), rounds=2,
               m_steps=2, progress=False, checkpoint=path, resume=True)


def test_resume_restores_a_raised_jitter(tmp_path, monkeypatch):
    """A run that raised its Cholesky jitter (after a failure) continues with that jitter."""
    from cgp_gpytorch.training import resume

    x, y = _data()
    path = tmp_path / "run.pt"
    first = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    resume.set_jitters(first, [10.0 * j for j in resume.jitters(first)])
    raised = resume.jitters(first)
    _kill_at(monkeypatch, cg.SparseOMGP, 3)
    with pytest.raises(KeyboardInterrupt):
        cg.fit(first, rounds=1, m_steps=4, optimizer="adam", progress=False, checkpoint=path,
               checkpoint_every=0)
    monkeypatch.undo()
    second = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    assert resume.jitters(second) != raised
    cg.fit(second, rounds=1, m_steps=4, optimizer="adam", progress=False, checkpoint=path,
           resume=True)
    assert resume.jitters(second) == raised


@pytest.mark.parametrize("where, match", [("missing/run.pt", "folder .* does not exist"),
                                          (".", "is a folder"), (3, "file path")])
def test_a_checkpoint_path_that_cannot_be_written_is_refused_before_training(where, match, tmp_path):
    x, y = _data()
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    path = tmp_path / where if isinstance(where, str) else where
    with pytest.raises(ValueError, match=f"`checkpoint`.*{match}"):
        cg.fit(model, rounds=1, m_steps=2, progress=False, checkpoint=path)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())  # nothing trained
