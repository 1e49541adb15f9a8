"""Write ``notebooks/07_own_demonstrations.ipynb`` (``python -m cgp_gpytorch_tasks.pendulum.make_notebook``).

The notebook is generated (nbformat) so that its cells stay reviewable here as code; it runs top to
bottom under ``CGP_SMOKE=1`` in about a minute (tests/test_notebooks.py).
"""

from __future__ import annotations

import pathlib

from ..notebook_builder import build_notebook, notebook_main

DEFAULT_PATH = pathlib.Path(__file__).resolve().parents[2] / "notebooks" / "07_own_demonstrations.ipynb"

CELLS = [
    ("md", """\
# Your own demonstrations: a Minari dataset in, a deployable policy out

Behaviour cloning starts from demonstrations in a standard format; in the Gymnasium ecosystem that
is [Minari](https://minari.farama.org). This notebook goes from a local Minari dataset to a policy
rolled out in the dataset's environment, with the library's public API only:

1. record demonstrations as a Minari dataset (here: a scripted expert in Gymnasium's
   `Pendulum-v1`, which is not one of the paper's tasks);
2. read them as training tensors with `cg.data.from_minari`, split by episode;
3. fit a CGP-Flow and turn it into a controller with `model.as_policy(...)`;
4. roll it out — per-step sampling, the *sticky* option and the most probable mode — and
   compare with the expert;
5. save and reload the policy.

The expert swings the pendulum up **clockwise or anticlockwise, a direction drawn once per
episode**, then balances it: two equally good ways to do the task, so the demonstrations are
bimodal at the same state (full torque against none while the pendulum swings).
`CGP_SMOKE=1` shrinks everything to a smoke test."""),
    ("code", """\
import os
import tempfile

import matplotlib.pyplot as plt
import numpy as np
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.cloning import rollouts, summarise
from cgp_gpytorch_tasks.pendulum import expert_returns, write_minari_dataset

torch.set_num_threads(1)
SMOKE = os.environ.get("CGP_SMOKE") == "1" or os.environ.get("CI") == "true"
root = tempfile.mkdtemp()  # a local Minari root; nothing is downloaded"""),
    ("md", """\
## 1. Demonstrations as a Minari dataset

`write_minari_dataset` runs the expert in `gym.make("Pendulum-v1")` and writes the episodes with
`minari.create_dataset_from_buffers` (your own data can come from `minari.DataCollector`, which
needs `pip install "minari[create]"`). The dataset records the environment's spec, so
`recover_environment()` — and the policy below — can rebuild it."""),
    ("code", """\
n_demo = 2 if SMOKE else 10
dataset = write_minari_dataset(root, n_demo, seed=0)
print(dataset.id, "-", dataset.total_episodes, "episodes,", dataset.total_steps, "steps")
print("environment:", dataset.recover_environment().spec.id)"""),
    ("md", """\
## 2. Training tensors

`cg.data.from_minari` takes a dataset id (under `MINARI_DATASETS_PATH`), a folder or a
`MinariDataset`; `observation=` / `action=` select dict keys or vector entries, `episodes=` and
`episode_filter=` pick episodes. `split` holds out whole episodes."""),
    ("code", """\
demos = cg.data.from_minari(os.path.join(root, dataset.id))
train, val = demos.split(validation=0.2, seed=0)
print(demos, "->", train.num_episodes, "training and", val.num_episodes, "validation episodes")

theta = torch.atan2(demos.states[:, 1], demos.states[:, 0])
fig, ax = plt.subplots(figsize=(7, 3.5))
sc = ax.scatter(theta, demos.actions[:, 0], c=demos.states[:, 2], s=4, cmap="coolwarm")
ax.set(xlabel="angle θ from upright (rad)", ylabel="torque", title="demonstrations (colour: θ̇)")
fig.colorbar(sc, ax=ax);"""),
    ("md", """\
## 3. A CGP-Flow policy

M = 2 modes, a small flow (2 × 16 SiLU) solved at tolerance 1e-3, and a short EM schedule.
`as_policy` turns the model into a controller: `observation=` re-applies the dataset's
observation selection to raw observations, `action_space=` clips to the torque box."""),
    ("code", """\
model = cg.CGPFlow(train.states, train.actions, num_modes=2, num_inducing=10 if SMOKE else 30,
                   hidden_dims=(16, 16), rtol=1e-3, atol=1e-3, seed=0)
schedule = {"rounds": 1, "m_steps": 3} if SMOKE else {"rounds": 4, "m_steps": 50, "lr": 1e-2}
history = cg.fit(model, progress=False, **schedule)
with torch.no_grad():
    held_out = model.predict(val.states).log_prob(val.actions).mean()
print(f"trained in {history.total_seconds:.0f} s; held-out mean log-density {held_out:.3f}")

env = dataset.recover_environment()
policies = {
    "sample": model.as_policy(selection="sample", action_space=env.action_space,
                              observation=demos.observation),
    "sample, sticky": model.as_policy(selection="sample", sticky=True,
                                      action_space=env.action_space, observation=demos.observation),
    "mode": model.as_policy(selection="mode", action_space=env.action_space,
                            observation=demos.observation),
}
obs, _ = env.reset(seed=0)
print("one action:", policies["sample"](obs), " a batch:", policies["sample"](np.stack([obs, obs])).shape)"""),
    ("md", """\
## 4. Rollouts: per-step sampling, sticky, mode

`sample` draws a mode from the mixing weights at every step, as the paper executes its
policies; `sticky=True` draws a mode at the first step of an episode and keeps it while its
weight stays at least `min_weight` (with the constant weights used here it never drops, so each
episode keeps the mode it drew); `mode` takes the most probable mode's mean through the flow,
without noise. Episodes run in lock-step, one batched action per step; episode i starts from
`reset(seed=100 + i)`, as do the expert's. (`docs/results/own_demonstrations.md` has these
figures over 30 episodes, for more models.)"""),
    ("code", """\
episodes = 2 if SMOKE else 20
max_steps = 30 if SMOKE else None
results = {}
for name, policy in policies.items():
    res = rollouts(policy, dataset.recover_environment, episodes, seed=100, max_steps=max_steps)
    results[name] = summarise(res["returns"], res["success"], success_return=-400)
results["expert"] = summarise(expert_returns(episodes, seed=100), [None] * episodes,
                              success_return=-400)
for name, r in results.items():
    lo, hi = r["return_interval"]
    print(f"{name:15s} mean return {r['mean_return']:8.1f} (95% {lo:8.1f} .. {hi:8.1f}); "
          f"return >= -400 in {r['successes']}/{r['episodes']}")"""),
    ("code", """\
def angles(policy, seed):
    env = dataset.recover_environment()
    obs, _ = env.reset(seed=seed)
    policy.reset(seed=seed)
    out = []
    for _ in range(30 if SMOKE else 200):
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        out.append(np.arctan2(obs[1], obs[0]))
        if terminated or truncated:
            break
    return np.unwrap(out)


fig, axes = plt.subplots(1, 3, figsize=(13, 3.5), sharey=True, layout="constrained")
for ax, (name, policy) in zip(axes, policies.items(), strict=True):
    for seed in range(3 if SMOKE else 6):
        ax.plot(angles(policy, 100 + seed), lw=1)
    for k in range(-5, 5):  # upright: every multiple of 2π (one per full turn)
        ax.axhline(2 * np.pi * k, c="k", lw=0.4, ls=":")
    ax.set(title=name, xlabel="step")
axes[0].set_ylabel("angle θ (rad, unwrapped)");"""),
    ("md", """\
## 5. Save and reload

`policy.save` stores the model and the policy's settings (selection, sticky, bounds, the
observation selection, the dataset's environment spec) as plain data; `cg.load` gives the policy
back, with identical actions for the same seed. The same steps from a terminal:

```
cgp-flows demonstrations pendulum --out minari --episodes 10
cgp-flows train --dataset minari/cgp/pendulum-two-way-v0 --model CGPFlow --num-modes 2 \\
    --hidden-dims 16 16 --option rtol=1e-3 --option atol=1e-3 --rounds 4 --m-steps 50 \\
    --lr 1e-2 --validation 0.2 --out run
cgp-flows evaluate --policy run --episodes 20 --seed 100 --sticky --success-return -400
```"""),
    ("code", """\
path = os.path.join(root, "policy.pt")
policies["sample, sticky"].save(path)
loaded = cg.load(path)
obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
policies["sample, sticky"].reset(seed=7)
loaded.reset(seed=7)
print(loaded)
print("identical actions after reloading:",
      np.array_equal(policies["sample, sticky"](obs), loaded(obs)))"""),
]


def build():
    return build_notebook(CELLS)


def main(argv=None) -> None:
    notebook_main(CELLS, DEFAULT_PATH, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
