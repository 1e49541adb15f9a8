"""Write ``notebooks/05_object_swiping.ipynb`` (``python -m cgp_gpytorch_tasks.object_swiping.make_notebook``).

The notebook is generated (nbformat) so that its cells stay reviewable here as code; it runs top to
bottom under ``CGP_SMOKE=1`` in well under a minute (tests/test_notebooks.py).
"""

from __future__ import annotations

import pathlib

from ..notebook_builder import build_notebook, notebook_main

DEFAULT_PATH = pathlib.Path(__file__).resolve().parents[2] / "notebooks" / "05_object_swiping.ipynb"

CELLS = [
    ("md", """\
# Object-swiping (paper, section 5.2)

A pusher at the centre of a round table (radius 20 cm) must swipe five discs (radius 3 cm, 15 cm
from the centre, every 72°) off the table in five steps. A state is the five objects' (x, y) in cm
— (0, 0) once an object is off the table — and an action is the pusher's target (aₓ, a_y) in
[−10, 10]² cm: it moves there and back. The expert picks one remaining object at random and moves
8 cm towards it (plus N(0, 0.2²) noise), so the policy has **as many modes as objects remain**: the
modality changes abruptly after every successful swipe. Simulated in MuJoCo
(`tasks/object_swiping`). `CGP_SMOKE=1` shrinks the schedules."""),
    ("code", """\
import os

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
import torch

import cgp_gpytorch as cg
import cgp_gpytorch_tasks.object_swiping as osw
from cgp_gpytorch_tasks.object_swiping.plots import plot_actions
from cgp_gpytorch_tasks.object_swiping.study import evaluate_policy, four_objects_state

torch.set_num_threads(1)
SMOKE = os.environ.get("CGP_SMOKE") == "1" or os.environ.get("CI") == "true\""""),
    ("md", "## The environment and the expert's modes"),
    ("code", """\
env = gym.make(osw.ENV_ID)
obs, info = env.reset(seed=0)
expert = osw.Expert(seed=0)
print("state (cm):", obs.round(2))
print("expert modes at the start (one per object):\\n", osw.expert_modes(obs).round(2))
obs, reward, terminated, truncated, info = env.step(expert(obs))
print("after one expert step: reward", reward, "remaining", info["remaining"])
four = four_objects_state()
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained")
plot_actions(None, expert.sample(np.tile(np.array(osw.INITIAL_POSITIONS_CM).reshape(-1), (100, 1))),
             ax=axes[0], title="100 expert actions, five objects", label="expert actions")
plot_actions(four, expert.sample(np.tile(four, (100, 1))), ax=axes[1],
             title="100 expert actions, four objects left", label="expert actions");"""),
    ("md", """\
## Demonstrations and a CGP-Flow policy

50 expert episodes give the paper's 250 (state, action) pairs. The condition extractor h is the
task-designed one: *which objects remain* (`RemainingObjectsCondition`, here as a 5-flag mask — the
same information as the paper's integer 1…31). The base is a sparse OMGP with M = 4 mixtures, the
cCNF a 3-layer × 8-unit SiLU network solved by dopri5."""),
    ("code", """\
n_episodes = 10 if SMOKE else 50
states, actions = osw.make_dataset(n_episodes, seed=0)
x = torch.as_tensor(states)
y = torch.as_tensor(actions)
tol = 1e-2 if SMOKE else 1e-3
schedule = {"rounds": 1, "m_steps": 5} if SMOKE else {"rounds": 4, "m_steps": 75, "lr": 1e-2}


def train(**options):
    # the notebook's CGP-Flow (M = 4, 3 x 8 SiLU, dopri5 at `tol`), fitted; `options` are
    # further CGPFlow keyword arguments; returns the model and its training history
    m = cg.CGPFlow(x, y, num_modes=4, condition=osw.RemainingObjectsCondition("mask"),
                   hidden_dims=(8, 8, 8), activation="silu", rtol=tol, atol=tol,
                   lengthscale=1.0, noise_std=0.1, num_inducing=20 if SMOKE else 50, seed=0,
                   **options)
    return m, cg.fit(m, progress=False, **schedule)


model, history = train()
print(f"{len(states)} pairs; trained in {history.total_seconds:.1f} s; training NFE forward "
      f"{sum(history.extras['nfe_forward'])}, backward {sum(history.extras['nfe_backward'])}")"""),
    ("md", "## Sampled actions at a state with four objects left (cf. the paper's Fig. 10)"),
    ("code", """\
torch.manual_seed(0)
with torch.no_grad():
    samples = model.predict(torch.as_tensor(four).reshape(1, -1)).sample(torch.Size([100]))[:, 0]
hits = osw.simulate_swipes(four, np.clip(samples.numpy(), -10, 10)).n_fallen > 0
print(f"{hits.mean():.0%} of the 100 sampled actions swipe an object off in one step")
plot_actions(four, samples.numpy(), title="CGP-Flow (M = 4): 100 sampled actions");"""),
    ("md", "## Rollout score: episodes in the environment with sampled actions"),
    ("code", """\
episodes = 5 if SMOKE else 50
scores = evaluate_policy(model, episodes, seed=1)
print(f"mean score {scores.mean():.2f} / 5 over {episodes} episodes (expert: 5 nearly always)")
env = osw.ObjectSwipingEnv(render_mode="rgb_array")
obs, _ = env.reset()
torch.manual_seed(2)
frames = []
for _ in range(osw.STEPS_PER_EPISODE):
    with torch.no_grad():
        a = model.predict(torch.as_tensor(obs, dtype=torch.float64).reshape(1, -1)).sample()[0]
    obs, r, done, _, info = env.step(a.numpy())
    frames.append(env.render())
fig, axes = plt.subplots(1, len(frames), figsize=(3 * len(frames), 3), layout="constrained")
for k, (ax, f) in enumerate(zip(axes, frames, strict=True)):
    ax.imshow(f)
    ax.set_axis_off()
    ax.set_title(f"step {k + 1}")
print("this episode's score:", info["score"])"""),
    ("md", """\
## The mixing weights: the paper's constant Π or state-dependent Π(x)

The paper's OMGP base has one mixing weight per mode, the same at every state. Here a state with
one object left has one mode in the data, and a base mode that owns no demonstration there
predicts from its GP prior: its draws miss. `mixing="state"` learns Π(x) with a small gate
(`gate_lr_ratio=10` trains it at the flow's rate), so such a mode's weight can vanish where it has
no data. The same model and schedule with both, and the objects swiped at each of the five steps
(the paper-preset grid measured this too: `docs/results/object_swiping.md`)."""),
    ("code", """\
gated, _ = train(mixing="state", gate_lr_ratio=10.0)
for name, policy in (("constant Π", model), ("state Π(x)", gated)):
    run = evaluate_policy(policy, episodes, seed=1, details=True)
    print(f"{name}: score {run['scores'].mean():.2f} / 5; objects swiped at steps 1-5:",
          run["step_rewards"].mean(axis=0).round(2))"""),
    ("md", """\
## The paper-preset grid, as committed

The whole study — CGP-Flow with M = 2…5 against NGGP, dopri5 tolerances 1e-2…1e-6, 3- and
5-layer flows, 10 trainings per cell, in parallel processes or on a Ray cluster — is
`cgp_gpytorch_tasks.object_swiping.study.reproduce("paper")` (``"quick"``: minutes on a laptop CPU); it writes
Figs. 8–10 and Table 2. Its record, one row per finished training, is committed under
`docs/results/runs/object_swiping_paper/cells.jsonl`, all 500 trainings. The summaries read it
without training anything: the cells with ten trainings, every CGP-Flow compared with NGGP at
the same depth and tolerance (with Welch's test of the scores), and Figs. 8–10 of those cells.
`docs/results/object_swiping.md` discusses them: where the paper's findings reproduce and where
they do not."""),
    ("code", """\
import pathlib
import tempfile

from IPython.display import Image, display

from cgp_gpytorch_tasks.object_swiping.study import plot_study, read_cells
from cgp_gpytorch_tasks.object_swiping.summary import (
    compare_with_nggp,
    format_comparisons,
    format_summary,
    summarise,
)

record = (pathlib.Path(osw.__file__).resolve().parents[2]
          / "docs/results/runs/object_swiping_paper/cells.jsonl")
_, rows = read_cells(record)  # the grid's settings, and one row per finished training
complete = {(s["model"], s["num_modes"], s["depth"], s["tol"])
            for s in summarise(rows) if s["trainings"] - s["failed"] >= 10}
rows = [r for r in rows if (r["model"], r["num_modes"], r["depth"], r["tol"]) in complete]
summary = summarise(rows)
print(f"{len(rows)} trainings in {len(complete)} complete cells\\n")
print(format_summary(summary))
print()
print(format_comparisons(compare_with_nggp(summary)))
figures = plot_study(summary, rows, tempfile.mkdtemp())
for name in ("fig8_score", "fig9_nfe", "fig10_actions"):
    display(Image(filename=figures[name]))"""),
    ("md", """\
## The solver's error at the loose tolerance

A flow trained through a loose adaptive solve is fitted to the discretised map the solver
computes, and maximum likelihood can raise its objective through the integration error.
`cg.diagnostics.solver_log_prob_gap` solves a trained flow's dynamics again at a tight
tolerance: the mean log-likelihood per pair under the model's own tolerance minus the accurate
one's; `cg.diagnostics.flow_displacement` is how far the flow carries the standardised actions
to their latents (NGGP's, with one Gaussian base, carries them farthest). On the notebook's
model, and then on the grid's 200 trainings at tol 1e-2 and 1e-3 (`python -m
cgp_gpytorch_tasks.object_swiping.solver_gap` computed them from the grid's checkpoints, which stay on the
machine that trained them; the table is committed):"""),
    ("code", """\
from cgp_gpytorch_tasks.object_swiping.solver_gap import format_solver_gaps, read_solver_gaps

gap = cg.diagnostics.solver_log_prob_gap(model, x, y, tol=1e-6)
print(f"this notebook's CGP-Flow (tol {tol:g}): {gap.own:.3f} nats per pair under its own solve, "
      f"{gap.accurate:.3f} under tol 1e-6 (gap {gap.gap:.3f}); displacement "
      f"{cg.diagnostics.flow_displacement(model, x, y):.2f}\\n")
print(format_solver_gaps(read_solver_gaps(record.parent / "solver_gap.csv")))"""),
]


def build():
    return build_notebook(CELLS)


def main(argv=None) -> None:
    notebook_main(CELLS, DEFAULT_PATH, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
