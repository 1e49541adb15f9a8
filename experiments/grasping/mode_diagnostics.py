"""Where a trained grasping policy's base modes go, and how much a better gate could gain.

    python -m experiments.grasping.mode_diagnostics RUN_FOLDER [--samples 100] [--repeats 3]

For every ``checkpoints/<model>_seed<k>.pt`` of a grasping run (``cgp-flows reproduce grasping
... --out RUN_FOLDER``) with a mixture predictive (OMGP, CGP-Flow) it prints

* **the demonstrations' modes by leg**: how many demonstrations at each leg each base mode holds
  (the argmax of its responsibilities). One mode can serve different legs in different parts
  of the state space (with three modes for four legs it must), so *which* modes a state needs
  changes across the state space as well as *how many*;
* **where each mode's samples land** at the seed's test states (``--samples`` per state and
  mode): by the expert's number of modes there, the gate's mean weight on modes whose samples
  land at a leg the expert does not offer (removed by the obstacle or outside the wrist's
  range) more often than ``--invalid-fraction`` (default 0.5), and the expected share of
  grasps at such legs;
* **simulated success** (``--repeats`` draws per test state) with the trained weights and with
  those modes switched off (their weight given to the others). The second is an *oracle* gate:
  it knows the expert's legs, so no policy has it; it bounds what a better gate alone could
  gain, with the flow and the base as trained.

The test states are the seed's evaluation states (:func:`~cgp_gpytorch_tasks.grasping.reproduce.draw_test_states`)
but the random numbers are this script's, so "trained weights" re-estimates the recorded
success rather than repeating it. The models are the checkpoints as stored (a finished run's
file holds the model its evaluation used), in the task units of
:class:`~cgp_gpytorch_tasks.grasping.policy.TaskScaling` fitted to the seed's demonstrations, as in training.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import torch
from torch.distributions import TransformedDistribution

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.grasping.dataset import load_dataset
from cgp_gpytorch_tasks.grasping.env import ACTION_HIGH, ACTION_LOW
from cgp_gpytorch_tasks.grasping.expert import nearest_candidates, num_modes
from cgp_gpytorch_tasks.grasping.policy import ScaledPolicy, TaskScaling
from cgp_gpytorch_tasks.grasping.reproduce import draw_test_states
from cgp_gpytorch_tasks.grasping.simulate import evaluate_grasps

from .gate_diagnostics import run_checkpoints

__all__ = ["component_actions", "mode_legs", "invalid_modes", "gated_success", "switch_off",
           "load_policy", "add_sampling_arguments", "check_sampling_arguments", "main"]


def component_actions(policy, states, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Draws of every base mode of ``policy`` at ``states`` ``[n, 2]`` (degrees).

    :returns: ``actions [samples, n, M, 4]`` (cm, degrees; column m: what the policy samples
        when it picks mode m) and the mixing weights ``[n, M]``.
    :raises TypeError: if the predictive is not a mixture (a Gaussian mixture, or one pushed
        through a flow), possibly behind affine maps to the task's units.
    """
    dist = policy.predict(states)
    transforms = []
    # (a FlowMixture is a TransformedDistribution whose flow is conditioned per state: it draws
    # its components' actions itself)
    while isinstance(dist, TransformedDistribution) and not hasattr(dist, "component_sample"):
        transforms = list(dist.transforms) + transforms
        dist = dist.base_dist
    if not hasattr(dist, "component_sample"):
        raise TypeError(f"the policy's predictive must be a mixture with component_sample, got "
                        f"{type(dist).__name__}")
    with torch.no_grad():
        actions = dist.component_sample(torch.Size([samples]))
        for t in transforms:
            actions = t(actions)
    base = getattr(dist, "base", dist)  # a FlowMixture's weights are its base's
    return actions.cpu().numpy().astype(np.float64), base.weights.cpu().numpy().astype(np.float64)


def mode_legs(model, states, actions) -> np.ndarray:
    """Demonstrations per (leg, mode) ``[4, M]``: the leg each demonstration grasped (the
    nearest candidate) against the mode with its largest responsibility."""
    legs = nearest_candidates(states, actions)["leg"]
    modes = model.responsibilities.argmax(-1).cpu().numpy()
    table = np.zeros((4, model.responsibilities.shape[-1]), dtype=np.int64)
    np.add.at(table, (legs, modes), 1)
    return table


