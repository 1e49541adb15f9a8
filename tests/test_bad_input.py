"""Bad input across the public surface, one table per surface: every model class's construction,
``predict`` / ``log_prob`` / ``sample``, ``save`` / ``load`` / checkpoints, the command line and
the environments. Each case names the exception type it expects and a pattern of its message
(the argument it names)."""

from __future__ import annotations

import os
import pickle
import re

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.serialization import MAGIC, read, write
from tests.conftest import crossing_lines

TINY_FLOW = {"hidden_dims": (8,), "rtol": 1e-4, "atol": 1e-4}
MODELS = {
    "ExactGPPolicy": (cg.ExactGPPolicy, {}, {"steps": 2}),
    "SparseOMGP": (cg.SparseOMGP, {"num_modes": 2, "num_inducing": 6}, {"rounds": 1, "m_steps": 2}),
    "NGGP": (cg.NGGP, TINY_FLOW, {"steps": 2}),
    "CGPFlow": (cg.CGPFlow, {"num_modes": 2, "num_inducing": 6, **TINY_FLOW},
                {"rounds": 1, "m_steps": 2}),
    "DirichletProcessOMGP": (cg.DirichletProcessOMGP, {"truncation": 3, "num_inducing": 6},
                             {"steps": 2}),
}
N, D = 24, 2


def _data():
    x, y, _ = crossing_lines(n=N, seed=4)
    return x, torch.cat([y, 0.5 * y.flip(0)], dim=-1)  # D = 2: a wrong width is visible


def _build(name, **extra):
    cls, kwargs, _ = MODELS[name]
    x, y = _data()
    return cls(x, y, **{**kwargs, **extra})


@pytest.fixture(scope="module", params=list(MODELS))
def fitted(request):
    model = _build(request.param)
    cg.fit(model, progress=False, **MODELS[request.param][2])
    return request.param, model


# ------------------------------------------------------------------ construction and fit
OMGP_LIKE = ("SparseOMGP", "CGPFlow", "DirichletProcessOMGP")  # the classes with inducing points
MODES = {"SparseOMGP": "num_modes", "CGPFlow": "num_modes", "DirichletProcessOMGP": "truncation"}

# case: (call(name), expected exception, pattern of its message, the classes it applies to)
BUILD_CASES = {
    "noise_std below the constraint": (lambda n: _build(n, noise_std=1e-4), ValueError,
                                       r"`noise_std` must be >", MODELS),
    "noise_std not a number": (lambda n: _build(n, noise_std="0.1"), TypeError, "noise_std", MODELS),
    "rows differ": (lambda n: MODELS[n][0](_data()[0], _data()[1][:-1], **MODELS[n][1]),
                    ValueError, "train_x.*train_y", MODELS),
    "NaN in train_y": (lambda n: MODELS[n][0](_data()[0], _data()[1] * float("nan"), **MODELS[n][1]),
                       ValueError, "train_y.*NaN", MODELS),
    "model seed not an integer": (lambda n: _build(n, seed=0.5), TypeError,
                                  "`seed` must be an integer", MODELS),
    "dtype not floating": (lambda n: _build(n, dtype=torch.int64), TypeError, "`dtype`", MODELS),
    "unknown argument": (lambda n: _build(n, num_mode=2), TypeError, "num_mode", MODELS),
    "M < 1": (lambda n: _build(n, **{MODES[n]: 0}), ValueError,
              r"`(num_modes|truncation)` must be >= 1", OMGP_LIKE),
    "more inducing points than data": (lambda n: _build(n, num_inducing=N + 1), ValueError,
                                       "`num_inducing`.*cannot exceed", OMGP_LIKE),
    "no inducing points": (lambda n: _build(n, num_inducing=0), ValueError,
                           "`num_inducing` must be >= 1", OMGP_LIKE),
    "fit seed not an integer": (lambda n: cg.fit(_build(n), seed=0.5, progress=False, **MODELS[n][2]),
                                TypeError, "seed", MODELS),
    "fit callback not callable": (lambda n: cg.fit(_build(n), callback="print", progress=False,
                                                   **MODELS[n][2]), TypeError, "`callback`", MODELS),
}


