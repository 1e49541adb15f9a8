"""Time the exact GP marginal likelihood's value and gradient at NGGP's grasping shape.

``python -m tasks.benchmarks.exact_gp_bench [--n 2000] [--outputs 4] [--repeats 5] [--nggp-steps 0]``

Three ways to one number and its gradients (D independent scaled-RBF GPs on N points, float64,
one thread), medians of ``--repeats`` alternating runs:

* ``fused``: the default — :func:`cgp_gpytorch.mlls.rbf_log_marginal` (kernel and gradients fused);
* ``gpytorch kernel``: ``cg.settings.fused_exact_gp(False)`` — GPyTorch's kernel under autograd,
  the closed-form Cholesky gradients of :class:`cgp_gpytorch.mlls.exact.GaussianLogLikelihood`;
* ``autograd``: GPyTorch's kernel and autograd through the Cholesky factor and the triangular
  solve (the library's code before the closed form), written out here as the baseline.

``--nggp-steps K`` also times K Adam steps of NGGP at the grasping paper preset (2 × 180 cCNF,
tol 1e-5, N = 2000 demonstrations) with the fused and the GPyTorch-kernel paths.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

import cgp_gpytorch as cg
from cgp_gpytorch.models._exact_core import ExactGPCore


def _autograd_log_marginal(core: ExactGPCore, x, targets, noise) -> torch.Tensor:
    d, n = targets.shape[-1], targets.shape[0]
    k = core.covar_module(x.expand(d, *x.shape)).to_dense()
    eye = torch.eye(n, dtype=x.dtype)
    chol = torch.linalg.cholesky(k + (noise.reshape(-1, 1, 1) + core._jitter(x.dtype)) * eye)
    alpha = torch.linalg.solve_triangular(chol, targets.mT.unsqueeze(-1), upper=False)
    log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return (-0.5 * alpha.square().sum((-2, -1)) - log_det - 0.5 * n * math.log(2 * math.pi)).sum()


def _time(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_marginal(n: int, outputs: int, repeats: int) -> dict[str, float]:
    gen = torch.Generator().manual_seed(0)
    core = ExactGPCore(2, outputs, lengthscale=0.2, outputscale=1.0, dtype=torch.float64)
    x = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    y = torch.randn(n, outputs, generator=gen, dtype=torch.float64, requires_grad=True)
    noise = torch.full((1,), 0.01, dtype=torch.float64, requires_grad=True)

    def run(kind):
        core.zero_grad()
        if kind == "autograd":
            value = _autograd_log_marginal(core, x, y, noise)
        else:
            with cg.settings.fused_exact_gp(kind == "fused"):
                value = core.log_marginal(x, y, noise)
        value.backward()

    kinds = ("fused", "gpytorch kernel", "autograd")
    times = {k: [] for k in kinds}
    for _ in range(repeats):
        for kind in kinds:
            times[kind].append(_time(lambda kind=kind: run(kind)))
    return {k: statistics.median(v) for k, v in times.items()}


def bench_nggp(steps: int) -> dict[str, float]:
    from tasks.grasping.dataset import make_dataset
    from tasks.grasping.policy import TaskScaling
    from tasks.grasping.reproduce import PRESETS

    spec = next(s for s in PRESETS["paper"]["models"] if s.kind == "NGGP")
    data = make_dataset(PRESETS["paper"]["demonstrations"], seed=0)
    scale = TaskScaling.fit(data["states"], data["actions"])
    x = torch.tensor(scale.states(data["states"]), dtype=torch.float64)
    y = torch.tensor(scale.actions(data["actions"]), dtype=torch.float64)
    out = {}
    for fused in (True, False):
        model = cg.NGGP(x, y, seed=0, standardize=False, **spec.model_kwargs)
        optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)

        def step(model=model, optimizer=optimizer):
            optimizer.zero_grad()
            (-model.objective() / model.num_data).backward()
            optimizer.step()

        with cg.settings.fused_exact_gp(fused):
            step()  # warm-up
            out["fused" if fused else "gpytorch kernel"] = statistics.median(
                _time(step) for _ in range(steps))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--outputs", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--nggp-steps", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    medians = bench_marginal(args.n, args.outputs, args.repeats)
    print(f"exact GP value + gradient, N = {args.n}, D = {args.outputs} (median of {args.repeats}):")
    for kind, seconds in medians.items():
        print(f"  {kind:16s} {seconds:7.3f} s   ({seconds / medians['fused']:.2f}× fused)")
    if args.nggp_steps:
        steps = bench_nggp(args.nggp_steps)
        print(f"NGGP Adam step, grasping paper preset (median of {args.nggp_steps}):")
        for kind, seconds in steps.items():
            print(f"  {kind:16s} {seconds:7.3f} s   ({seconds / steps['fused']:.2f}× fused)")


if __name__ == "__main__":
    main()
