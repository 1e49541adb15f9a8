"""The state gate of a trained gated grasping policy, against its responsibilities.

    python -m experiments.grasping.gate_diagnostics RUN_FOLDER [--iterations 0 30 100 300 1000]

For every ``checkpoints/<model>_seed<k>.pt`` of a grasping run made with ``--mixing state``
(``cgp-flows reproduce grasping ... --out RUN_FOLDER``) it prints

* by the expert's number of modes at the demonstration states, the mean of the gate's weights
  sorted per state next to the mean of the sorted responsibilities: where the demonstrations
  use a mode nowhere, its weight should be near 0 (a policy samples it with that probability);
* the assignments' mean log-prior F
  (:meth:`~cgp_gpytorch.variational.OMGPVariationalStrategy.assignment_log_prior`) on a held-out
  fifth of the demonstrations after fitting the gate to the other four fifths with each number
  of L-BFGS iterations (``fit_gate(rows=...)``): how far the gate's final fit generalises
  (docs/results/grasping.md). The trained gate (0 iterations) saw the held-out rows during
  training, so it is no held-out baseline; compare the fits with each other.
"""

from __future__ import annotations

import argparse
import copy
import glob
import os
import re

import numpy as np
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.grasping.dataset import load_dataset
from cgp_gpytorch_tasks.grasping.expert import num_modes

__all__ = ["run_checkpoints", "weights_by_num_modes", "held_out_split", "held_out_fit", "main"]

HELD_OUT_FRACTION = 0.2


def held_out_split(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded split of ``n`` demonstration rows: ``(held_out, fitted)`` index tensors, the
    first :data:`HELD_OUT_FRACTION` of a random permutation held out."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    held = int(round(HELD_OUT_FRACTION * n))
    return order[:held], order[held:]


def run_checkpoints(parser: argparse.ArgumentParser, run: str,
                    prefix: str = "") -> list[tuple[int, str]]:
    """``(seed, path)`` of every ``checkpoints/<prefix>*_seed<k>.pt`` of grasping run ``run``,
    sorted by path; a run without any is the command line's error (``parser.error``)."""
    folder = os.path.join(run, "checkpoints")
    paths = sorted(glob.glob(os.path.join(folder, f"{prefix}*_seed*.pt")))
    if not paths:
        parser.error(f"no {prefix}{' ' if prefix else ''}checkpoints under {folder!r}")
    return [(int(re.search(r"_seed(\d+)\.pt$", p).group(1)), p) for p in paths]


def weights_by_num_modes(model, states) -> dict[int, dict[str, list[float]]]:
    """Mean sorted gate weights and responsibilities ``[M]`` at the training states, by the
    expert's number of modes there. :param states: the demonstrations' states ``[N, 2]``
    (degrees), in the model's training order."""
    with torch.no_grad():
        gate = model.base.mixing_matrix(model.train_inputs).sort(-1).values.cpu().numpy()
    resp = model.responsibilities.sort(-1).values.cpu().numpy()
    modes = num_modes(states)
    return {int(k): {"count": int((modes == k).sum()),
                     "gate": gate[modes == k].mean(0).tolist(),
                     "responsibilities": resp[modes == k].mean(0).tolist()}
            for k in np.unique(modes)}


def held_out_fit(model, iterations, *, seed: int = 0) -> list[dict[str, float]]:
    """F on the fitted rows and on the held-out ones after ``fit_gate`` with each number of
    iterations (each from the trained gate, which is left as it was)."""
    strategy = model.base.strategy
    test, train = held_out_split(model.num_data, seed)
    x = model.train_inputs
    trained = copy.deepcopy(strategy.gating.state_dict())
    out = []
    try:
        for k in iterations:
            strategy.gating.load_state_dict(trained)
            _, fitted = strategy.fit_gate(x, k, rows=train)
            with torch.no_grad():
                out.append({"iterations": int(k), "fitted_rows": fitted,
                            "held_out_rows": float(strategy.assignment_log_prior(x, test))})
    finally:
        strategy.gating.load_state_dict(trained)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.grasping.gate_diagnostics",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("run", help="the --out folder of a grasping run with --mixing state")
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 30, 100, 300, 1000],
                        help="L-BFGS iterations of the held-out fits")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for seed, path in run_checkpoints(parser, args.run):
        model = cg.load(path)
        if getattr(model.base.strategy, "gating", None) is None:
            print(f"{os.path.basename(path)}: constant mixing weights, no gate")
            continue
        states = load_dataset(os.path.join(args.run, f"demonstrations_seed{seed}.npz"))["states"]
        print(f"{os.path.basename(path)}")
        for k, row in weights_by_num_modes(model, states).items():
            print(f"  {k} mode(s), {row['count']:4d} states: gate {np.round(row['gate'], 3)}, "
                  f"responsibilities {np.round(row['responsibilities'], 3)}")
        for row in held_out_fit(model, args.iterations):
            print(f"  fit_gate({row['iterations']:4d}) on 4/5: F {row['fitted_rows']:.4f} there, "
                  f"{row['held_out_rows']:.4f} on the held-out 1/5")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
