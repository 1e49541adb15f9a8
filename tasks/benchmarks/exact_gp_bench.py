"""Time the exact GPs' log marginal likelihood (value and gradients) of ``ExactGPPolicy`` / ``NGGP``.

``python -m cgp_gpytorch_tasks.benchmarks.exact_gp_bench [--n 200 1000 2000] [--outputs 1 2] [--repeats 5] [--nggp-steps 0]``

D independent GPs on N points (float64, one thread), on the model's
:class:`~cgp_gpytorch.models._exact_core.ExactGPCore` (a ``gpytorch.models.ExactGP``), medians of
``--repeats`` alternating runs of ``core.log_marginal(targets).backward()``:

* ``gpytorch``: ``cg.settings.fused_exact_gp(False)`` — GPyTorch's
  ``likelihood(prior).log_prob`` (the value of ``gpytorch.mlls.ExactMarginalLogLikelihood``),
  Cholesky forced, autograd through it; the plain path, with the default scaled RBF;
* ``fused rbf``: the default, the scaled RBF fused with the closed-form gradients
  (:func:`cgp_gpytorch.mlls.rbf_log_marginal`);
* ``matern gpytorch`` / ``matern closed``: a scaled Matérn-5/2 kernel, GPyTorch's path against the
  closed-form Gaussian gradients on GPyTorch's kernel matrix
  (:func:`cgp_gpytorch.mlls.exact_log_marginal`), what the default setting takes for any
  kernel other than the default.

The ratios are ``gpytorch`` time over the fast path's (> 1: the fast path is faster).
``--nggp-steps K`` also times K Adam steps of NGGP at the grasping paper preset (2 × 180 cCNF,
tol 1e-5, N = 2000 demonstrations) with the setting on and off.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gpytorch
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

import cgp_gpytorch as cg
from cgp_gpytorch.models._exact_core import ExactGPCore


def _time(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _core(n: int, outputs: int, kernel=None):
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    y = torch.randn(n, outputs, generator=gen, dtype=torch.float64)
    likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([outputs])).double()
    likelihood.noise = 0.01
    core = ExactGPCore(x, y.mT.contiguous(), likelihood, lengthscale=0.2, outputscale=1.0,
                       kernel=kernel)
    return core, y


def bench_marginal(n: int, outputs: int, repeats: int) -> dict[str, float]:
    matern = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=2, batch_shape=torch.Size([outputs])),
                         batch_shape=torch.Size([outputs]))
    cores = {"rbf": _core(n, outputs), "matern": _core(n, outputs, matern)}
    runs = {"gpytorch": ("rbf", False), "fused rbf": ("rbf", True),
            "matern gpytorch": ("matern", False), "matern closed": ("matern", True)}

    def run(kind):
        name, fused = runs[kind]
        core, y = cores[name]
        core.zero_grad()
        with cg.settings.fused_exact_gp(fused):
            core.log_marginal(y).backward()

    times = {k: [] for k in runs}
    for kind in runs:
        run(kind)  # warm-up
    for _ in range(repeats):
        for kind in runs:
            times[kind].append(_time(lambda kind=kind: run(kind)))
    return {k: statistics.median(v) for k, v in times.items()}


def bench_nggp(steps: int) -> dict[str, float]:
    from cgp_gpytorch_tasks.grasping.dataset import make_dataset
    from cgp_gpytorch_tasks.grasping.policy import TaskScaling
    from cgp_gpytorch_tasks.grasping.reproduce import PRESETS

    spec = next(s for s in PRESETS["paper"]["models"] if s.kind == "NGGP")
    data = make_dataset(PRESETS["paper"]["demonstrations"], seed=0)
    scale = TaskScaling.fit(data["states"], data["actions"])
    x = torch.tensor(scale.states(data["states"]), dtype=torch.float64)
    y = torch.tensor(scale.actions(data["actions"]), dtype=torch.float64)
    out = {}
    for fused in (False, True):
        model = cg.NGGP(x, y, seed=0, standardize=False, **spec.model_kwargs)
        optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)

        def step(model=model, optimizer=optimizer):
            optimizer.zero_grad()
            (-model.objective() / model.num_data).backward()
            optimizer.step()

        with cg.settings.fused_exact_gp(fused):
            step()  # warm-up
            out["fused rbf" if fused else "gpytorch"] = statistics.median(
                _time(step) for _ in range(steps))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[200, 1000, 2000])
    parser.add_argument("--outputs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--nggp-steps", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"exact GP value + gradient, float64, one thread (median of {args.repeats}):")
    for n in args.n:
        for outputs in args.outputs:
            m = bench_marginal(n, outputs, args.repeats)
            print(f"  N = {n:5d}, D = {outputs}:  gpytorch {m['gpytorch'] * 1e3:8.1f} ms  "
                  f"fused rbf {m['fused rbf'] * 1e3:8.1f} ms ({m['gpytorch'] / m['fused rbf']:.2f}×)  |  "
                  f"matern gpytorch {m['matern gpytorch'] * 1e3:8.1f} ms  matern closed "
                  f"{m['matern closed'] * 1e3:8.1f} ms ({m['matern gpytorch'] / m['matern closed']:.2f}×)",
                  flush=True)
    if args.nggp_steps:
        steps = bench_nggp(args.nggp_steps)
        print(f"NGGP Adam step, grasping paper preset (median of {args.nggp_steps}):")
        for kind, seconds in steps.items():
            print(f"  {kind:10s} {seconds:7.3f} s   ({steps['gpytorch'] / seconds:.2f}× gpytorch)")


if __name__ == "__main__":
    main()
