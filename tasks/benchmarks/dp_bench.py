"""Benchmark of the Dirichlet-process OMGP: construction (symmetry-breaking initialisation), one
SVI step, and the whole ``cg.fit`` at its defaults, for N = 100 and N = 2000.

    python -m tasks.benchmarks.dp_bench [--repeats 3] [--sizes 100 2000] [--steps 300]

Prints medians over repeats (the machines are shared and noisy). Shape: four parallel branches,
Dx = 1, D = 1, truncation T = 10, P = 20 inducing points, 4 particles, float64, one torch thread.
"""

from __future__ import annotations

import argparse

import torch

import cgp_gpytorch as cg
from cgp_gpytorch.dp import DirichletProcessOMGP
from tasks.evaluation.timing import median_and_runs as median_time


def make_data(n: int, branches: int = 4, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1
    branch = torch.randint(0, branches, (n,), generator=gen)
    offset = (branch.to(torch.float64) - (branches - 1) / 2) * 2.0
    y = offset.unsqueeze(-1) + torch.sin(2 * x) + 0.1 * torch.randn(n, 1, generator=gen, dtype=torch.float64)
    return x, y


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 2000])
    parser.add_argument("--steps", type=int, default=DirichletProcessOMGP.fit_defaults["steps"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"T=10 P=20 D=1 Dx=1, {args.steps} Adam steps, repeats={args.repeats}, float64, 1 thread")
    for n in args.sizes:
        x, y = make_data(n)
        init, _ = median_time(lambda x=x, y=y: DirichletProcessOMGP(x, y, truncation=10), args.repeats)

        model = DirichletProcessOMGP(x, y, truncation=10)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)

        def step(model=model, opt=opt):
            opt.zero_grad()
            (-model.objective() / model.num_data).backward()
            opt.step()

        step()
        per, _ = median_time(lambda step=step: [step() for _ in range(20)], args.repeats)

        modes = []

        def fit_once(x=x, y=y, modes=modes):
            torch.manual_seed(0)
            m = DirichletProcessOMGP(x, y, truncation=10)
            cg.fit(m, steps=args.steps, progress=False)
            modes.append(m.effective_modes().count)

        med, all_t = median_time(fit_once, args.repeats)
        print(f"N={n}: construction (sequential init + CAVI) median {init:.2f} s; "
              f"SVI step median {1e3 * per / 20:.1f} ms; "
              f"fit (construction + {args.steps} steps) median {med:.1f} s "
              f"(runs: {[round(t, 1) for t in all_t]}); effective modes {modes}")


if __name__ == "__main__":
    main()
