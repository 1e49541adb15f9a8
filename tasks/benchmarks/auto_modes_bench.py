"""Does ``num_modes="auto"`` CGP-Flow match the hand-tuned M in held-out NLL?

    python -m cgp_gpytorch_tasks.benchmarks.auto_modes_bench [--seeds 2] [--rounds 4] [--m-steps 100]

Synthetic sets with 1, 2 and 4 branches (N = 150 train, 500 test). For each: the M chosen by the
Dirichlet-process OMGP, and the held-out NLL per point of CGP-Flow with that M and with the true M
(the hand-tuned choice), same seeds and schedule (cCNF 3 × 32, tol 1e-4). Medians over seeds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import cgp_gpytorch as cg


def branches(n: int, k: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1
    b = torch.randint(0, k, (n,), generator=gen).to(torch.float64)
    y = (b - (k - 1) / 2).unsqueeze(-1) * 1.5 + torch.sin(2 * x) + 0.1 * torch.randn(
        n, 1, generator=gen, dtype=torch.float64)
    return x, y


def datasets(seed: int):
    yield "1 branch", 1, branches(150, 1, seed), branches(500, 1, 1000 + seed)
    x, y, _ = cg.datasets.crossing_lines(150, seed=seed)
    xt, yt, _ = cg.datasets.crossing_lines(500, seed=1000 + seed)
    yield "2 crossing lines", 2, (x, y), (xt, yt)
    yield "4 branches", 4, branches(150, 4, seed), branches(500, 4, 1000 + seed)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--m-steps", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    flow = {"hidden_dims": (32, 32, 32), "rtol": 1e-4, "atol": 1e-4}
    rows: dict[str, list] = {}
    for seed in range(args.seeds):
        for name, true_m, (x, y), (xt, yt) in datasets(seed):
            start = time.perf_counter()
            auto = cg.CGPFlow(x, y, num_modes="auto", seed=seed, **flow)
            choose_s = time.perf_counter() - start
            hand = cg.CGPFlow(x, y, num_modes=true_m, seed=seed, **flow)
            nll = []
            for model in (auto, hand):
                cg.fit(model, rounds=args.rounds, m_steps=args.m_steps, lr=5e-3, progress=False)
                with torch.no_grad():
                    nll.append(-float(model.predict(xt).log_prob(yt).mean()))
            rows.setdefault(name, []).append((auto.num_modes_chosen, true_m, nll[0], nll[1], choose_s))
            print(f"seed {seed} {name:16s} auto M={auto.num_modes_chosen} (true {true_m}, "
                  f"{choose_s:.1f} s to choose)  NLL auto {nll[0]:.3f}  hand-tuned {nll[1]:.3f}", flush=True)
    print(f"\n{'data':16s} {'auto M':>7s} {'true M':>7s} {'NLL auto':>9s} {'NLL hand':>9s}  (median over seeds)")
    for name, r in rows.items():
        print(f"{name:16s} {str([v[0] for v in r]):>7s} {r[0][1]:7d} "
              f"{statistics.median(v[2] for v in r):9.3f} {statistics.median(v[3] for v in r):9.3f}")


if __name__ == "__main__":
    main()
