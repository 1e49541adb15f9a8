"""Object swiping: per-step sampling against the sticky policy (one mode per episode).

The expert's demonstrations are written as a local Minari dataset and read back with
``cg.data.from_minari``; CGP-Flow (M = 3, the quick preset's 3 x 8 SiLU flow and schedule,
dopri5 at tol 1e-3, the task's remaining-objects condition) is trained with constant mixing
weights (the paper's) and with a state gate, for seeds 0, 1, 2. Each trained model is rolled out
as a ``cg.Policy`` for ``--episodes`` episodes with each action selection (``sample``,
``sample`` sticky, ``mode``, ``mode`` sticky); the score of an episode is the number of objects
swiped (0-5).

    python experiments/own_demonstrations/swiping_sticky.py --out docs/results/runs/own_demonstrations

writes ``swiping_sticky.json`` (every training's scores) and prints the table of
docs/results/own_demonstrations.md.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
import torch
from scipy import stats

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.cloning import rollouts
from cgp_gpytorch_tasks.evaluation import mean_and_spread, wilson_interval
from cgp_gpytorch_tasks.object_swiping import ObjectSwipingEnv
from cgp_gpytorch_tasks.object_swiping.condition import RemainingObjectsCondition
from cgp_gpytorch_tasks.object_swiping.dataset import MINARI_ID, write_minari_dataset

SELECTIONS = (("sample", False), ("sample", True), ("mode", False), ("mode", True))


def train(states, actions, mixing: str, seed: int):
    kwargs = dict(num_modes=3, hidden_dims=(8, 8, 8), activation="silu", rtol=1e-3, atol=1e-3,
                  lengthscale=1.0, noise_std=0.1, condition=RemainingObjectsCondition("mask"),
                  mixing=mixing, seed=seed)
    if mixing == "state":
        kwargs["gate_fit_iterations"] = 50
    model = cg.CGPFlow(states, actions, **kwargs)
    history = cg.fit(model, rounds=4, m_steps=75, lr=1e-2, lr_decay=0.9, progress=False, seed=seed)
    return model, history


def interval(values):
    s = mean_and_spread(values)
    half = float(stats.t.ppf(0.975, s.n - 1)) * s.sem if s.n > 1 else float("nan")
    return s.mean, s.mean - half, s.mean + half


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/own_demonstrations")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--mixings", nargs="+", default=["constant", "state"])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    with tempfile.TemporaryDirectory() as root:
        write_minari_dataset(root, 50, seed=0)
        demos = cg.data.from_minari(os.path.join(root, MINARI_ID))
    rows = []
    for mixing in args.mixings:
        for seed in args.seeds:
            start = time.process_time()
            model, _ = train(demos.states, demos.actions, mixing, seed)
            cpu = time.process_time() - start
            for selection, sticky in SELECTIONS:
                policy = model.as_policy(selection=selection, sticky=sticky, seed=seed)
                try:
                    res = rollouts(policy, ObjectSwipingEnv, args.episodes, seed=1000 + seed)
                    scores, error = res["returns"].tolist(), None
                except cg.CGPError as err:
                    scores, error = [], f"{type(err).__name__}: {err}"
                rows.append({"mixing": mixing, "seed": seed, "selection": selection,
                             "sticky": sticky, "scores": scores, "error": error,
                             "train_cpu_seconds": cpu})
                print(mixing, seed, selection, sticky,
                      error or f"{np.mean(scores):.3f}", flush=True)
    with open(os.path.join(args.out, "swiping_sticky.json"), "w") as f:
        json.dump({"episodes": args.episodes, "seeds": args.seeds, "pairs": len(demos),
                   "rows": rows}, f, indent=1)
    print("\n| mixing | selection | score: mean over trainings (95% t-interval) | trainings' scores "
          "| cleared tables (all episodes, 95% Wilson) |\n|---|---|---|---|---|")
    for mixing in args.mixings:
        for selection, sticky in SELECTIONS:
            mine = [r for r in rows if r["mixing"] == mixing and r["selection"] == selection
                    and r["sticky"] == sticky and r["scores"]]
            if not mine:
                continue
            per = [float(np.mean(r["scores"])) for r in mine]
            m, lo, hi = interval(per)
            allsc = np.concatenate([r["scores"] for r in mine])
            k = int((allsc == 5).sum())
            wlo, whi = wilson_interval(k, len(allsc))
            name = selection + (", sticky" if sticky else "")
            print(f"| {mixing} | {name} | {m:.2f} ({lo:.2f} .. {hi:.2f}) | "
                  f"{', '.join(f'{p:.2f}' for p in per)} | {k}/{len(allsc)} ({wlo:.2f} .. {whi:.2f}) |")


if __name__ == "__main__":
    main()
