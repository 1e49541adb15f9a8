"""Benchmark of ``cgp-flows tune``: one search run sequentially and on a local Ray cluster (same
search seed, so the same trials), and the chosen configuration against the library's defaults.

    python -m cgp_gpytorch_tasks.benchmarks.tune_bench [--trials 16] [--rounds 4] [--m-steps 25] [--out DIR]

Data: the object-swiping expert's demonstrations (``write_minari_dataset``, 50 episodes), 20 % of
the episodes held out. Space: :data:`SPACE` with ``rounds`` EM rounds of ``m_steps`` Adam steps
fixed. Prints the wall time of each runner and their ratio, the trials both runners finished
and the largest difference of their held-out scores, the best trial, and the held-out mean
log-likelihood of ``cg.CGPFlow`` with its default options trained with the search's budget
(``--full-defaults``: also with ``cg.fit``'s own schedule). One torch thread per trial.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch

import cgp_gpytorch as cg

from ..object_swiping.dataset import write_minari_dataset
from ..tuning import tune

SPACE = {
    "model": {"num_modes": [1, 2, 3, "auto"], "hidden_dims": [[16, 16], [32, 32], [32, 32, 32]],
              "num_inducing": [10, 20], "rtol": {"loguniform": [1e-4, 1e-2]},
              "mixing": ["constant", "state"]},
    "fit": {"lr": {"loguniform": [1e-3, 3e-2]}},
}


def _defaults_score(train, val, fit_options: dict) -> tuple[float, float]:
    start = time.perf_counter()
    torch.manual_seed(0)
    model = cg.CGPFlow(train.states, train.actions, seed=0)
    cg.fit(model, progress=False, seed=0, **fit_options)
    seconds = time.perf_counter() - start
    with torch.no_grad():
        return float(model.predict(val.states).log_prob(val.actions).mean()), seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--m-steps", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="folder of the two searches (default: temporary)")
    parser.add_argument("--full-defaults", action="store_true",
                        help="also train the defaults with cg.fit's own schedule (10 x 500 steps)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = args.out or tempfile.mkdtemp(prefix="tune_bench_")
    ds = write_minari_dataset(os.path.join(out, "data"), seed=0)
    demos = cg.data.from_minari(ds)
    space = {"model": SPACE["model"],
             "fit": {**SPACE["fit"], "rounds": args.rounds, "m_steps": args.m_steps}}
    reports = {}
    for runner, ray in (("sequential", None), ("ray", "local")):
        reports[runner] = tune(demos, space=space, trials=args.trials, out=os.path.join(out, runner),
                               ray=ray, seed=args.seed, progress=False)
        rows = reports[runner]["trials"]
        print(f"{runner:10s} wall {reports[runner]['wall_seconds']:8.1f} s  "
              f"finished {sum(r['status'] == 'finished' for r in rows)}/{args.trials}  "
              f"rounds trained {sum(r['rounds'] for r in rows)}", flush=True)
    seq, ray = reports["sequential"], reports["ray"]
    print(f"sequential / ray wall time: {seq['wall_seconds'] / ray['wall_seconds']:.2f}x")
    both = [(a, b) for a, b in zip(seq["trials"], ray["trials"], strict=True)
            if a["status"] == b["status"] == "finished"]
    diff = max((abs(a["val_log_prob"] - b["val_log_prob"]) for a, b in both), default=float("nan"))
    print(f"trials finished by both runners: {len(both)}; largest held-out score difference {diff:.3g}")
    for name, rep in reports.items():
        best = rep["best"]
        print(f"best ({name}): trial {best['trial']} held-out mean log-lik {best['val_log_prob']:.3f} "
              f"model {json.dumps(best['model_options'])} fit {json.dumps(best['fit_options'])}")
    train, val = demos.split(0.2, seed=args.seed)
    budget = {"rounds": args.rounds, "m_steps": args.m_steps}
    score, seconds = _defaults_score(train, val, budget)
    print(f"library defaults, search budget {budget}: held-out mean log-lik {score:.3f} ({seconds:.1f} s)")
    if args.full_defaults:
        score, seconds = _defaults_score(train, val, {})
        print(f"library defaults, cg.fit's schedule: held-out mean log-lik {score:.3f} ({seconds:.1f} s)")
    print(f"searches under {out}")


if __name__ == "__main__":
    main()
