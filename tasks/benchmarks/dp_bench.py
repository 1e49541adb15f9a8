"""Benchmark of the Dirichlet-process OMGP's two training objectives: Pyro's SVI
(``inference="svi"``, TraceEnum_ELBO, the default) against Adam on the closed-form bound
(``inference="closed_form"``), same data, start, schedule and seeds, in one run.

    python -m cgp_gpytorch_tasks.benchmarks.dp_bench [--repeats 3] [--sizes 200 2000] [--steps 300 1000]

For each N and step budget it prints, as medians over ``repeats`` fit seeds: the construction
time (symmetry-breaking initialisation, shared by both), the time of one training step, the
wall time of ``cg.fit``, the final bound (the closed-form estimate of the ELBO, 64 particles ×
20 repeats, total over the N points, standardised units) and the effective number of modes, and
the ratios SVI / closed form. Shape: four parallel branches, Dx = 1, D = 1, T = 10, P = 20,
each objective with its default particles, float64, one torch thread.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import cgp_gpytorch as cg
from cgp_gpytorch.dp import DirichletProcessOMGP
from cgp_gpytorch.dp.training import seeded

INFERENCES = ("svi", "closed_form")


def make_data(n: int, branches: int = 4, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1
    branch = torch.randint(0, branches, (n,), generator=gen)
    offset = (branch.to(torch.float64) - (branches - 1) / 2) * 2.0
    y = offset.unsqueeze(-1) + torch.sin(2 * x) + 0.1 * torch.randn(n, 1, generator=gen, dtype=torch.float64)
    return x, y


def final_bound(model) -> float:
    with torch.no_grad(), seeded(12345):
        particles, model.num_particles = model.num_particles, 64
        value = float(torch.stack([model.objective() for _ in range(20)]).mean())
        model.num_particles = particles
    return value


def run(x, y, inference: str, steps: int, seed: int) -> dict:
    t0 = time.perf_counter()
    model = DirichletProcessOMGP(x, y, truncation=10, inference=inference)
    built = time.perf_counter() - t0
    start = final_bound(model)
    history = cg.fit(model, steps=steps, progress=False, seed=seed)
    return {"construction": built, "fit": history.total_seconds,
            "step": history.total_seconds / max(steps, 1), "start": start,
            "bound": final_bound(model), "modes": model.num_modes}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    parser.add_argument("--steps", type=int, nargs="+",
                        default=[DirichletProcessOMGP.fit_defaults["steps"], 1000])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"T=10 P=20 D=1 Dx=1, four branches, fit seeds 0..{args.repeats - 1}, medians; "
          "float64, 1 thread")
    for n in args.sizes:
        x, y = make_data(n)
        for steps in args.steps:
            med = {}
            for inference in INFERENCES:
                runs = [run(x, y, inference, steps, seed) for seed in range(args.repeats)]
                med[inference] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
                m = med[inference]
                print(f"N={n} steps={steps} {inference:>11}: construction {m['construction']:.2f} s, "
                      f"step {1e3 * m['step']:.1f} ms, fit {m['fit']:.1f} s, bound {m['start']:.1f} -> "
                      f"{m['bound']:.1f} (runs: {[round(r['bound'], 1) for r in runs]}), "
                      f"modes {[r['modes'] for r in runs]}", flush=True)
            s, c = med["svi"], med["closed_form"]
            print(f"N={n} steps={steps} svi / closed_form: SVI step median {1e3 * s['step']:.1f} ms "
                  f"against {1e3 * c['step']:.1f} ms, fit time x{s['fit'] / c['fit']:.2f}, "
                  f"final bound difference {s['bound'] - c['bound']:+.1f} nats "
                  f"({(s['bound'] - c['bound']) / n:+.3f} per point)", flush=True)


if __name__ == "__main__":
    main()