@pytest.mark.parametrize(("case", "name"), [(case, name) for case, (*_, classes) in BUILD_CASES.items()
                                            for name in classes])
def test_construction_and_fit_refuse_bad_input(case, name):
    call, error, match, _ = BUILD_CASES[case]
    with pytest.raises(error, match=match):
        call(name)


@pytest.mark.parametrize("name", list(MODELS))
def test_training_data_that_require_grad_are_detached(name):
    """The model keeps its own copy of the data, and training does not differentiate with
    respect to it: a tensor that requires grad trains like the same tensor without."""
    cls, kwargs, schedule = MODELS[name]
    x, y = _data()
    model = cls(x.clone().requires_grad_(), y.clone().requires_grad_(), **kwargs)
    assert not model.train_x.requires_grad and not model.train_y.requires_grad
    plain = cls(x, y, **kwargs)
    assert (cg.fit(model, progress=False, **schedule).objective
            == cg.fit(plain, progress=False, **schedule).objective)


# ------------------------------------------------------------------ predict / log_prob / sample
PREDICT_CASES = {
    "x of the wrong width": (lambda m: m.predict(torch.zeros(3, 2, dtype=torch.float64)), ValueError,
                             r"`x` must have 1 column"),
    "x with NaN": (lambda m: m.predict(torch.full((3, 1), float("nan"), dtype=torch.float64)),
                   ValueError, r"`x` contains NaN"),
    "x of strings": (lambda m: m.predict(["a", "b"]), TypeError, "`x` must be numeric"),
    "x of another dtype": (lambda m: m.predict(torch.zeros(3, 1, dtype=torch.float32)), TypeError,
                           "`x` has dtype"),
    "y of the wrong width": (lambda m: _pred(m).log_prob(torch.zeros(5, 3, dtype=torch.float64)),
                             ValueError, re.escape("`value` must have shape [..., 5, 2]")),
    "y of the wrong rank": (lambda m: _pred(m).log_prob(torch.zeros(5, dtype=torch.float64)),
                            ValueError, re.escape("[..., 5, 2]")),
    "y with a trailing singleton": (lambda m: _pred(m).log_prob(torch.zeros(5, 2, 1, dtype=torch.float64)),
                                    ValueError, re.escape("[..., 5, 2]")),
    "y for other states": (lambda m: _pred(m).log_prob(torch.zeros(4, 2, dtype=torch.float64)),
                           ValueError, re.escape("batch [5]")),
    "y not a tensor": (lambda m: _pred(m).log_prob(np.zeros((5, 2))), TypeError, "`value` must be a torch.Tensor"),
    "sample shape an int": (lambda m: _pred(m).sample(3), TypeError, "sample_shape"),
    "sample shape negative": (lambda m: _pred(m).sample(torch.Size([-1])), ValueError, "sample_shape"),
    "predict option misspelt": (lambda m: m.predict(torch.zeros(5, 1, dtype=torch.float64), temprature=2.0),
                                TypeError, "temprature"),
    "temperature zero": (lambda m: m.predict(torch.zeros(5, 1, dtype=torch.float64), temperature=0.0),
                         ValueError, "temperature"),
}


def _pred(model):
    return model.predict(torch.linspace(-1, 1, 5, dtype=torch.float64).unsqueeze(-1))


@pytest.mark.parametrize("case", list(PREDICT_CASES))
def test_predict_refuses_bad_input(fitted, case):
    _, model = fitted
    call, error, match = PREDICT_CASES[case]
    with pytest.raises(error, match=match):
        call(model)


