"""Reproduce the paper's object-grasping study (section 6, Table 3, Fig. 14) in simulation.

``cgp-flows reproduce grasping --preset quick|paper|tiny --seeds K --out DIR``

For each seed: draw the 2000 expert demonstrations (:func:`cgp_gpytorch_tasks.grasping.make_dataset`), train
every model of the preset (OMGP M = 3 and 4, NGGP, CGP-Flow M = 2 and 3), execute each learned
policy at ``executions`` random test states (the same states for every model) with one action
*sampled* from the policy per state, clipped into the environment's action box
(:data:`cgp_gpytorch_tasks.grasping.env.ACTION_LOW` / ``ACTION_HIGH``, as ``GraspingEnv.step`` does), and
record the simulator's success (:func:`cgp_gpytorch_tasks.grasping.evaluate_grasps`, with the lift).

Reported per model: the success rate over the first ``paper_executions`` (40, the paper's count)
of those executions and over all of them (400, for a tighter interval), each with its Wilson 95 %
interval; χ² tests of CGP-Flow (M = 3) against every other model on both counts; the training
wall and CPU time and the median time to sample one action at one state; the success split by the
expert's number of modes at the test state and the failure reasons; the failures split into
*mode* errors (the grasp is nearest a leg the expert does not offer) and *precision* errors
(nearest one it offers; :func:`~cgp_gpytorch_tasks.grasping.expert.nearest_candidates`), with each
execution's nearest leg and miss in ``executions.csv``.  The Fig. 14-like figure
shows 20 sampled grasps per model at a three-mode state (green: success, red: failure).

Presets (:data:`PRESETS`).  ``paper`` follows section 6.2.1; where the paper is silent, our
choice is marked *:

* OMGP (M = 3, 4): θ = 0.5, σ = 0.02; 10 EM rounds × 500 Adam steps, lr 2e-3 × 0.9 per round;
  50 inducing inputs per GP*; mini-batches of 256 in the M-step* (the library's ``batch_size``).
* NGGP: θ = 0.2, σ = 0.1*; the cCNF below; 5000 Adam steps, lr 2e-3 × 0.9 every 500.  Always
  **full batch**: its exact GP marginal likelihood couples all N points, so it has no unbiased
  mini-batch estimate (``cg.NGGP`` does not support ``batch_size``).
* CGP-Flow (M = 2, 3): θ = 0.2, σ = 0.1; cCNF of one block with 2 × 180 units, SiLU*, dopri5 at
  rtol = atol = 1e-5, condition h(s) = s; 10 rounds × 500 steps, lr 2e-3 × 0.9 per round, base
  learning rate 10 % of the flow's (section 7); 50 inducing inputs*; mini-batches of 256*.
* every mini-batch M-step estimates the collapsed bound of its batch* (``minibatch_bound``, see
  :class:`cgp_gpytorch.settings.minibatch_bound`).
* every model learns in the ``"task"`` units of :mod:`cgp_gpytorch_tasks.grasping.policy`* (x, y, z share one
  length scale; the library's per-dimension standardisation would blow the expert's 2 mm height
  jitter up to the spread of the legs).  The paper's σ values are in the units of its own
  (unstated) scaling; ``flow_noise_std`` starts the CGP-Flow base elsewhere.
* the flows train with the exact trace (the library's choice for D ≤ 4); ``trace="hutchinson"``
  trains them with Hutchinson's estimator instead.
* the mixing weights are the paper's constant Π; ``mixing="state"`` makes them a gate of the
  state, ``gate_lr_ratio`` sets the gate's learning rate, ``gate_fit_iterations`` fits the gate
  to the final q(Z), ``rnode`` adds RNODE regularisation and ``flow_modes`` trains CGP-Flows of
  other M.  What each option does to the success and the training time is measured in
  ``docs/results/grasping.md``.

``quick`` (minutes on a CPU): the same models with a 2 × 64 cCNF at tolerance 1e-3;
OMGPs 5 × 100 steps at lr 1e-2; CGP-Flows 12 × 100 steps at lr 5e-3 starting from the OMGP's
θ = 0.5, σ = 0.02 with the base at the flow's learning rate (at this short schedule the paper's
θ = 0.2, σ = 0.1 leaves q(Z) mixing the legs); NGGP 20
full-batch steps at lr 1e-2 (an exact GP step on N = 2000 costs seconds here); mini-batches
of 256 throughout, on the collapsed batch bound as in ``paper``.  ``tiny``: 60 demonstrations
and a handful of steps, for the tests (the library's default bound).

``batch_size`` overrides the mini-batch size of every model that supports one (``0``: full
batch, the paper's procedure), which is how the mini-batch vs full-batch comparison is run.
:func:`estimate_training_time` extrapolates a preset's training time from a few timed steps
(used for the paper preset, which takes hours on a CPU).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import statistics
import time
from dataclasses import asdict, replace

import numpy as np
import torch

import cgp_gpytorch as cg

from ..demonstrations import read_pairs
from ..evaluation import (
    MODEL_CLASSES,
    ModelSpec,
    TemperedPolicy,
    action_latency,
    check_temperature,
    chi2_test,
    mean_and_spread,
    provenance,
    sample_actions_or_nan,
    samples_at_state,
    training_provenance,
    wilson_interval,
    with_model_options,
)
from .dataset import make_dataset, sample_states, save_dataset
from .env import ACTION_HIGH, ACTION_LOW
from .expert import LEG_KINDS, Expert, nearest_candidates, num_modes
from .policy import SCALINGS, TaskScaling, train_grasp_policy
from .simulate import evaluate_grasps

__all__ = ["PRESETS", "PAPER_TABLE", "FIGURE_STATE", "REFERENCE_MODEL", "reproduce",
           "evaluate_policy", "estimate_training_time", "format_table", "plot_figure14"]

#: The paper's Table 3 (real robot; success over 40 executions, RTX 4080 training time).
PAPER_TABLE = {
    "OMGP (M=3)": {"rate": 0.55, "train_seconds": 180, "action_ms": 12},
    "OMGP (M=4)": {"rate": 0.675, "train_seconds": 223, "action_ms": 15},
    "NGGP": {"rate": 0.50, "train_seconds": 1302, "action_ms": 74},
    "CGP-Flow (M=2)": {"rate": 0.85, "train_seconds": 1283, "action_ms": 62},
    "CGP-Flow (M=3)": {"rate": 0.90, "train_seconds": 1072, "action_ms": 70},
}

#: Seconds between a training's checkpoints within one EM round (and after every round).
CHECKPOINT_EVERY = 600.0

#: χ² tests compare this model with every other one.
REFERENCE_MODEL = "CGP-Flow (M=3)"

#: A three-mode state for the figure: both leg pairs within the wrist range, the obstacle in
#: front of leg 0 (chair_rot = 10 deg, obstacle_rot = 55 deg).
FIGURE_STATE = (10.0, 55.0)
FIGURE_SAMPLES = 20

#: The temperatures ``temperature="validation"`` chooses from, and its validation executions:
#: states of their own random stream (not the test states), with VALIDATION_DRAWS sampled
#: grasps at each (one draw at 400 states left a standard error of 1 point, as large as the
#: differences it had to tell apart).
TEMPERATURES = (1.0, 0.5, 0.3, 0.1)
VALIDATION_EXECUTIONS = 400
VALIDATION_DRAWS = 3

_PAPER_FLOW = cg.presets.paper_flow(hidden_dims=(180, 180))
_PAPER_EM = {k: cg.presets.PAPER_EM_SCHEDULE[k] for k in ("rounds", "m_steps", "lr", "lr_decay")}
_OMGP = {"lengthscale": 0.5, "noise_std": 0.02}
_FLOW_BASE = {"lengthscale": 0.2, "noise_std": 0.1}

_QUICK_FLOW = {"hidden_dims": (64, 64), "activation": "silu", "rtol": 1e-3, "atol": 1e-3}
_QUICK_EM = {"rounds": 5, "m_steps": 100, "lr": 1e-2, "lr_decay": 0.9, "batch_size": 256}
# quick: the flows start from the OMGP's θ = 0.5, σ = 0.02 and train the base at the flow's rate
# (at this short schedule the paper's θ = 0.2, σ = 0.1 leaves q(Z) mixing the legs; the
# measurement is in docs/results/grasping.md)
_QUICK_FLOW_BASE = {"lengthscale": 0.5, "noise_std": 0.02, "base_lr_ratio": 1.0}
_QUICK_FLOW_EM = {"rounds": 12, "m_steps": 100, "lr": 5e-3, "lr_decay": 0.9, "batch_size": 256}
_TINY_FLOW = {"hidden_dims": (8, 8), "activation": "silu", "rtol": 1e-3, "atol": 1e-3}

#: Presets: ``paper`` (section 6.2.1), ``quick`` (a CPU in minutes) and ``tiny`` (the tests).
PRESETS: dict[str, dict] = {
    "paper": {
        "demonstrations": 2000,
        "executions": 400,
        "paper_executions": 40,
        "scaling": "task",
        "minibatch_bound": "collapsed",
        "models": [
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3, **_OMGP},
                      {**_PAPER_EM, "batch_size": 256}),
            ModelSpec("OMGP (M=4)", "OMGP", {"num_modes": 4, **_OMGP},
                      {**_PAPER_EM, "batch_size": 256}),
            ModelSpec("NGGP", "NGGP", {**_FLOW_BASE, **_PAPER_FLOW},
                      dict(cg.presets.PAPER_NGGP_SCHEDULE)),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow", {"num_modes": 2, **_FLOW_BASE, **_PAPER_FLOW},
                      {**_PAPER_EM, "batch_size": 256}),
            ModelSpec("CGP-Flow (M=3)", "CGP-Flow", {"num_modes": 3, **_FLOW_BASE, **_PAPER_FLOW},
                      {**_PAPER_EM, "batch_size": 256}),
        ],
    },
    "quick": {
        "demonstrations": 2000,
        "executions": 400,
        "paper_executions": 40,
        "scaling": "task",
        "minibatch_bound": "collapsed",
        "models": [
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3, **_OMGP}, _QUICK_EM),
            ModelSpec("OMGP (M=4)", "OMGP", {"num_modes": 4, **_OMGP}, _QUICK_EM),
            ModelSpec("NGGP", "NGGP", {**_FLOW_BASE, **_QUICK_FLOW},
                      {"steps": 20, "lr": 1e-2, "lr_decay": 0.9, "decay_every": 10}),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow",
                      {"num_modes": 2, **_QUICK_FLOW_BASE, **_QUICK_FLOW}, _QUICK_FLOW_EM),
            ModelSpec("CGP-Flow (M=3)", "CGP-Flow",
                      {"num_modes": 3, **_QUICK_FLOW_BASE, **_QUICK_FLOW}, _QUICK_FLOW_EM),
        ],
    },
    "tiny": {  # for the tests: seconds, not a result
        "demonstrations": 60,
        "executions": 16,
        "validation_executions": 12,
        "paper_executions": 8,
        "scaling": "task",
        "models": [
            ModelSpec("OMGP (M=3)", "OMGP", {"num_modes": 3, "num_inducing": 10, **_OMGP},
                      {"rounds": 1, "m_steps": 5, "batch_size": 32}),
            ModelSpec("OMGP (M=4)", "OMGP", {"num_modes": 4, "num_inducing": 10, **_OMGP},
                      {"rounds": 1, "m_steps": 5, "batch_size": 32}),
            ModelSpec("NGGP", "NGGP", {**_FLOW_BASE, **_TINY_FLOW}, {"steps": 3}),
            ModelSpec("CGP-Flow (M=2)", "CGP-Flow",
                      {"num_modes": 2, "num_inducing": 10, **_FLOW_BASE, **_TINY_FLOW},
                      {"rounds": 1, "m_steps": 3, "batch_size": 32}),
            ModelSpec("CGP-Flow (M=3)", "CGP-Flow",
                      {"num_modes": 3, "num_inducing": 10, **_FLOW_BASE, **_TINY_FLOW},
                      {"rounds": 1, "m_steps": 3, "batch_size": 32}),
        ],
    },
}


# ------------------------------------------------------------------------------ arguments
def _check_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}, got {value!r}.")
    return int(value)


def _select_specs(preset: str, models, batch_size, rnode, mixing=None, rounds=None,
                  m_steps=None, lr_decay=None, full_batch_rounds=None,
                  flow_modes=None, flow_noise_std=None, trace=None,
                  gate_lr_ratio=None, gate_fit_iterations=None) -> list[ModelSpec]:
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"`preset` must be one of {sorted(PRESETS)}, got {preset!r}.")
    specs = list(PRESETS[preset]["models"])
    if flow_modes is not None:
        specs = _with_flow_modes(specs, flow_modes)
    if flow_noise_std is not None:
        if (isinstance(flow_noise_std, bool) or not isinstance(flow_noise_std, (int, float))
                or not flow_noise_std > 0):
            raise ValueError(f"`flow_noise_std` must be a float > 0, got {flow_noise_std!r}.")
        specs = [replace(s, model_kwargs={**s.model_kwargs, "noise_std": float(flow_noise_std)})
                 if s.kind == "CGP-Flow" else s for s in specs]
    if models is not None:
        if isinstance(models, str) or not all(isinstance(m, str) for m in models) or not models:
            raise ValueError(f"`models` must be a non-empty list of model names or kinds, got {models!r}.")
        choices = [s.name for s in specs] + sorted({s.kind for s in specs})
        unknown = [m for m in models if m not in choices]
        if unknown:
            raise ValueError(f"`models` has unknown entries {unknown}; choose from {choices}.")
        specs = [s for s in specs if s.name in models or s.kind in models]
    if batch_size is not None:
        size = _check_count("batch_size", batch_size, minimum=0)
        specs = [_with_batch(s, size) for s in specs]
    if lr_decay is not None and (isinstance(lr_decay, bool) or not isinstance(lr_decay, (int, float))
                                 or not 0.0 < lr_decay <= 1.0):
        raise ValueError(f"`lr_decay` must be a float in (0, 1], got {lr_decay!r}.")
    for key, value in (("rounds", rounds), ("m_steps", m_steps), ("lr_decay", lr_decay)):
        if value is not None:
            value = float(value) if key == "lr_decay" else _check_count(key, value)
            specs = [replace(s, fit_kwargs={**s.fit_kwargs, key: value})
                     if MODEL_CLASSES[s.kind].training_procedure == "em" else s for s in specs]
    if full_batch_rounds is not None:
        full_batch_rounds = _check_count("full_batch_rounds", full_batch_rounds, minimum=0)
        specs = [_with_full_batch_rounds(s, full_batch_rounds) for s in specs]
    return with_model_options(specs, rnode=rnode, mixing=mixing, trace=trace,
                              gate_lr_ratio=gate_lr_ratio, gate_fit_iterations=gate_fit_iterations)


def _with_flow_modes(specs: list[ModelSpec], modes) -> list[ModelSpec]:
    """``specs`` with the CGP-Flow rows replaced by one per M in ``modes``, each the preset's
    largest-M CGP-Flow with ``num_modes = M`` (named ``"CGP-Flow (M=k)"``)."""
    if (isinstance(modes, (str, bytes)) or not hasattr(modes, "__iter__") or not list(modes)
            or any(isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1 for m in modes)):
        raise ValueError(f"`flow_modes` must be a non-empty list of integers >= 1, got {modes!r}.")
    flows = [s for s in specs if s.kind == "CGP-Flow"]
    template = max(flows, key=lambda s: s.model_kwargs["num_modes"])
    new = [replace(template, name=f"CGP-Flow (M={int(m)})",
                   model_kwargs={**template.model_kwargs, "num_modes": int(m)})
           for m in dict.fromkeys(modes)]
    return [s for s in specs if s.kind != "CGP-Flow"] + new


def _with_full_batch_rounds(spec: ModelSpec, rounds: int) -> ModelSpec:
    """``spec`` whose last ``rounds`` EM rounds take full-batch M-steps (``cg.fit``'s
    ``full_batch_rounds``), if it trains on mini-batches; checked here, before any training."""
    if "batch_size" not in spec.fit_kwargs or rounds == 0:
        return spec
    total = spec.fit_kwargs.get("rounds", MODEL_CLASSES[spec.kind].fit_defaults["rounds"])
    if rounds > total:
        raise ValueError(f"`full_batch_rounds` must be at most the {total} EM rounds of "
                         f"{spec.name}, got {rounds}.")
    return replace(spec, fit_kwargs={**spec.fit_kwargs, "full_batch_rounds": rounds})


def _with_batch(spec: ModelSpec, size: int) -> ModelSpec:
    """``spec`` with mini-batches of ``size`` (0: full batch); models without mini-batch
    support (NGGP, exact GP) stay full batch."""
    if not MODEL_CLASSES[spec.kind].supports_minibatch:
        return spec
    fit = {k: v for k, v in spec.fit_kwargs.items() if k != "batch_size"}
    if size > 0:
        fit["batch_size"] = size
    return replace(spec, fit_kwargs=fit)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()


# ------------------------------------------------------------------------------ evaluation
def draw_test_states(executions: int, seed: int) -> np.ndarray:
    """The ``executions`` test states ``[n, 2]`` of a seed (uniform, shared by all models)."""
    return sample_states(_check_count("executions", executions), np.random.default_rng(10_000 + seed))


#: How a failed execution failed, by the leg nearest the grasp (LEG_KINDS), or ``"no_action"``:
#: the policy failed to sample an action there (its sampling solve met non-finite dynamics).
FAILURE_KINDS = (*LEG_KINDS, "no_action")


def sample_actions(model, states, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One action per state sampled from the policy, clipped into the environment's action box.

    :returns: ``(actions [n, 4], no_action [n] bool)``: a state where the policy failed to sample
        (:func:`~cgp_gpytorch_tasks.evaluation.sampling.sample_actions_or_nan`) has a row of NaN.
    """
    torch.manual_seed(20_000 + seed)
    a, no_action = sample_actions_or_nan(model, torch.as_tensor(states, dtype=model.dtype))
    a = a.reshape(len(states), 4)
    return np.clip(a, ACTION_LOW.astype(np.float64), ACTION_HIGH.astype(np.float64)), no_action


