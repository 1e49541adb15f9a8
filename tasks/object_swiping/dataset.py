"""Demonstration data for behaviour cloning.

The paper runs the expert for 50 episodes of 5 steps: 250 (state, action) pairs.  States are the
observations ``[n, 10]`` (cm, zeros for objects off the table), actions the expert's pusher targets
``[n, 2]`` (cm; the environment clips to [-10, 10]^2, the expert's actions are always inside).

``python -m cgp_gpytorch_tasks.object_swiping.dataset --out demo.npz`` writes the default data set;
:func:`write_minari_dataset` (``cgp-flows demonstrations object-swiping --out DIR``) records the
same episodes as a local Minari dataset.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from ..demonstrations import load_demonstrations, save_demonstrations
from .env import STEPS_PER_EPISODE, ObjectSwipingEnv
from .expert import DISTANCE_CM, NOISE_CM, Expert

__all__ = ["make_dataset", "save_dataset", "load_dataset", "dataset_settings",
           "write_minari_dataset", "MINARI_ID"]

#: the Minari dataset id :func:`write_minari_dataset` writes by default
MINARI_ID = "cgp/object-swiping-expert-v0"


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def dataset_settings(n_episodes: int = 50, noise_cm: float = NOISE_CM,
                     distance_cm: float = DISTANCE_CM) -> dict:
    """The settings :func:`make_dataset` records (JSON-serialisable)."""
    return {
        "task": "object_swiping",
        "n_episodes": int(n_episodes),
        "steps_per_episode": STEPS_PER_EPISODE,
        "noise_cm": float(noise_cm),
        "distance_cm": float(distance_cm),
        "units": "cm",
        "state": "five objects' (x, y), (0, 0) when off the table",
        "action": "pusher target (ax, ay)",
    }


def make_dataset(
    n_episodes: int = 50,
    seed: int = 0,
    noise_cm: float = NOISE_CM,
    *,
    distance_cm: float = DISTANCE_CM,
    expert: Expert | None = None,
    return_info: bool = False,
):
    """Run the expert for ``n_episodes`` episodes of 5 steps.

    The expert's choices and noise come from one ``numpy.random.default_rng(seed)``; the physics is
    deterministic, so the data set is a deterministic function of the arguments.

    :param n_episodes: number of episodes (>= 1); the data set has ``5 n_episodes`` pairs.
    :param seed: seed of the generator.
    :param noise_cm: expert noise sigma (cm, >= 0); ignored when ``expert`` is given.
    :param distance_cm: expert reach d (cm); ignored when ``expert`` is given.
    :param expert: an :class:`Expert` to use instead.
    :param return_info: also return a dict with ``episode`` ``[n]``, ``step`` ``[n]``,
        ``rewards`` ``[n]`` (objects swiped by the pair's action), ``target`` ``[n]`` (the object
        the expert aimed at, -1 for an empty table) and ``scores`` ``[n_episodes]``.
    :returns: ``(states [n, 10] cm, actions [n, 2] cm)`` float64 (+ the info dict).
    """
    n_episodes = _check_int("n_episodes", n_episodes, 1)
    seed = _check_int("seed", seed, 0)
    if expert is None:
        expert = Expert(distance_cm=distance_cm, noise_cm=noise_cm)
    elif not isinstance(expert, Expert):
        raise ValueError(f"expert must be an Expert, got {type(expert).__name__}")
    rng = np.random.default_rng(seed)
    env = ObjectSwipingEnv()
    states, actions, episode, step, rewards, target, scores = [], [], [], [], [], [], []
    for ep in range(n_episodes):
        obs, info = env.reset(seed=seed if ep == 0 else None)
        done = False
        while not done:
            a, o = expert.sample_with_targets(obs.astype(np.float64), rng=rng)
            states.append(obs.astype(np.float64))
            actions.append(a)
            episode.append(ep)
            step.append(info["step"])
            target.append(int(o))
            obs, r, done, _, info = env.step(a)
            rewards.append(r)
        scores.append(info["score"])
    states = np.stack(states)
    actions = np.stack(actions)
    if return_info:
        info = {
            "episode": np.array(episode, dtype=np.int64),
            "step": np.array(step, dtype=np.int64),
            "rewards": np.array(rewards, dtype=np.float64),
            "target": np.array(target, dtype=np.int64),
            "scores": np.array(scores, dtype=np.float64),
        }
        return states, actions, info
    return states, actions


_OPTIONAL = {"episode": np.int64, "step": np.int64, "rewards": np.float64}


def save_dataset(
    path,
    states,
    actions,
    *,
    seed: int | None = None,
    settings: dict | None = None,
    episode=None,
    step=None,
    rewards=None,
) -> pathlib.Path:
    """Write a data set to ``path`` (``.npz``; no pickles).

    :param states: ``[n, 10]`` (cm).
    :param actions: ``[n, 2]`` (cm).
    :param seed: the seed it was drawn with (stored; -1 when unknown).
    :param settings: JSON-serialisable dict of settings (e.g. :func:`dataset_settings`).
    :param episode, step, rewards: optional ``[n]`` arrays (see :func:`make_dataset`).
    """
    extras = {name: (value, _OPTIONAL[name])
              for name, value in (("episode", episode), ("step", step), ("rewards", rewards))}
    return save_demonstrations(path, states, actions, state_dim=10, action_dim=2, seed=seed,
                               settings=settings, extras=extras)


def load_dataset(path) -> dict:
    """Read a data set written by :func:`save_dataset`.

    :returns: dict with ``states`` ``[n, 10]``, ``actions`` ``[n, 2]``, ``seed`` (int or None),
        ``settings`` (dict) and, if saved, ``episode``, ``step``, ``rewards``.
    """
    return load_demonstrations(path, extras=tuple(_OPTIONAL))


def write_minari_dataset(root=None, n_episodes: int = 50, seed: int = 0, *,
                         dataset_id: str = MINARI_ID, noise_cm: float = NOISE_CM):
    """Record the expert's episodes in the Gymnasium environment as the local Minari dataset
    ``dataset_id`` under ``root`` (see :func:`cgp_gpytorch_tasks.demonstrations.write_minari`).

    The expert draws from ``numpy.random.default_rng(seed)`` exactly as :func:`make_dataset`
    does, so the dataset's (observation, action) pairs are :func:`make_dataset`'s
    ``(states, actions)`` (the observations in the environment's float32).

    :returns: the ``minari.MinariDataset``.
    """
    import gymnasium as gym

    from ..demonstrations import run_episode, write_minari
    from . import ENV_ID

    n_episodes = _check_int("n_episodes", n_episodes, 1)
    seed = _check_int("seed", seed, 0)
    expert = Expert(noise_cm=noise_cm)
    rng = np.random.default_rng(seed)
    env = gym.make(ENV_ID)
    episodes = [run_episode(env, lambda obs: expert.sample(obs.astype(np.float64), rng=rng),
                            seed=seed if ep == 0 else None) for ep in range(n_episodes)]
    return write_minari(dataset_id, episodes, env=env, root=root, algorithm_name="expert",
                        description=f"object-swiping expert, {n_episodes} episodes, seed {seed}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Write the object-swiping demonstration data set.")
    ap.add_argument("--out", default="object_swiping_demo.npz")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=NOISE_CM, help="expert sigma (cm)")
    args = ap.parse_args(argv)
    s, a, info = make_dataset(args.episodes, seed=args.seed, noise_cm=args.noise, return_info=True)
    p = save_dataset(args.out, s, a, seed=args.seed,
                     settings=dataset_settings(args.episodes, args.noise),
                     episode=info["episode"], step=info["step"], rewards=info["rewards"])
    print(f"wrote {p}: {len(s)} pairs, expert mean score {info['scores'].mean():.2f}/5")


if __name__ == "__main__":
    main()
