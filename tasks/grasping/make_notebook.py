"""Write ``notebooks/06_grasping.ipynb`` (``python -m cgp_gpytorch_tasks.grasping.make_notebook``).

The notebook is generated (nbformat) so that its cells stay reviewable here as code; it runs top to
bottom under ``CGP_SMOKE=1`` in well under a minute (tests/test_notebooks.py).
"""

from __future__ import annotations

import pathlib

from ..notebook_builder import build_notebook, notebook_main

DEFAULT_PATH = pathlib.Path(__file__).resolve().parents[2] / "notebooks" / "06_grasping.ipynb"

CELLS = [
    ("md", """\
# Object grasping (paper, section 6), simulated

A parallel gripper must grasp a chair-like object (seat radius 4 cm, four splayed legs, 12 cm
tall) by one of its legs and lift it, without touching a cylindrical obstacle that stands 14 cm
from the chair's centre. The state is `(chair_rot, obstacle_rot)` in degrees, the action the grasp
point `(x, y, z)` in cm and the wrist yaw in degrees. Each leg is one candidate grasp; the wrist
range (±67.5°) removes a pair of opposite legs at some chair rotations and the obstacle removes
the legs within 10 cm of it, so a state has **1, 2, 3 or 4 modes** and the number jumps with the
state. Simulated in MuJoCo (`tasks/grasping`). `CGP_SMOKE=1` shrinks the schedules."""),
    ("code", """\
import os

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
import torch

import cgp_gpytorch as cg
import cgp_gpytorch_tasks.grasping as gr
from cgp_gpytorch_tasks.grasping.plots import plot_grasps
from cgp_gpytorch_tasks.grasping.policy import train_grasp_policy
from cgp_gpytorch_tasks.grasping.reproduce import FIGURE_STATE, PRESETS, evaluate_policy, figure_grasps

torch.set_num_threads(1)
SMOKE = os.environ.get("CGP_SMOKE") == "1" or os.environ.get("CI") == "true\""""),
    ("md", "## The scene and one expert grasp in the Gymnasium environment"),
    ("code", """\
env = gym.make(gr.ENV_ID, render_mode="rgb_array")
obs, info = env.reset(options={"state": FIGURE_STATE})
expert = gr.Expert(seed=0)
action = expert(obs)
obs, reward, terminated, truncated, info = env.step(action)
print("state (deg):", obs, " expert modes:", info["num_modes"])
print("action (cm, cm, cm, deg):", np.round(action, 2), " reward:", reward, " reason:", info["reason"])
fig, ax = plt.subplots(figsize=(4, 4))
ax.imshow(env.render())
ax.set_axis_off()
ax.set_title("top view after the grasp (green: success)");"""),
    ("md", """\
## The expert's modes at 1-, 2-, 3- and 4-mode states

Open circles: the expert's candidate grasps; grey crosses: legs outside the wrist range; orange
crosses: legs within the obstacle's 10 cm circle (dashed). 20 expert grasps per state, simulated
(green: lifted, red: failed)."""),
    ("code", """\
mode_states = {1: (30.0, 75.0), 2: (30.0, 165.0), 3: FIGURE_STATE, 4: (10.0, 10.0)}
rng = np.random.default_rng(0)
fig, axes = plt.subplots(1, 4, figsize=(16, 4.2), layout="constrained")
for ax, (k, s) in zip(axes, mode_states.items(), strict=True):
    assert gr.num_modes(np.array(s))[0] == k
    grasps = expert.sample(np.repeat(np.array([s]), 20, axis=0), rng=rng)
    plot_grasps(s, grasps, ax=ax, title=f"{k} mode(s): chair {s[0]:g}°, obstacle {s[1]:g}°")
print("P(1..4 modes) under the uniform state distribution:",
      {k: round(v, 3) for k, v in gr.mode_count_probabilities().items()})"""),
    ("md", """\
## Demonstrations and a CGP-Flow policy (M = 3)

The paper uses 2000 demonstrations. The policy is trained with the `quick` preset's CGP-Flow
(M = 3): a 2 × 64 SiLU cCNF at tolerance 1e-3, 12 EM rounds of 100 mini-batch (256) Adam steps,
each on the collapsed bound of its batch as the preset does (`cg.settings.minibatch_bound`; the
paper: 2 × 180 at 1e-5, 10 rounds of 500 full-batch steps). Smoke mode trains a tiny one."""),
    ("code", """\
data = gr.make_dataset(300 if SMOKE else 2000, seed=0)
print(len(data["states"]), "demonstrations; states with 1/2/3/4 modes:",
      np.bincount(data["num_modes"], minlength=5)[1:])
spec = next(s for s in PRESETS["quick"]["models"] if s.name == "CGP-Flow (M=3)")
if SMOKE:
    spec = PRESETS["tiny"]["models"][-1]
with cg.settings.minibatch_bound(PRESETS["quick"]["minibatch_bound"]):
    policy, history, seconds = train_grasp_policy(spec, data["states"], data["actions"], seed=0,
                                                  progress=False)
print(f"trained {spec.name} in {seconds:.1f} s; forward NFE per round:", history.extras["nfe_forward"])"""),
    ("md", "## Executions with sampled actions, and 20 sampled grasps at a three-mode state (Fig. 14)"),
    ("code", """\
def failures(evaluation):  # the executions' outcomes other than success, by reason
    return {str(k): v for k, v in evaluation["reasons"].items() if k != "success"}


n = 20 if SMOKE else 200
ev = evaluate_policy(policy, n, seed=0)
print(f"success {ev['rate']:.1%} over {n} executions, 95% Wilson [{ev['wilson_low']:.1%}, "
      f"{ev['wilson_high']:.1%}]; by number of modes:",
      {k: round(v["rate"], 2) for k, v in ev["by_num_modes"].items()}, "; failures:", failures(ev))
grasps, ok = figure_grasps(policy, seed=0)
fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), layout="constrained")
plot_grasps(FIGURE_STATE, expert.sample(np.repeat(np.array([FIGURE_STATE]), 20, axis=0), rng=rng),
            ax=axes[0], title="expert: 20 grasps")
plot_grasps(FIGURE_STATE, grasps, ok, ax=axes[1], title=f"{spec.name}: 20 sampled grasps");"""),
    ("md", """\
## Tempered sampling

Many of a trained flow's failed grasps land a few millimetres off an offered leg.
`predict(x, temperature=τ)` scales the standard deviation of every base component by τ: the same
modes and mixing weights, each sampled closer to its centre (τ = 1 is the model's own
predictive). `choose_temperature` picks τ on executions at *validation* states, drawn from
another random stream than the test states, so the test success below has not been used to
choose it (the study's `--temperature validation`; see `docs/results/grasping.md`, "Tempered
sampling"). Where a policy's failures are wrong modes rather than imprecise grasps, the choice
may well be τ = 1; the paper preset's gated flow chose τ = 0.3–0.5 and went from 96.0 to 97.5 %
over 1200 executions; NGGP, tempered the same way (τ = 0.5), went from 94.0 to 97.5 % too."""),
    ("code", """\
from cgp_gpytorch_tasks.evaluation import TemperedPolicy
from cgp_gpytorch_tasks.grasping.reproduce import choose_temperature

tau, rates = choose_temperature(policy, seed=0, executions=12 if SMOKE else 200,
                                draws=1 if SMOKE else 3)
print("validation success by τ:", {t: f"{r:.1%}" for t, r in rates.items()}, "→ τ =", tau)
tempered = evaluate_policy(TemperedPolicy(policy, tau), n, seed=0)  # the same test states as above
print(f"test success at τ = {tau}: {tempered['rate']:.1%} (τ = 1: {ev['rate']:.1%}); failures:",
      failures(tempered))
x = torch.tensor([FIGURE_STATE], dtype=policy.dtype)
for t in (1.0, 0.5, 0.3):  # still a density at every τ, with narrower modes: less entropy
    pred = policy.predict(x, temperature=t)
    entropy = -float(pred.log_prob(pred.sample(torch.Size([500]))).mean())
    print(f"τ = {t}: entropy of the grasp distribution at the Fig. 14 state ≈ {entropy:.2f} nats")"""),
    ("md", """\
The whole comparison (OMGP M = 3 and 4, NGGP, CGP-Flow M = 2 and 3; 40 and 400 executions each,
Wilson intervals, χ² tests against CGP-Flow M = 3, training and per-action times, the Fig. 14
panels) is `python -m cgp_gpytorch_tasks.grasping.reproduce --preset quick` (or `--preset paper`; `--estimate`
extrapolates a preset's training time from a few timed steps)."""),
]


def build():
    return build_notebook(CELLS)


def main(argv=None) -> None:
    notebook_main(CELLS, DEFAULT_PATH, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