def _executed(states, actions, no_action):
    """Simulate the grasps that have an action; ``success``, ``reason`` and
    :func:`nearest_candidates` of all ``n`` states (``"no_action"``, leg -1 and NaN misses where
    the policy gave none)."""
    n, ok = len(states), ~no_action
    success, reason = np.zeros(n, dtype=bool), np.full(n, "no_action", dtype="<U18")
    nearest = {"leg": np.full(n, -1, np.int64), "kind": np.full(n, "no_action", dtype=object),
               **{k: np.full(n, np.nan) for k in ("miss_xy_cm", "miss_z_cm", "miss_yaw_deg")}}
    if ok.any():
        result = evaluate_grasps(states[ok], actions[ok])
        success[ok], reason[ok] = result.success, result.reason
        for key, values in nearest_candidates(states[ok], actions[ok]).items():
            nearest[key][ok] = values
    return success, reason, nearest


def evaluate_policy(model, executions: int, seed: int, paper_executions: int = 40) -> dict:
    """Execute the policy at ``executions`` uniform random test states with sampled actions.

    :returns: counts, rates and Wilson intervals over all executions and over the first
        ``paper_executions``; success by the expert's number of modes; failure reasons; failures
        by the kind of leg the grasp was nearest (:func:`~cgp_gpytorch_tasks.grasping.expert.nearest_candidates`:
        ``"obstacle"``/``"yaw"`` are mode errors, ``"expert"`` precision errors; ``"no_action"``
        where the policy failed to sample, a failed execution too) and the median
        x-y miss of successes and of precision errors; the states, actions and outcomes.
    """
    executions = _check_count("executions", executions)
    paper_executions = min(_check_count("paper_executions", paper_executions), executions)
    states = draw_test_states(executions, seed)
    actions, no_action = sample_actions(model, states, seed)
    success, reason, nearest = _executed(states, actions, no_action)
    modes = num_modes(states)
    k, k40 = int(success.sum()), int(success[:paper_executions].sum())
    low, high = wilson_interval(k, executions)
    low40, high40 = wilson_interval(k40, paper_executions)
    failed = ~success
    failures_by_kind = {kind: int((failed & (nearest["kind"] == kind)).sum()) for kind in FAILURE_KINDS}
    imprecise = failed & (nearest["kind"] == "expert")
    miss = {"success": _median_or_nan(nearest["miss_xy_cm"][success]),
            "failure_at_expert_leg": _median_or_nan(nearest["miss_xy_cm"][imprecise])}
    by_modes = {}
    for m in range(1, 5):
        sel = modes == m
        if sel.any():
            by_modes[str(m)] = {"successes": int(success[sel].sum()), "executions": int(sel.sum()),
                                "rate": float(success[sel].mean())}
    return {
        "successes": k, "executions": executions, "rate": k / executions,
        "wilson_low": low, "wilson_high": high,
        "successes_40": k40, "executions_40": paper_executions, "rate_40": k40 / paper_executions,
        "wilson_low_40": low40, "wilson_high_40": high40,
        "by_num_modes": by_modes, "reasons": {r: int((reason == r).sum()) for r in np.unique(reason)},
        "failures_by_leg_kind": failures_by_kind, "median_miss_xy_cm": miss,
        "states": states, "actions": actions, "success": success, "reason": reason,
        "num_modes": modes, "nearest": nearest,
    }


