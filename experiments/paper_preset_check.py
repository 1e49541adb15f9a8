"""Train the first steps of every model of the ball-shooting paper preset and print the
objectives exactly (``float.hex``): run it on two checkouts and diff the outputs to check that
the paper preset trains the same arithmetic.

``PYTHONPATH=<checkout> python experiments/paper_preset_check.py [--m-steps K] [--steps K]``
"""

import argparse
from dataclasses import replace

import torch

from cgp_gpytorch_tasks.ball_shooting.dataset import make_dataset
from cgp_gpytorch_tasks.ball_shooting.reproduce import PRESETS
from cgp_gpytorch_tasks.evaluation import train_policy

parser = argparse.ArgumentParser()
parser.add_argument("--m-steps", type=int, default=20, help="M-steps of the first EM round")
parser.add_argument("--steps", type=int, default=20, help="steps of the MLE models")
args = parser.parse_args()
torch.set_num_threads(1)
states, actions = make_dataset(PRESETS["paper"]["demonstrations"], seed=0)
for spec in PRESETS["paper"]["models"]:
    short = ({"rounds": 1, "m_steps": args.m_steps} if spec.kind in ("OMGP", "CGP-Flow")
             else {"steps": args.steps})
    spec = replace(spec, fit_kwargs={**spec.fit_kwargs, **short})
    model, history, _ = train_policy(spec, states, actions, seed=0, progress=False)
    print(spec.name, "e_step", [v.hex() for v in history.e_step_bounds[0]] if history.e_step_bounds else [])
    print(spec.name, "objective", [v.hex() for v in history.objective])
    print(spec.name, "round_objective", [v.hex() for v in history.round_objective])
