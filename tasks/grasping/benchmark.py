"""Measure the grasping task: ``python -m cgp_gpytorch_tasks.grasping.benchmark [--n 500] [--physical 300]``.

Prints (a) the expert's success rate and CPU time per grasp over ``n`` random states,
(b) the frequencies of 1-4 expert modes (exact and over the states) and, with ``--physical m``,
(c) the frequencies of 1-4 *physically* graspable legs over ``m`` states: a leg counts when its
noise-free candidate grasp, with the yaw clipped into the wrist range, lifts the chair in the
simulator (4 full grasps per state).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .dataset import sample_states
from .expert import Expert, candidate_grasps, mode_count_probabilities, num_modes
from .scene import YAW_LIMIT_DEG
from .simulate import evaluate_grasps


def _freq(counts: np.ndarray) -> dict[int, float]:
    return {k: round(float(np.mean(counts == k)), 4) for k in range(5)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500, help="expert grasps to simulate")
    ap.add_argument("--physical", type=int, default=0, help="states for the physical count")
    ap.add_argument("--states", type=int, default=20000, help="states for the mode counts")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    states = sample_states(args.n, rng)
    actions = Expert().sample(states, rng=rng)
    t = time.perf_counter()
    res = evaluate_grasps(states, actions)
    wall = time.perf_counter() - t
    print(f"expert: success {res.success_rate:.4f} over {len(res)} grasps, "
          f"{1e3 * res.cpu_s / len(res):.1f} ms CPU ({1e3 * wall / len(res):.1f} ms wall) per grasp; "
          f"{res.reason_counts()}")
    bad = evaluate_grasps(states, np.column_stack([rng.uniform(-8, 8, (args.n, 2)),
                                                   rng.uniform(1, 12, args.n),
                                                   rng.uniform(-YAW_LIMIT_DEG, YAW_LIMIT_DEG,
                                                               args.n)]))
    print(f"random actions: success {bad.success_rate:.4f}, "
          f"{1e3 * bad.cpu_s / len(bad):.1f} ms CPU per grasp; {bad.reason_counts()}")

    exact = {k: round(v, 4) for k, v in mode_count_probabilities().items()}
    big = sample_states(args.states, np.random.default_rng(args.seed + 1))
    print(f"expert modes: exact {exact}; over {args.states} states {_freq(num_modes(big))}")

    if args.physical > 0:
        ps = sample_states(args.physical, np.random.default_rng(args.seed + 2))
        grasps = np.concatenate([candidate_grasps(s)[0] for s in ps])
        grasps[:, 3] = np.clip(grasps[:, 3], -YAW_LIMIT_DEG, YAW_LIMIT_DEG)
        r = evaluate_grasps(np.repeat(ps, 4, axis=0), grasps)
        counts = r.success.reshape(-1, 4).sum(1)
        agree = np.mean(counts == num_modes(ps))
        print(f"physically graspable legs over {len(ps)} states: {_freq(counts)}; "
              f"equal to the expert's mode count in {agree:.3f} of the states")


if __name__ == "__main__":
    main()