def _median_or_nan(values: np.ndarray) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def figure_grasps(model, seed: int, state=FIGURE_STATE, k: int = FIGURE_SAMPLES):
    """``k`` sampled grasps ``[k, 4]`` at ``state`` and their simulated success ``[k]`` (fewer
    where the policy failed to sample some: :func:`~cgp_gpytorch_tasks.evaluation.sampling.samples_at_state`)."""
    torch.manual_seed(30_000 + seed)
    a = np.clip(samples_at_state(model, state, k).reshape(-1, 4), ACTION_LOW.astype(np.float64),
                ACTION_HIGH.astype(np.float64))
    if not len(a):
        return a, np.zeros(0, dtype=bool)
    return a, np.asarray(evaluate_grasps(np.asarray(state, dtype=np.float64), a).success)


def draw_validation_states(executions: int, seed: int) -> np.ndarray:
    """The ``executions`` validation states ``[n, 2]`` of a seed: uniform like the test states,
    from another random stream, so a setting chosen on them has not seen the test executions."""
    return sample_states(_check_count("executions", executions), np.random.default_rng(60_000 + seed))


def choose_temperature(model, seed: int, temperatures=TEMPERATURES,
                       executions: int = VALIDATION_EXECUTIONS, draws: int = VALIDATION_DRAWS
                       ) -> tuple[float, dict[str, float]]:
    """The sampling temperature of a trained policy, chosen on validation executions.

    Each τ in ``temperatures`` is executed ``draws`` times at each of the same
    :func:`draw_validation_states` (common random numbers); the choice is the largest τ whose
    success is within one binomial standard error (of ``executions × draws`` trials) of the
    best, so a setting closer to the model's own predictive (τ = 1) wins a tie.

    :returns: ``(τ, {str(τ): success rate})``.
    """
    if not temperatures:
        raise ValueError("`temperatures` must be a non-empty list of numbers > 0.")
    temperatures = [check_temperature(t) for t in temperatures]
    draws = _check_count("draws", draws)
    states = np.tile(draw_validation_states(executions, seed), (draws, 1))
    rates = {}
    for t in temperatures:
        torch.manual_seed(70_000 + seed)
        actions, no_action = sample_actions_or_nan(
            TemperedPolicy(model, t), torch.as_tensor(states, dtype=model.dtype))
        actions = np.clip(actions.reshape(len(states), 4), ACTION_LOW.astype(np.float64),
                          ACTION_HIGH.astype(np.float64))
        rates[str(t)] = float(_executed(states, actions, no_action)[0].mean())
    return pick_temperature(rates, len(states)), rates


