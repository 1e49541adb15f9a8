"""Benchmark of CGP-Flow at the paper's ball-shooting shape.

    python -m cgp_gpytorch_tasks.benchmarks.cgp_flow_bench [--repeats 1] [--scale 1.0] [--rnode 0 0.1]

N = 100 expert demonstrations (1-D state and action), M = 2, cCNF 3 × 256 SiLU, dopri5 at 1e-5,
10 EM rounds × 500 M-steps. Reports the training time with and without RNODE (λ = 0.1), the mean
forward/backward NFE per M-step, the held-out NLL under dopri5, and the time to sample one action
at one state (median of 50). ``--scale 0.1`` runs a tenth of the schedule for a quick look.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.ball_shooting.dataset import make_dataset
from cgp_gpytorch_tasks.evaluation import action_latency


def run(rnode, scale, seed):
    x, y = make_dataset(100, seed=seed)
    xt, yt = make_dataset(500, seed=1000 + seed)
    x, y, xt, yt = (torch.as_tensor(a, dtype=torch.float64) for a in (x, y, xt, yt))
    model = cg.CGPFlow(x, y, num_modes=2, rnode=rnode, seed=seed)
    start, cpu_start = time.perf_counter(), time.process_time()
    history = cg.fit(model, m_steps=max(1, round(500 * scale)), progress=False)
    seconds = time.perf_counter() - start
    cpu_seconds = time.process_time() - cpu_start  # robust to time-slicing on a shared machine
    steps = len(history.objective)
    nfe_f = sum(history.extras["nfe_forward"]) / steps
    nfe_b = sum(history.extras["nfe_backward"]) / steps
    with torch.no_grad():
        nll = -float(model.predict(xt).log_prob(yt).mean())
    return seconds, nfe_f, nfe_b, nll, action_latency(model, [[2.0]], repeats=50), cpu_seconds


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--rnode", type=float, nargs="+", default=[0.0, 0.1],
                        help="RNODE weights to run (0: none)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for lam in args.rnode:
        rnode = lam if lam > 0 else None
        rows = [run(rnode, args.scale, seed)
                for seed in range(args.repeats)]
        med = [statistics.median(r[i] for r in rows) for i in range(6)]
        print(f"RNODE={rnode}: train {med[0]:.1f} s wall ({med[5]:.1f} s CPU), NFE/step fwd {med[1]:.1f} bwd {med[2]:.1f}, "
              f"test NLL {med[3]:.3f}, one action {1e3 * med[4]:.2f} ms  "
              f"(median of {args.repeats}; runs: {[round(r[0], 1) for r in rows]})", flush=True)


if __name__ == "__main__":
    main()