def invalid_modes(states, actions, invalid_fraction: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Per state and mode, the share of the mode's samples nearest a leg the expert does not
    offer, and whether it exceeds ``invalid_fraction``.

    :param states: ``[n, 2]``. :param actions: ``[S, n, M, 4]`` (:func:`component_actions`).
    :returns: ``share [n, M]`` and ``invalid [n, M]`` (bool).
    """
    if not 0.0 <= invalid_fraction <= 1.0:
        raise ValueError(f"`invalid_fraction` must be in [0, 1], got {invalid_fraction!r}")
    s, n, m, _ = actions.shape
    tiled = np.broadcast_to(np.asarray(states, dtype=np.float64)[None, :, None, :], (s, n, m, 2))
    kind = nearest_candidates(tiled.reshape(-1, 2), actions.reshape(-1, 4))["kind"]
    share = (kind.reshape(s, n, m) != "expert").mean(0)
    return share, share > invalid_fraction


def gated_success(states, actions, weights, seed: int, repeats: int = 1) -> float:
    """Simulated success of the mixture with ``weights`` ``[n, M]``: at each state a mode drawn
    from its row, and that mode's next sample in ``actions`` ``[S, n, M, 4]`` executed (clipped
    into the action box, as the evaluation does); the mean over ``repeats`` ≤ S draws. The
    modes are drawn by inverting the rows' CDFs at uniforms of ``seed``, so two weightings
    under one seed are compared on common random numbers."""
    s, n, _, _ = actions.shape
    if not 1 <= repeats <= s:
        raise ValueError(f"`repeats` must be in 1..{s} (the samples drawn), got {repeats!r}")
    p = weights / weights.sum(-1, keepdims=True)
    rng = np.random.default_rng(seed)
    rates = []
    for k in range(repeats):
        mode = (rng.random(n)[:, None] > np.cumsum(p, -1)).sum(-1).clip(max=p.shape[-1] - 1)
        a = np.clip(actions[k, np.arange(n), mode], ACTION_LOW.astype(np.float64),
                    ACTION_HIGH.astype(np.float64))
        rates.append(float(np.mean(evaluate_grasps(states, a).success)))
    return float(np.mean(rates))


def switch_off(weights: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``weights`` with the ``off`` modes at zero, rows renormalised (a row with every mode off
    keeps its weights)."""
    kept = np.where(off, 0.0, weights)
    empty = kept.sum(-1) == 0
    kept[empty] = weights[empty]
    return kept / kept.sum(-1, keepdims=True)


def load_policy(path: str, run: str, seed: int):
    """The checkpoint at ``path`` of seed ``seed`` of grasping run ``run``: ``(model, policy,
    demonstrations)``, the policy in task units as in training (unless the run standardised)."""
    demos = load_dataset(os.path.join(run, f"demonstrations_seed{seed}.npz"))
    scaling = "task"
    results = os.path.join(run, "results.json")
    if os.path.exists(results):
        with open(results) as f:
            scaling = json.load(f).get("scaling", "task")
    model = cg.load(path)
    policy = model if scaling == "standardize" else ScaledPolicy(
        model, TaskScaling.fit(demos["states"], demos["actions"]))
    return model, policy, demos


def add_sampling_arguments(parser: argparse.ArgumentParser) -> None:
    """``--samples``, ``--repeats`` and ``--executions``: how a diagnostic draws the modes and
    simulates the policy (check them with :func:`check_sampling_arguments`)."""
    parser.add_argument("--samples", type=int, default=100, help="samples per test state and mode")
    parser.add_argument("--repeats", type=int, default=3,
                        help="simulated draws per test state for each success rate")
    parser.add_argument("--executions", type=int, default=400, help="test states per seed")


def check_sampling_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The command line's error (``parser.error``) for sampling arguments out of range."""
    if args.samples < 1 or not 1 <= args.repeats <= args.samples or args.executions < 1:
        parser.error("need --samples >= 1, 1 <= --repeats <= --samples and --executions >= 1")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.grasping.mode_diagnostics",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("run", help="the --out folder of a grasping run")
    add_sampling_arguments(parser)
    parser.add_argument("--invalid-fraction", type=float, default=0.5,
                        help="a mode whose samples land at invalid legs more often than this is "
                             "switched off by the oracle gate")
    args = parser.parse_args(argv)
    check_sampling_arguments(parser, args)
    torch.set_num_threads(1)
    for seed, path in run_checkpoints(parser, args.run):
        model, policy, demos = load_policy(path, args.run, seed)
        name = os.path.basename(path)
        if not hasattr(model, "responsibilities"):
            print(f"{name}: not a mixture model, skipped")
            continue
        print(name)
        table = mode_legs(model, demos["states"], demos["actions"])
        for leg, row in enumerate(table):
            print(f"  demonstrations at leg {leg} by mode: {row.tolist()}")
        states = draw_test_states(args.executions, seed)
        torch.manual_seed(40_000 + seed)
        actions, weights = component_actions(policy, states, args.samples)
        share, invalid = invalid_modes(states, actions, args.invalid_fraction)
        modes = num_modes(states)
        for k in np.unique(modes):
            sel = modes == k
            print(f"  {k} mode(s), {sel.sum():3d} test states: weight on modes with more than "
                  f"{args.invalid_fraction:g} of their grasps at invalid legs "
                  f"{np.mean((weights * invalid).sum(-1)[sel]):.3f}, expected grasps at invalid "
                  f"legs {np.mean((weights * share).sum(-1)[sel]):.3f}")
        trained = gated_success(states, actions, weights, 50_000 + seed, args.repeats)
        oracle = gated_success(states, actions, switch_off(weights, invalid), 50_000 + seed,
                               args.repeats)
        print(f"  simulated success ({args.repeats} x {args.executions}): trained weights "
              f"{trained:.2%}, oracle gate {oracle:.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
