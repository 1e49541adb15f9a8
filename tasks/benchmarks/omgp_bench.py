"""Benchmark of the sparse OMGP: fit time at the paper's schedule and prediction time.

    python -m cgp_gpytorch_tasks.benchmarks.omgp_bench [--repeats 3] [--quick] [--compare-skipping] [--predict-only]

Prints medians over repeats (the machines are shared and noisy). Shape: N = 2000, M = 3, P = 50,
D = 4, Dx = 1, float64, one torch thread. Each fit is followed by its full collapsed bound per
point and its held-out log density (1000 fresh points), so that full-batch and mini-batch
M-steps are compared on what they reach as well as on time.

A full-batch step's time goes to two ``[M, P, N] x [M, N, P + D]`` float64 products (one
forward and one backward), a handful of elementwise passes over the 2.4 MB kernel block, the
``[P, P]`` algebra and the optimiser (measured: ``docs/results/benchmarks.md``). Points a
component does not own (zero responsibility) are skipped in those passes
(``cg.settings.skip_unowned_points``); ``--compare-skipping`` also times full-batch fits without
that, alternating in one run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.evaluation.timing import median_and_runs as median_time


def make_data(n=2000, d=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 4 - 2
    branch = torch.randint(0, 3, (n,), generator=gen)
    slopes = torch.linspace(0.5, 1.5, d, dtype=torch.float64)
    offsets = torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)[branch]
    y = (offsets.unsqueeze(-1) + torch.sin(x * slopes) * (branch.unsqueeze(-1) - 1)
         + 0.05 * torch.randn(n, d, generator=gen, dtype=torch.float64))
    return x, y


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="1 EM round instead of 10")
    parser.add_argument("--compare-skipping", action="store_true",
                        help="also time full-batch fits that do not skip zero-weight points")
    parser.add_argument("--predict-only", action="store_true",
                        help="only the time to sample one action at one state")
    args = parser.parse_args()
    torch.set_num_threads(1)
    x, y = make_data()
    if args.predict_only:
        return print_prediction_time(x, y)
    rounds = 1 if args.quick else 10
    print(f"N={x.shape[0]} M=3 P=50 D={y.shape[1]}, {rounds} rounds x 500 M-steps, repeats={args.repeats}")

    model = cg.SparseOMGP(x, y, num_modes=3, num_inducing=50)
    sweep, _ = median_time(lambda: model.base.strategy.e_step(
        model.train_inputs, model.train_targets, model.likelihood.noise, max_iters=1, tol=0.0), 20)
    print(f"E-step sweep (q(f)+q(Z)+bound): {1e3 * sweep / 2:.1f} ms")

    def step_time(batch_size):
        m = cg.SparseOMGP(x, y, num_modes=3, num_inducing=50)
        opt = torch.optim.Adam(m.parameter_groups(2e-3), fused=True)  # as cg.fit uses
        gen = torch.Generator().manual_seed(0)

        def one():
            opt.zero_grad()
            batch = None if batch_size is None else torch.randperm(m.num_data, generator=gen)[:batch_size]
            (-m.objective(batch=batch) / m.num_data).backward()
            opt.step()
        one()
        t, _ = median_time(lambda: [one() for _ in range(20)], 5)
        return t / 20

    for bs in (None, 256):
        print(f"M-step Adam step, batch={bs or 'full'}: {1e3 * step_time(bs):.1f} ms")

    x_test, y_test = make_data(n=1000, seed=1)
    variants = [(None, True), (256, True)] + ([(None, False)] if args.compare_skipping else [])
    times = {v: [] for v in variants}
    fitted = {}
    for _ in range(args.repeats):  # variants alternate, so that load drifts hit them alike
        for bs, skipping in variants:
            m = cg.SparseOMGP(x, y, num_modes=3, num_inducing=50)
            t0 = time.perf_counter()
            with cg.settings.skip_unowned_points(skipping):
                cg.fit(m, rounds=rounds, batch_size=bs, progress=False)
            times[(bs, skipping)].append(time.perf_counter() - t0)
            fitted[(bs, skipping)] = m
    for bs, skipping in variants:
        m, all_t = fitted[(bs, skipping)], times[(bs, skipping)]
        # the same quality either way? the full collapsed bound and held-out log density
        with torch.no_grad():
            bound = float(m.objective()) / x.shape[0]
            test_ll = float(m.predict(x_test).log_prob(y_test).mean())
        label = f"batch={bs or 'full'}" + ("" if skipping else ", all points")
        print(f"fit ({rounds} rounds), {label}: median {statistics.median(all_t):.1f} s  "
              f"(runs: {[round(t, 1) for t in all_t]}); bound/N {bound:.4f}, "
              f"held-out log p(a|s) {test_ll:.4f}")

    print_prediction_time(x, y)


def print_prediction_time(x, y) -> None:
    """Median time of ``predict(one state).sample()`` (an untrained model: the same operations)."""
    model = cg.SparseOMGP(x, y, num_modes=3, num_inducing=50)
    model.eval()
    state = torch.tensor([[0.3]], dtype=torch.float64)
    model.predict(state).sample()
    med, _ = median_time(lambda: model.predict(state).sample(), 200)
    print(f"predict(one state).sample(): median {1e3 * med:.2f} ms")


if __name__ == "__main__":
    main()
