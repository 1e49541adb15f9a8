"""Ball shooting with models at the library's defaults: the ``defaults`` preset's models
(constructor defaults, ``cg.fit(schedule="default")``), 100 demonstrations and 200 sampled
executions per seed, printing each model's success rate and training seconds.

``python experiments/ball_shooting_defaults.py [--models CGP-Flow NGGP OMGP GP] [--seeds 0 1 2]
[--fit KEY=VALUE ...]`` (``--fit validation=False`` adds a ``cg.fit`` option to every model).
"""

import argparse
import ast
from dataclasses import replace

import torch

from cgp_gpytorch_tasks.ball_shooting.dataset import make_dataset
from cgp_gpytorch_tasks.ball_shooting.reproduce import PRESETS, evaluate_policy
from cgp_gpytorch_tasks.evaluation import train_policy

parser = argparse.ArgumentParser()
parser.add_argument("--models", nargs="+", default=["CGP-Flow", "NGGP", "OMGP"])
parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
parser.add_argument("--fit", nargs="*", default=[], help="extra cg.fit options KEY=VALUE")
args = parser.parse_args()
extra = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.fit)}
torch.set_num_threads(1)
config = PRESETS["defaults"]
for seed in args.seeds:
    states, actions = make_dataset(config["demonstrations"], seed=seed)
    for spec in config["models"]:
        if spec.kind not in args.models:
            continue
        spec = replace(spec, fit_kwargs={**spec.fit_kwargs, **extra})
        model, history, seconds = train_policy(spec, states, actions, seed=seed, progress=False)
        result = evaluate_policy(model, config["executions"], seed)
        print(f"{spec.name:16s} seed {seed}  success {result['rate']:6.1%}  train {seconds:6.1f} s  "
              f"{history.stop_reason} after {len(history.round_seconds)} periods", flush=True)
