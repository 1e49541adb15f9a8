"""The object-swiping task (CGP-Flows paper, section 5.2).

Units of the public API: positions and actions in **cm** in the table plane, origin at the table
centre (+x right, +y up seen from above).  State = the five objects' (x, y), (0, 0) for an object
no longer on the table; action = the pusher's target (ax, ay) in [-10, 10]^2.  MuJoCo itself works
in metres (see ``object_swiping.xml``).

Importing this package registers the Gymnasium environment ``"cgp/ObjectSwiping-v0"``.  The
condition extractor (:mod:`.condition`, needs torch) is imported on first use of its names.
"""

import gymnasium as gym

from .dataset import load_dataset, make_dataset, save_dataset
from .env import STEPS_PER_EPISODE, ObjectSwipingEnv, render_table
from .expert import Expert, expert_modes
from .simulate import (
    INITIAL_POSITIONS_CM,
    SwipeBatch,
    SwipeResult,
    load_model,
    simulate_swipe,
    simulate_swipes,
)

_CONDITION_NAMES = (
    "RemainingObjectsCondition", "remaining_mask", "subset_index", "subset_from_index", "N_SUBSETS"
)


def __getattr__(name):  # lazy: importing the environment does not import torch
    if name in _CONDITION_NAMES:
        from . import condition

        return getattr(condition, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


ENV_ID = "cgp/ObjectSwiping-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="cgp_gpytorch_tasks.object_swiping.env:ObjectSwipingEnv")

__all__ = [
    "ENV_ID",
    "ObjectSwipingEnv",
    "render_table",
    "STEPS_PER_EPISODE",
    "Expert",
    "expert_modes",
    "simulate_swipe",
    "simulate_swipes",
    "SwipeResult",
    "SwipeBatch",
    "load_model",
    "INITIAL_POSITIONS_CM",
    "make_dataset",
    "save_dataset",
    "load_dataset",
    "RemainingObjectsCondition",
    "remaining_mask",
    "subset_index",
    "subset_from_index",
    "N_SUBSETS",
]