def test_log_prob_accepts_what_torch_broadcasts(fitted):
    """The shape check refuses only what would broadcast into a wrong answer: sample dimensions
    in front and batch dimensions of size 1 are torch's semantics, and agree with the full
    shape."""
    _, model = fitted
    pred = _pred(model)
    y = torch.randn(3, 5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert pred.log_prob(y).shape == (3, 5)
    one = y[:, :1]  # [3, 1, 2]: the same action at every state
    assert torch.allclose(pred.log_prob(one), pred.log_prob(one.expand(3, 5, 2)))
    assert pred.sample((2,)).shape == (2, 5, 2)


# ------------------------------------------------------------------ save / load / checkpoints
class _Crafted:
    """A pickle that runs code when it is loaded (here: it writes a marker file)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _file_cases(tmp_path, model):
    good = tmp_path / "good.pt"
    model.save(good)
    data = good.read_bytes()
    body = data.index(b"\n", len(MAGIC)) + 1
    flipped = bytearray(data)
    flipped[body + (len(data) - body) // 2] ^= 0x01  # one bit, in the middle of the body
    marker = tmp_path / "ran"
    payload = read(good)
    payload["kwargs"] = {**payload["kwargs"], "seed": _Crafted(marker)}
    files = {
        "truncated": (data[: len(data) - 100], "truncated"),
        "byte-flipped": (bytes(flipped), "checksum"),
        "foreign torch file": (None, "not a cgp_gpytorch model file"),
        "empty": (b"", "not a readable checkpoint"),
        "header damaged": (data.replace(b'"format"', b'"f0rmat"', 1), "not a cgp_gpytorch model file"),
        "crafted pickle": (None, "outside the allow-list"),
        "crafted plain pickle": (None, "trusted=True"),
    }
    out = {}
    for case, (content, match) in files.items():
        path = tmp_path / f"{case.replace(' ', '_')}.pt"
        if case == "foreign torch file":
            torch.save({"weights": torch.zeros(3)}, path)
        elif case == "crafted pickle":
            write(payload, path)
        elif case == "crafted plain pickle":
            torch.save({"format": "cgp_gpytorch.policy", "version": 1, "x": _Crafted(marker)}, path)
        else:
            path.write_bytes(content)
        out[case] = (path, match)
    return out, marker


@pytest.mark.parametrize("name", list(MODELS))
def test_damaged_foreign_and_crafted_files_are_refused_naming_the_file(name, tmp_path):
    model = _build(name)
    cases, marker = _file_cases(tmp_path, model)
    for case, (path, match) in cases.items():
        for reader in (cg.load, lambda p: cg.fit(_build(name), checkpoint=p, resume=True,
                                                 progress=False, **MODELS[name][2])):
            with pytest.raises(cg.CheckpointError, match=match) as info:
                reader(path)
            assert os.fspath(path) in str(info.value), case
    assert not marker.exists()  # no crafted pickle ran
    with pytest.raises(FileNotFoundError, match="`path`"):
        cg.load(tmp_path / "missing.pt")
    with pytest.raises(TypeError, match="`path`"):
        cg.load(3)


def test_trusted_reads_what_the_allow_list_refuses(tmp_path):
    x, y = _data()
    model = cg.NGGP(x, y, condition=cg.FunctionCondition(torch.tanh, out_dim=1), **TINY_FLOW)
    model.save(tmp_path / "fn.pt")
    with pytest.raises(cg.CheckpointError, match=r"outside the allow-list .*builtins.getattr.*`trusted=True`"):
        cg.load(tmp_path / "fn.pt")
    loaded = cg.load(tmp_path / "fn.pt", trusted=True)
    probe = torch.linspace(-1, 1, 4, dtype=torch.float64).unsqueeze(-1)
    assert torch.equal(loaded.predict(probe).log_prob(y[:4]), model.predict(probe).log_prob(y[:4]))


def test_a_version_1_file_is_read_trusted_only_and_converts(tmp_path):
    model = _build("CGPFlow")
    model.save(tmp_path / "m.pt")
    payload = {**read(tmp_path / "m.pt"), "version": 1}
    torch.save(payload, tmp_path / "old.pt")  # a plain torch pickle, without checksum
    with pytest.raises(cg.CheckpointError, match="version 1 .*`trusted=True`"):
        cg.load(tmp_path / "old.pt")
    write(read(tmp_path / "old.pt", trusted=True), tmp_path / "new.pt")
    probe = torch.linspace(-1, 1, 4, dtype=torch.float64).unsqueeze(-1)
    y = _data()[1][:4]
    assert torch.equal(cg.load(tmp_path / "new.pt").predict(probe).log_prob(y),
                       model.predict(probe).log_prob(y))


CHECKPOINT_CASES = {
    "existing file": (lambda m, p: (m.save(p), _fit(m, p)), ValueError,
                      r"already exists: pass `resume=True`.*`overwrite=True`"),
    "resume and overwrite": (lambda m, p: _fit(m, p, resume=True, overwrite=True), ValueError,
                             r"`resume=True`.*`overwrite=True`"),
    "overwrite without a path": (lambda m, p: cg.fit(m, overwrite=True, progress=False), ValueError,
                                 "`overwrite=True` needs a `checkpoint`"),
    "folder cannot be written": (lambda m, p: _fit(m, "/proc/run.pt"), ValueError,
                                 "cannot be written"),
    "folder missing": (lambda m, p: _fit(m, p.parent / "nowhere" / "run.pt"), ValueError,
                       "does not exist"),
    "condition cannot be saved": (lambda m, p: _fit(_build("NGGP", condition=cg.FunctionCondition(
        lambda z: z, out_dim=1)), p), ValueError, "`condition` of NGGP cannot be saved"),
}


def _fit(model, path, **kwargs):
    name = type(model).__name__
    return cg.fit(model, checkpoint=path, progress=False, **MODELS[name][2], **kwargs)


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("case", list(CHECKPOINT_CASES))
def test_checkpoints_refuse_before_training(name, case, tmp_path, monkeypatch):
    if case == "condition cannot be saved" and name != "NGGP":
        name = "NGGP"  # (a condition exists for the flow models; one of them is enough)
    model = _build(name)
    path = tmp_path / "run.pt"
    before = path.read_bytes() if path.exists() else None
    calls = []
    cls = type(model)
    objective = cls.objective
    monkeypatch.setattr(cls, "objective", lambda self, *a, **k: calls.append(1) or objective(self, *a, **k))
    call, error, match = CHECKPOINT_CASES[case]
    with pytest.raises(error, match=match):
        call(model, path)
    assert not calls  # refused before the first step
    if before is not None:
        assert path.read_bytes() == before


SAVE_CASES = {
    "a folder": (lambda t: t, ValueError, "is a folder"),
    "a missing folder": (lambda t: t / "nowhere" / "m.pt", FileNotFoundError, "does not exist"),
    "not a path": (lambda t: 3, TypeError, "`path` must be a file path"),
}


def test_load_refuses_a_bad_map_location(tmp_path):
    _build("SparseOMGP").save(tmp_path / "m.pt")
    with pytest.raises(ValueError, match="`map_location` must be a device"):
        cg.load(tmp_path / "m.pt", map_location="gpu7")


@pytest.mark.parametrize("case", list(SAVE_CASES))
def test_save_refuses_a_bad_path(case, tmp_path):
    path, error, match = SAVE_CASES[case]
    with pytest.raises(error, match=match):
        _build("SparseOMGP").save(path(tmp_path))
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_and_a_fresh_path_is_written(tmp_path):
    model = _build("ExactGPPolicy")
    path = tmp_path / "run.pt"
    _fit(model, path)
    first = path.read_bytes()
    _fit(_build("ExactGPPolicy", lengthscale=0.3), path, overwrite=True)
    assert path.read_bytes() != first
    assert [p.name for p in tmp_path.iterdir()] == ["run.pt"]  # no temporary or probe file left


# ------------------------------------------------------------------ the command line
CLI_CASES = {
    "--seeds 0": (["reproduce", "ball-shooting", "--seeds", "0"], "--seeds"),
    "--seeds -1": (["reproduce", "grasping", "--seeds", "-1"], "--seeds"),
    "--executions 0": (["reproduce", "grasping", "--executions", "0"], "--executions"),
    "--trainings 0": (["reproduce", "object-swiping", "--trainings", "0"], "--trainings"),
    "--episodes 0": (["reproduce", "object-swiping", "--episodes", "0"], "--episodes"),
    "--workers -1": (["reproduce", "object-swiping", "--workers", "-1"], "--workers"),
    "--modes 0": (["reproduce", "grasping", "--modes", "0"], "--modes"),
    "--threads 0": (["reproduce", "grasping", "--threads", "0"], "--threads"),
    "--rounds 0": (["demo", "--rounds", "0"], "--rounds"),
    "--seeds x": (["reproduce", "ball-shooting", "--seeds", "x"], "--seeds"),
    "--temperature ball-shooting": (["reproduce", "ball-shooting", "--temperature", "0.5"],
                                    "`--temperature`"),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_refuses_bad_arguments_with_exit_2(case, tmp_path, capsys):
    from cgp_gpytorch_tasks.cli import main

    argv, match = CLI_CASES[case]
    with pytest.raises(SystemExit) as info:
        main([*argv, "--out", str(tmp_path / "out")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_cli_lets_an_error_after_training_began_propagate(tmp_path, monkeypatch):
    """A ValueError raised inside a training is no refused argument: it keeps its type and
    traceback instead of becoming a one-line exit 2."""
    from cgp_gpytorch_tasks.cli import main

    def broken_fit(model, **kwargs):
        raise ValueError("a failure inside the training")

    monkeypatch.setattr(cg, "fit", broken_fit)
    with pytest.raises(ValueError, match="a failure inside the training"):
        main(["reproduce", "ball-shooting", "--preset", "tiny", "--models", "GP", "--quiet",
              "--out", str(tmp_path)])


# ------------------------------------------------------------------ the environments
def _envs():
    from cgp_gpytorch_tasks.ball_shooting.env import BallShootingEnv
    from cgp_gpytorch_tasks.grasping.env import GraspingEnv
    from cgp_gpytorch_tasks.object_swiping.env import ObjectSwipingEnv

    return {"ball_shooting": (BallShootingEnv, "x0"), "grasping": (GraspingEnv, "state"),
            "object_swiping": (ObjectSwipingEnv, "state")}


ENV_CASES = {
    "NaN action": (lambda d: [float("nan")] * d, ValueError, "action .* all finite"),
    "Inf action": (lambda d: [float("inf")] * d, ValueError, "action .* all finite"),
    "too long": (lambda d: [0.0] * (d + 1), ValueError, r"action .* shape \["),
    "two actions": (lambda d: [[0.0] * d] * 2, ValueError, r"action .* shape \["),
    "a string": (lambda d: "left", ValueError, r"action must be"),
    "None": (lambda d: None, ValueError, r"action must be"),
}


@pytest.mark.parametrize("env_name", ["ball_shooting", "grasping", "object_swiping"])
@pytest.mark.parametrize("case", list(ENV_CASES))
def test_environments_refuse_bad_actions(env_name, case):
    cls, _ = _envs()[env_name]
    env = cls()
    env.reset(seed=0)
    make, error, match = ENV_CASES[case]
    with pytest.raises(error, match=match):
        env.step(make(env.action_space.shape[0]))
    env.step(env.action_space.sample()[None])  # one state's action with a batch dimension of 1


@pytest.mark.parametrize("env_name", ["ball_shooting", "grasping", "object_swiping"])
def test_environments_refuse_bad_reset_options(env_name):
    cls, key = _envs()[env_name]
    env = cls()
    with pytest.raises(ValueError, match=r"options has unknown keys \['x_0'\]"):
        env.reset(options={"x_0": 1.0})
    with pytest.raises(TypeError, match="options must be None or a dict"):
        env.reset(options=[key])
    with pytest.raises(ValueError, match=f"options\\['{key}'\\]"):
        env.reset(options={key: float("nan") if key == "x0" else [float("nan")] * 10})
    with pytest.raises(RuntimeError, match="reset"):
        cls().step(env.action_space.sample())


def test_pickle_of_the_crafted_object_would_run(tmp_path):
    """(The oracle of the crafted-file cases: the same object does run when unpickled.)"""
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(_Crafted(marker))).close()
    assert marker.exists()
