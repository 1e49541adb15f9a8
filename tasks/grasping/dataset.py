"""Demonstration data of the grasping task for behaviour cloning.

States ``[n, 2]`` are ``(chair_rot, obstacle_rot)`` in **degrees**, drawn uniformly from
[-45, 45) x [-180, 180); actions ``[n, 4]`` are the expert's ``(x, y, z)`` in **cm** and yaw in
**degrees**.  The paper uses n = 2000.  The data set also keeps, per demonstration, the chosen
leg and the number of modes of its state (for analysis; a policy sees only states and actions).
"""

from __future__ import annotations

import pathlib

import numpy as np

from ..demonstrations import load_demonstrations, save_demonstrations
from .expert import Expert
from .scene import CHAIR_ROT_RANGE_DEG, OBSTACLE_ROT_RANGE_DEG

__all__ = ["make_dataset", "save_dataset", "load_dataset", "sample_states", "write_minari_dataset",
           "MINARI_ID"]

#: the Minari dataset id :func:`write_minari_dataset` writes by default
MINARI_ID = "cgp/grasping-expert-v0"

_EXTRAS = ("legs", "num_modes")


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def sample_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states ``[n, 2]`` (degrees) uniform on the state box."""
    n = _check_int("n", n, 1)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return np.column_stack([rng.uniform(*CHAIR_ROT_RANGE_DEG, n),
                            rng.uniform(*OBSTACLE_ROT_RANGE_DEG, n)])


def make_dataset(n: int = 2000, seed: int = 0, *, expert: Expert | None = None) -> dict:
    """Draw ``n`` expert demonstrations.

    Everything comes from one ``numpy.random.default_rng(seed)``, so the data set is a
    deterministic function of the arguments and the expert's settings.

    :param n: number of demonstrations (>= 1).
    :param seed: seed of the generator (>= 0).
    :param expert: an :class:`~cgp_gpytorch_tasks.grasping.expert.Expert` (default settings if None).
    :returns: dict with ``states [n, 2]``, ``actions [n, 4]`` (float64), ``legs [n]``,
        ``num_modes [n]`` (int64), ``seed`` and ``settings`` (JSON-serialisable dict).
    """
    n = _check_int("n", n, 1)
    seed = _check_int("seed", seed, 0)
    expert = Expert() if expert is None else expert
    if not isinstance(expert, Expert):
        raise ValueError(f"expert must be a cgp_gpytorch_tasks.grasping.Expert, got {type(expert).__name__}")
    rng = np.random.default_rng(seed)
    states = sample_states(n, rng)
    actions, legs = expert.sample_with_legs(states, rng=rng)
    settings = {"n": n, "units": {"states": "deg", "actions": "cm, cm, cm, deg"}}
    settings.update(expert.settings)
    return {
        "states": states,
        "actions": actions,
        "legs": legs,
        "num_modes": expert.num_modes(states),
        "seed": seed,
        "settings": settings,
    }


def save_dataset(path, data: dict | None = None, *, states=None, actions=None, legs=None,
                 num_modes=None, seed: int | None = None, settings: dict | None = None
                 ) -> pathlib.Path:
    """Write a data set to ``path`` (``.npz``, no pickles) with
    :func:`cgp_gpytorch_tasks.demonstrations.save_demonstrations`.

    Pass the dict returned by :func:`make_dataset` as ``data``, or the arrays as keywords
    (``states [n, 2]`` and ``actions [n, 4]`` required; ``legs``, ``num_modes`` ``[n]`` optional
    integers; keywords override entries of ``data``).
    """
    src = dict(data or {})
    for key, val in (("states", states), ("actions", actions), ("legs", legs),
                     ("num_modes", num_modes), ("seed", seed), ("settings", settings)):
        if val is not None:
            src[key] = val
    if src.get("states") is None or src.get("actions") is None:
        raise ValueError("states and actions are required")
    n = np.shape(src["states"])[0] if np.ndim(src["states"]) == 2 else None
    extras = {}
    for key in _EXTRAS:  # integers only: save_demonstrations would cast floats silently
        if src.get(key) is not None and n is not None:
            v = np.asarray(src[key])
            if v.shape != (n,) or not np.issubdtype(v.dtype, np.integer):
                raise ValueError(f"{key} must be integers of shape [{n}], got {v.dtype} {v.shape}")
        extras[key] = (src.get(key), np.int64)
    return save_demonstrations(path, src["states"], src["actions"], state_dim=2, action_dim=4,
                               seed=src.get("seed"), settings=src.get("settings"), extras=extras)


def load_dataset(path) -> dict:
    """Read a data set written by :func:`save_dataset` (same keys as :func:`make_dataset`;
    ``seed`` is None when it was not saved, ``legs``/``num_modes`` only when saved)."""
    return load_demonstrations(path, extras=_EXTRAS)


def write_minari_dataset(root=None, n: int = 2000, seed: int = 0, *, dataset_id: str = MINARI_ID):
    """:func:`make_dataset`'s demonstrations as the local Minari dataset ``dataset_id`` under
    ``root``: one one-step episode per demonstration, the grasp replayed in the Gymnasium
    environment (``reset(options={"state": s})``; the reward is its success).

    :returns: the ``minari.MinariDataset``.
    """
    import gymnasium as gym

    from ..demonstrations import replay_one_step, write_minari
    from . import ENV_ID

    data = make_dataset(n, seed=seed)
    env = gym.make(ENV_ID)
    return write_minari(dataset_id, replay_one_step(env, data["states"], data["actions"], "state"),
                        env=env, root=root, algorithm_name="expert",
                        description=f"grasping expert, {n} grasps, seed {seed}")
