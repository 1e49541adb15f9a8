"""How much of each grid training's likelihood is its solver's error, and how far its flow moves
the demonstrations, against its score.

``python -m cgp_gpytorch_tasks.object_swiping.solver_gap --out DIR [--tolerances 1e-2 1e-3]`` reads a swiping
grid's ``cells.jsonl``, ``demonstrations.npz`` and the trainings' checkpoints under ``DIR`` (the
checkpoints stay on the machine that ran the grid; they are not committed), and for every
finished training at those tolerances computes the mean log-likelihood per demonstration pair
under the training's own tolerance and under an accurate solve
(:func:`cgp_gpytorch.diagnostics.solver_log_prob_gap`), and the mean squared distance the
accurate solve carries the standardised actions to their latents
(:func:`cgp_gpytorch.diagnostics.flow_displacement`). It prints one line per configuration (the
mean and largest gap over its trainings, how many exceed 1 nat, the mean displacement, the mean
score) and writes ``solver_gap.csv`` (one row per training) into ``DIR``.
"""

from __future__ import annotations

import argparse
import csv
import os

import numpy as np
import torch
from tqdm.auto import tqdm

import cgp_gpytorch as cg

from .dataset import load_dataset
from .study import checkpoint_name, read_cells

__all__ = ["grid_solver_gaps", "format_solver_gaps", "write_solver_gaps", "read_solver_gaps", "main"]

FIELDS = ("model", "num_modes", "depth", "tol", "training", "seed", "score", "own", "accurate", "gap",
          "displacement")


def grid_solver_gaps(out: str, tolerances, *, tol: float = 1e-6, progress: bool = True) -> list[dict]:
    """One dict per finished training of the grid in ``out`` at ``tolerances`` (its identity, its
    score, ``own``, ``accurate``, ``gap`` in nats per pair (see
    :class:`cgp_gpytorch.diagnostics.SolverGap`) and ``displacement`` in standardised units).

    :raises FileNotFoundError: ``out`` lacks ``cells.jsonl``, ``demonstrations.npz`` or a
        training's checkpoint (naming it).
    """
    data = load_dataset(os.path.join(out, "demonstrations.npz"))
    x = torch.as_tensor(data["states"], dtype=torch.float64)
    y = torch.as_tensor(data["actions"], dtype=torch.float64)
    wanted = {float(t) for t in tolerances}
    _, rows = read_cells(os.path.join(out, "cells.jsonl"))
    rows = [r for r in rows if r["error"] is None and r["tol"] in wanted]
    results = []
    for r in tqdm(rows, desc="solver gaps", disable=not progress):
        path = os.path.join(out, "checkpoints", checkpoint_name(r))
        if not os.path.exists(path):
            raise FileNotFoundError(f"`out`: no checkpoint {path} for a finished training.")
        model = cg.load(path)
        gap = cg.diagnostics.solver_log_prob_gap(model, x, y, tol=tol)
        results.append({**{k: r[k] for k in FIELDS[:7]}, "own": gap.own, "accurate": gap.accurate,
                        "gap": gap.gap,
                        "displacement": cg.diagnostics.flow_displacement(model, x, y, tol=tol)})
    return results


def format_solver_gaps(results: list[dict]) -> str:
    """One line per configuration of :func:`grid_solver_gaps`'s (or :func:`read_solver_gaps`'s)
    rows: the number of trainings, the mean and largest gap, how many exceed 1 nat, the mean
    displacement, the mean score."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["depth"], -r["tol"], r["model"] != "NGGP", r["num_modes"] or 0), []).append(r)
    lines = [f"{'model':<10}{'M':>3}{'depth':>6}{'tol':>7}{'n':>4}{'mean gap':>10}{'max gap':>9}"
             f"{'> 1 nat':>8}{'displ.':>8}{'score':>7}"]
    for key in sorted(groups):
        rs = groups[key]
        gaps = np.array([r["gap"] for r in rs])
        r0 = rs[0]
        lines.append(f"{r0['model']:<10}{r0['num_modes'] or '-':>3}{r0['depth']:>6}{r0['tol']:>7.0e}"
                     f"{len(rs):>4}{gaps.mean():>10.2f}{gaps.max():>9.2f}{int((gaps > 1).sum()):>8}"
                     f"{np.mean([r['displacement'] for r in rs]):>8.2f}"
                     f"{np.mean([r['score'] for r in rs]):>7.2f}")
    return "\n".join(lines)


def write_solver_gaps(path: str, results: list[dict]) -> None:
    """Write :func:`grid_solver_gaps`'s rows to the CSV file ``path``."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(results)


def read_solver_gaps(path: str) -> list[dict]:
    """The rows of a ``solver_gap.csv`` written by :func:`write_solver_gaps`, typed again."""
    types = {"depth": int, "tol": float, "training": int, "seed": int, "score": float,
             "own": float, "accurate": float, "gap": float, "displacement": float}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [{**{k: types.get(k, str)(v) for k, v in r.items() if k != "num_modes"},
             "num_modes": int(r["num_modes"]) if r["num_modes"] else None} for r in rows]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the grid's folder (cells.jsonl, checkpoints/)")
    ap.add_argument("--tolerances", type=float, nargs="+", default=[1e-2, 1e-3])
    ap.add_argument("--tol", type=float, default=1e-6, help="the accurate solve's rtol = atol")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = grid_solver_gaps(args.out, args.tolerances, tol=args.tol)
    print(format_solver_gaps(results))
    path = os.path.join(args.out, "solver_gap.csv")
    write_solver_gaps(path, results)
    print(f"{len(results)} trainings; {path}")


if __name__ == "__main__":
    main()