def pick_temperature(rates: dict[str, float], executions: int) -> float:
    """The largest τ (the keys of ``rates``) whose success rate is within one binomial standard
    error (at ``executions`` trials) of the best rate."""
    best = max(rates.values())
    margin = math.sqrt(best * (1 - best) / executions)
    return max(float(t) for t, rate in rates.items() if rate >= best - margin)


def _job(job: dict) -> dict:
    """Train one model on one seed's demonstrations and evaluate it (a module-level function,
    so :func:`cgp_gpytorch_tasks.evaluation.parallel.run_jobs` can run it in a worker process), on
    ``job["threads"]`` torch threads; the process's own count is put back afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(job.get("threads", 1))
    try:
        return _train_and_evaluate(job)
    finally:
        torch.set_num_threads(before)


def _train_and_evaluate(job: dict) -> dict:
    spec, seed = job["spec"], job["seed"]
    if job.get("dataset") is not None:
        states, actions = read_pairs(job["dataset"])
        data = {"states": states, "actions": actions}
    else:
        data = make_dataset(job["demonstrations"], seed=seed)
    parts = training_provenance(job.get("checkpoint"), job.get("resume", False))
    with cg.settings.minibatch_bound(job["minibatch_bound"]):
        model, history, seconds = train_grasp_policy(spec, data["states"], data["actions"],
                                                     seed=seed, scaling=job["scaling"],
                                                     progress=job["progress"],
                                                     checkpoint=job.get("checkpoint"),
                                                     checkpoint_every=CHECKPOINT_EVERY,
                                                     resume=job.get("resume", False))
    temperature, validation = job.get("temperature"), None
    if temperature == "validation":
        temperature, validation = choose_temperature(model, seed,
                                                     executions=job["validation_executions"])
    if temperature is not None and temperature != 1.0:
        model = TemperedPolicy(model, temperature)
    evaluation = evaluate_policy(model, job["executions"], seed, job["paper_executions"])
    latency = action_latency(model, [list(FIGURE_STATE)])
    fig_actions, fig_success = figure_grasps(model, seed)
    steps = len(history.objective)
    # CPU seconds (all parts of a resumed run; NaN for a checkpoint older than their count):
    # the wall time the training would take on an idle core, where the wall time shares it
    run = {"model": spec.name, "seed": seed, "train_seconds": seconds,
           "train_cpu_seconds": float(history.total_cpu_seconds), "steps": steps,
           "seconds_per_step": seconds / max(1, steps), "action_ms": 1e3 * latency,
           "batch_size": spec.fit_kwargs.get("batch_size"), "scaling": job["scaling"],
           "temperature": 1.0 if temperature is None else float(temperature),
           **({"validation_rates": validation} if validation is not None else {}),
           "provenance_parts": parts,
           **{k: v for k, v in evaluation.items()
              if k not in ("states", "actions", "success", "reason", "num_modes", "nearest")}}
    if "nfe_forward" in history.extras:
        run["nfe_forward_per_round"] = [int(v) for v in history.extras["nfe_forward"]]
        run["mean_nfe_forward_per_step"] = float(np.sum(history.extras["nfe_forward"]) / max(1, steps))
    if history.stopped_early:
        run["stopped_early"] = history.stopped_early
    return {"run": run, "evaluation": evaluation, "figure": (fig_actions, fig_success)}


# ------------------------------------------------------------------------------ the study
def reproduce(preset: str = "quick", *, seeds: int = 1, out: str = "results/grasping",
              models: list[str] | None = None, batch_size: int | None = None,
              executions: int | None = None, scaling: str | None = None,
              rnode: float | None = None, mixing: str | None = None,
              gate_lr_ratio: float | None = None, gate_fit_iterations: int | None = None,
              rounds: int | None = None, m_steps: int | None = None,
              lr_decay: float | None = None, minibatch_bound: str | None = None, full_batch_rounds: int | None = None,
              flow_modes=None, flow_noise_std: float | None = None, trace: str | None = None,
              temperature: float | str | None = None, workers: int = 0, threads: int = 1,
              ray=None, demonstrations=None, progress: bool = True,
              figures: bool = True, resume: bool = False) -> dict:
    """Run the study; write ``results.json``, ``results.csv``, ``executions.csv``, the
    demonstrations and ``fig14_grasps.png`` under ``out``; print the table.

    Every training checkpoints its run to ``out/checkpoints/<model>_seed<k>.pt`` after each EM
    round (MLE decay period) and every :data:`CHECKPOINT_EVERY` seconds within one; ``resume=True`` continues the runs
    stored there (a killed or time-limited study picks up where it stopped; finished trainings are
    only evaluated again) and starts the others.

    :param preset: ``"quick"``, ``"paper"`` or ``"tiny"`` (see :data:`PRESETS`).
    :param seeds: independent repetitions (data, training, test states); counts are pooled.
    :param out: output folder (created).
    :param models: a subset, by name (``"CGP-Flow (M=3)"``) or kind (``"OMGP"``, ``"NGGP"``,
        ``"CGP-Flow"``).
    :param batch_size: override the mini-batch size of every model that supports one; ``0`` trains
        them on full batches (NGGP is always full batch).
    :param executions: override the number of test executions (the paper's 40 stay the first 40).
    :param scaling: override the units the models learn in: ``"task"`` or ``"standardize"``
        (see :mod:`cgp_gpytorch_tasks.grasping.policy`).
    :param rnode: RNODE weight for the flow models.
    :param mixing: ``"constant"`` or ``"state"`` mixing weights for the OMGP-based models
        (``None``: the preset's, constant).
    :param gate_lr_ratio: with ``mixing="state"``, the state gate's learning rate relative to the
        OMGP base's (``None``: the library's, 0.1).
    :param gate_fit_iterations: with ``mixing="state"``, L-BFGS iterations that fit the gate to
        the final q(Z) after training (``cg.CGPFlow(gate_fit_iterations=)``; ``None``: 0, none).
    :param rounds: EM rounds of the OMGP-based models (``None``: the preset's).
    :param m_steps: Adam steps per EM round of the OMGP-based models (``None``: the preset's);
        with ``rounds``, the same total steps can be spread over more E-steps.
    :param lr_decay: learning-rate factor per EM round of the OMGP-based models (``None``: the
        preset's, 0.9); spreading the steps over k times more rounds keeps the paper's decay
        per step with ``0.9 ** (1 / k)``.
    :param minibatch_bound: the OMGP bound a mini-batch M-step estimates
        (:class:`cgp_gpytorch.settings.minibatch_bound`): ``"uncollapsed"`` or ``"collapsed"``
        (the batch's collapsed bound, points weighted N/B); ``None``: the preset's (``paper``
        and ``quick``: collapsed), else the library's default.
    :param full_batch_rounds: the last this many EM rounds of every mini-batched model take
        full-batch M-steps (``cg.fit``'s ``full_batch_rounds``; ``None``: 0).
    :param flow_modes: M values of the CGP-Flow rows (``None``: the preset's 2 and 3), each the
        preset's CGP-Flow (M = 3) with another ``num_modes``; ``models`` then picks among them.
    :param flow_noise_std: the CGP-Flow base's initial noise σ (``None``: the preset's; paper
        0.1, the OMGPs' 0.02).
    :param trace: the flow models' trace estimator in training solves (``"exact"``,
        ``"hutchinson"``; ``None``: the library's ``"auto"``, exact for this 4-D action).
    :param temperature: the temperature every model's policy is executed at
        (``predict(x, temperature=τ)``: each base component's standard deviation times τ; a
        finished training can be evaluated again at another): a number τ > 0, or
        ``"validation"`` to choose τ per training from :data:`TEMPERATURES` on
        :data:`VALIDATION_DRAWS` executions at each of :data:`VALIDATION_EXECUTIONS` states other
        than the test ones (:func:`choose_temperature`); ``None``: 1, the model's predictive.
    :param workers: train the (model, seed) jobs in this many processes
        (:func:`cgp_gpytorch_tasks.evaluation.parallel.run_jobs`); ``0`` = serially in this process.
        Training times measured in parallel share the CPU.
    :param demonstrations: train every seed on this local Minari dataset (an id or its folder,
        e.g. written by ``cgp-flows demonstrations grasping``; states [2], actions [4] in the
        task's units) instead of drawing the preset's demonstrations per seed; the seeds then
        differ in training and test states only.
    :param ray: a Ray cluster address (``"local"``, ``"auto"``, ``"ray://host:10001"``) or an
        initialised ``ray`` module: run the jobs as Ray tasks of ``threads`` CPUs instead
        (``workers`` is then ignored). A job's numbers depend only on its model and seed, so
        they are the local run's; its checkpoint path is read and written on the node that runs it.
    :param threads: torch threads of each training (and evaluation). One suits the mini-batched
        models here; the paper-preset NGGP's full-batch steps (2000 points, the exact trace) gain
        from more (``docs/results/grasping.md``). The training's CPU seconds then count every thread, so they no longer equal the time on one
        core; the threads are recorded in each run's ``provenance_parts``.
    :param resume: continue the trainings checkpointed under ``out`` by an earlier call with the
        same options (``cg.fit(resume=True)``; a checkpoint of other options is refused).
    :returns: the report written to ``results.json``.
    """
    specs = _select_specs(preset, models, batch_size, rnode, mixing, rounds, m_steps, lr_decay,
                          full_batch_rounds, flow_modes, flow_noise_std, trace, gate_lr_ratio,
                          gate_fit_iterations)
    if minibatch_bound is None:  # the preset's, else the library's
        minibatch_bound = PRESETS[preset].get("minibatch_bound", cg.settings.minibatch_bound.default)
    minibatch_bound = cg.settings.minibatch_bound.check(minibatch_bound)  # before any training
    seeds = _check_count("seeds", seeds)
    if temperature is not None and temperature != "validation":
        temperature = check_temperature(temperature)  # before any training
    config = dict(PRESETS[preset])
    if executions is not None:
        config["executions"] = _check_count("executions", executions)
    if scaling is not None:
        if scaling not in SCALINGS:
            raise ValueError(f"`scaling` must be one of {SCALINGS}, got {scaling!r}.")
        config["scaling"] = scaling
    workers = _check_count("workers", workers, minimum=0)
    threads = _check_count("threads", threads)
    if not isinstance(out, (str, os.PathLike)):
        raise ValueError(f"`out` must be a folder path, got {out!r}.")
    os.makedirs(os.path.join(out, "checkpoints"), exist_ok=True)
    start = time.perf_counter()
    if demonstrations is not None:
        states, actions = read_pairs(demonstrations)  # a missing or unreadable set fails here
        if states.shape[1] != 2 or actions.shape[1] != 4:
            raise ValueError(f"`demonstrations` must hold grasping states [N, 2] and actions "
                             f"[N, 4], got {list(states.shape)} and {list(actions.shape)}.")
        demonstrations = os.fspath(demonstrations)
    else:
        for seed in range(seeds):
            data = make_dataset(config["demonstrations"], seed=seed)
            save_dataset(os.path.join(out, f"demonstrations_seed{seed}.npz"), data)
    jobs = [{"spec": spec, "seed": seed, "demonstrations": config["demonstrations"],
             "dataset": demonstrations,
             "executions": config["executions"], "paper_executions": config["paper_executions"],
             "scaling": config["scaling"], "progress": progress and workers == 0 and ray is None,
             "minibatch_bound": minibatch_bound, "resume": bool(resume),
             "temperature": temperature, "threads": threads,
             "validation_executions": config.get("validation_executions", VALIDATION_EXECUTIONS),
             "checkpoint": os.path.join(out, "checkpoints", f"{_file_name(spec.name)}_seed{seed}.pt")}
            for seed in range(seeds) for spec in specs]
    if ray is not None:
        from ..evaluation.parallel import run_jobs

        results = run_jobs(_job, jobs, ray=ray, threads=threads, progress=progress, desc="grasping")
        if progress:
            for r in results:
                _print_run(r["run"])
    elif workers == 0:
        results = []
        for job in jobs:
            results.append(_job(job))
            if progress:
                _print_run(results[-1]["run"])
    else:
        from ..evaluation.parallel import run_jobs

        results = run_jobs(_job, jobs, workers=workers, progress=progress, desc="grasping")
        if progress:
            for r in results:
                _print_run(r["run"])
    rows = [r["run"] for r in results]
    summary = _summarise(specs, rows)
    report = {"preset": preset, "seeds": seeds, "batch_size": batch_size, "rnode": rnode,
              "mixing": mixing, "gate_lr_ratio": gate_lr_ratio,
              "gate_fit_iterations": gate_fit_iterations, "rounds": rounds,
              "m_steps": m_steps, "lr_decay": lr_decay,
              "minibatch_bound": minibatch_bound, "full_batch_rounds": full_batch_rounds,
              "flow_modes": None if flow_modes is None else [int(m) for m in flow_modes],
              "flow_noise_std": flow_noise_std, "trace": trace, "temperature": temperature,
              "threads": threads, "scaling": config["scaling"],
              "executions": config["executions"], "paper_executions": config["paper_executions"],
              "demonstrations": config["demonstrations"], "dataset": demonstrations,
              "figure_state": list(FIGURE_STATE),
              "wall_seconds": time.perf_counter() - start, "runs": rows, "summary": summary,
              "paper_table": PAPER_TABLE, "specs": [asdict(s) for s in specs],
              "provenance": provenance()}
    _write_outputs(out, report, results)
    if figures:
        seed0 = [(r["run"]["model"], r["figure"]) for r in results if r["run"]["seed"] == 0]
        report["figure"] = plot_figure14(seed0, os.path.join(out, "fig14_grasps.png"))
    report["wall_seconds"] = time.perf_counter() - start
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(report, f, indent=2, default=_json_default)
    print(format_table(summary))
    return report


def _file_name(model_name: str) -> str:
    """``"CGP-Flow (M=3)"`` -> ``"CGP-Flow_M_3"``: a model's name as a file name."""
    return re.sub(r"[^A-Za-z0-9-]+", "_", model_name).strip("_")


def _print_run(run: dict) -> None:
    print(f"  seed {run['seed']} {run['model']:15s} success {run['rate']:6.1%} "
          f"(first {run['executions_40']}: {run['rate_40']:6.1%})  train {run['train_seconds']:7.1f} s "
          f"({run['train_cpu_seconds']:.1f} CPU s)  "
          f"action {run['action_ms']:6.1f} ms", flush=True)


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    return str(obj)


_CSV_FIELDS = ["model", "seed", "successes", "executions", "rate", "wilson_low", "wilson_high",
               "successes_40", "executions_40", "rate_40", "wilson_low_40", "wilson_high_40",
               "train_seconds", "train_cpu_seconds", "steps", "seconds_per_step", "action_ms", "batch_size",
               "mean_nfe_forward_per_step"]


def _write_outputs(out: str, report: dict, results: list[dict]) -> None:
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(report, f, indent=2, default=_json_default)
    with open(os.path.join(out, "results.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=_CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(report["runs"])
    with open(os.path.join(out, "executions.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["model", "seed", "index", "chair_rot_deg", "obstacle_rot_deg", "x_cm",
                         "y_cm", "z_cm", "yaw_deg", "num_modes", "success", "reason",
                         "nearest_leg", "leg_kind", "miss_xy_cm", "miss_yaw_deg"])
        for r in results:
            e, near = r["evaluation"], r["evaluation"]["nearest"]
            for i, (s, a) in enumerate(zip(e["states"], e["actions"], strict=True)):
                writer.writerow([r["run"]["model"], r["run"]["seed"], i, *np.round(s, 4),
                                 *np.round(a, 4), int(e["num_modes"][i]), int(e["success"][i]),
                                 e["reason"][i], int(near["leg"][i]), near["kind"][i],
                                 round(float(near["miss_xy_cm"][i]), 4),
                                 round(float(near["miss_yaw_deg"][i]), 3)])


def _summarise(specs, rows) -> dict:
    summary = {}
    for spec in specs:
        r = [x for x in rows if x["model"] == spec.name]
        succ, n = sum(x["successes"] for x in r), sum(x["executions"] for x in r)
        s40, n40 = sum(x["successes_40"] for x in r), sum(x["executions_40"] for x in r)
        low, high = wilson_interval(succ, n)
        low40, high40 = wilson_interval(s40, n40)
        rates = mean_and_spread([x["rate"] for x in r]) if len(r) > 1 else None
        by_modes = {}
        for m in ("1", "2", "3", "4"):
            k = sum(x["by_num_modes"].get(m, {}).get("successes", 0) for x in r)
            t = sum(x["by_num_modes"].get(m, {}).get("executions", 0) for x in r)
            if t:
                by_modes[m] = k / t
        summary[spec.name] = {
            "successes": succ, "executions": n, "rate": succ / n, "wilson_low": low,
            "wilson_high": high, "successes_40": s40, "executions_40": n40, "rate_40": s40 / n40,
            "wilson_low_40": low40, "wilson_high_40": high40,
            "rate_mean": rates.mean if rates else succ / n, "rate_std": rates.std if rates else 0.0,
            "train_seconds": float(statistics.median(x["train_seconds"] for x in r)),
            "train_cpu_seconds": float(statistics.median(x["train_cpu_seconds"] for x in r)),
            "train_cpu_seconds_max": float(max(x["train_cpu_seconds"] for x in r)),
            "seconds_per_step": float(statistics.median(x["seconds_per_step"] for x in r)),
            "action_ms": float(statistics.median(x["action_ms"] for x in r)),
            "rate_by_num_modes": by_modes,
            "failures_by_leg_kind": {kind: sum(x["failures_by_leg_kind"][kind] for x in r)
                                     for kind in FAILURE_KINDS},
            "paper_rate": PAPER_TABLE.get(spec.name, {}).get("rate"),
        }
    ref = REFERENCE_MODEL if REFERENCE_MODEL in summary else next(
        (s.name for s in specs if s.kind == "CGP-Flow"), None)
    if ref is not None:
        a = summary[ref]
        for name, b in summary.items():
            if name == ref:
                continue
            b["reference"] = ref
            b["chi2"], b["p"] = chi2_test(a["successes"], a["executions"], b["successes"],
                                          b["executions"])
            b["chi2_40"], b["p_40"] = chi2_test(a["successes_40"], a["executions_40"],
                                                b["successes_40"], b["executions_40"])
    return summary


def format_table(summary: dict) -> str:
    """The results as a text table (one row per model)."""
    first = next(iter(summary.values()), {"executions_40": 0, "executions": 0})
    n40, n = first["executions_40"], first["executions"]
    head = (f"{'model':15s} {f'succ. ({n40})':>10s} {'95% Wilson':>15s} {f'succ. ({n})':>11s} "
            f"{'95% Wilson':>15s} {'p vs ref':>9s} {'train s':>8s} {'CPU s':>8s} {'ms/act':>7s} "
            f"{'paper':>6s} {'by modes 1/2/3/4':>20s} {'fail mode/prec.':>16s}")
    lines = [head]
    for name, s in summary.items():
        p = f"{s['p']:.2g}" if "p" in s else "ref"
        paper = f"{s['paper_rate']:.0%}" if s.get("paper_rate") is not None else "-"
        modes = "/".join(f"{s['rate_by_num_modes'][m]:.0%}" if m in s["rate_by_num_modes"] else "-"
                         for m in ("1", "2", "3", "4"))
        kinds = s["failures_by_leg_kind"]
        fails = f"{kinds['obstacle'] + kinds['yaw']}/{kinds['expert']}"
        lines.append(
            f"{name:15s} {s['rate_40']:10.1%} {_interval(s, '_40'):>15s} {s['rate']:11.1%} "
            f"{_interval(s, ''):>15s} {p:>9s} {s['train_seconds']:8.1f} "
            f"{s['train_cpu_seconds']:8.1f} {s['action_ms']:7.1f} "
            f"{paper:>6s} {modes:>20s} {fails:>16s}")
    # the reference is CGP-Flow (M=3), or the first flow when it is not in the table
    ref = next((s["reference"] for s in summary.values() if "reference" in s), None)
    compared = f"p: χ² test against {ref} on all executions" if ref else "p: no other model to compare"
    lines.append(f"(success over the first {n40} and all {n} executions; {compared}; "
                 "paper: Table 3, 40 real-robot executions;\n"
                 " fail mode/prec.: failed grasps nearest a leg the expert does not offer (removed "
                 "by the obstacle or the wrist range) / nearest one it offers)")
    return "\n".join(lines)


def _interval(s: dict, suffix: str) -> str:
    return f"[{s['wilson_low' + suffix]:.0%}, {s['wilson_high' + suffix]:.0%}]"


# ------------------------------------------------------------------------------ figure
def plot_figure14(panels, path: str, state=FIGURE_STATE, *, expert_seed: int = 0) -> str:
    """Fig. 14 of the paper: ``FIGURE_SAMPLES`` sampled grasps per model at a three-mode state
    (green: success, red: failure), one panel per model, the expert's own samples first.

    :param panels: ``[(name, (actions [k, 4], success [k])), ...]``.
    """
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend stays as it is

    from .plots import plot_grasps

    rng = np.random.default_rng(expert_seed)
    expert = Expert().sample(np.repeat(np.asarray([state], dtype=np.float64), FIGURE_SAMPLES, 0),
                             rng=rng)
    panels = [("expert", (expert, None)), *panels]
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(4.2 * cols, 4.2 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, (name, (actions, success)) in zip(axes.flat, panels, strict=False):
        plot_grasps(state, actions, success, ax=ax, legend=True, show_candidates=True,
                    title=f"{name}: {len(actions)} sampled grasps")
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85)  # the obstacle is upper right
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"grasps at the three-mode state (chair {state[0]:g}°, obstacle {state[1]:g}°)")
    fig.savefig(path, dpi=110)
    return path


# ------------------------------------------------------------------------------ time estimate
def estimate_training_time(preset: str = "paper", *, models: list[str] | None = None,
                           batch_size: int | None = None, steps: int = 3, seed: int = 0,
                           progress: bool = True) -> dict:
    """Extrapolate each model's training time from a few timed steps on this machine.

    Builds each model on the preset's demonstrations, times one E-step (EM models) and the
    median of ``steps`` Adam steps (as :func:`cgp_gpytorch.fit` takes them, with the preset's
    mini-batches), and returns ``rounds · (E-step + m_steps · step)`` or ``steps · step``.  The
    flows start at the identity map, whose ODE solves are the cheapest; a trained flow needs
    more function evaluations, so for them this is a lower bound.
    """
    specs = _select_specs(preset, models, batch_size, None)
    steps = _check_count("steps", steps)
    config = PRESETS[preset]
    data = make_dataset(config["demonstrations"], seed=seed)
    states, actions, extra = data["states"], data["actions"], {}
    if config["scaling"] == "task":
        t = TaskScaling.fit(states, actions)
        states, actions, extra = t.states(states), t.actions(actions), {"standardize": False}
    x = torch.as_tensor(states, dtype=torch.float64)
    y = torch.as_tensor(actions, dtype=torch.float64)
    out = {}
    for spec in specs:
        cls = MODEL_CLASSES[spec.kind]
        torch.manual_seed(seed)
        model = cls(x, y, seed=seed, **spec.model_kwargs, **extra)
        fit = {**cls.fit_defaults, **spec.fit_kwargs}
        e_step = 0.0
        if model.training_procedure == "em":
            t0 = time.perf_counter()
            with torch.no_grad():
                model.e_step(max_iters=fit["e_step_max_iters"], tol=fit["e_step_tol"])
            e_step = time.perf_counter() - t0
        optimizer = torch.optim.Adam(model.parameter_groups(fit["lr"]))
        generator = torch.Generator().manual_seed(seed)
        size = fit.get("batch_size")
        times = []
        model.train()
        for _ in range(steps + 1):  # the first step warms up
            t0 = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            if size is None or size >= model.num_data:
                objective = model.objective()
            else:
                objective = model.objective(batch=torch.randperm(model.num_data, generator=generator)[:size])
            (-objective / model.num_data).backward()
            optimizer.step()
            times.append(time.perf_counter() - t0)
        step = statistics.median(times[1:])
        if model.training_procedure == "em":
            total = fit["rounds"] * (e_step + fit["m_steps"] * step)
            n_steps = fit["rounds"] * fit["m_steps"]
        else:
            total, n_steps = fit["steps"] * step, fit["steps"]
        out[spec.name] = {"seconds_per_step": step, "e_step_seconds": e_step, "steps": n_steps,
                          "batch_size": size, "estimated_seconds": total,
                          "paper_seconds": PAPER_TABLE.get(spec.name, {}).get("train_seconds")}
        if progress:
            print(f"  {spec.name:15s} {step:7.3f} s/step (batch {size or 'full'})  E-step "
                  f"{e_step:6.2f} s  x {n_steps} steps -> ~{total / 60:7.1f} min", flush=True)
    return out


# ------------------------------------------------------------------------------ command line
def main(argv: list[str] | None = None) -> int:
    """``python -m cgp_gpytorch_tasks.grasping.reproduce ARGS`` is ``cgp-flows reproduce grasping ARGS``
    (:mod:`cgp_gpytorch_tasks.cli`: every option, ``--estimate`` for the extrapolated training times)."""
    import sys

    from cgp_gpytorch_tasks.cli import main as cli_main

    return cli_main(["reproduce", "grasping", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
