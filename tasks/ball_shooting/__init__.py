"""The ball-shooting task (CGP-Flows paper, section 5.1).

Units of the public API: start x in **cm** (on the line y = -20 cm, x in [-15, 15]), launch angle
in **degrees** counter-clockwise from +x (90 = straight towards the target).  MuJoCo itself works
in metres (see ``ball_shooting.xml``).

Importing this package registers the Gymnasium environment ``"cgp/BallShooting-v0"``.
"""

import gymnasium as gym

from .dataset import Branches, expert_branches, load_dataset, make_dataset, save_dataset
from .env import BallShootingEnv, render_arena
from .expert import Expert, Mode, load_table
from .simulate import BatchResult, ShotResult, load_model, simulate_shot, simulate_shots

ENV_ID = "cgp/BallShooting-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="cgp_gpytorch_tasks.ball_shooting.env:BallShootingEnv")

__all__ = [
    "ENV_ID",
    "BallShootingEnv",
    "render_arena",
    "Expert",
    "Mode",
    "load_table",
    "simulate_shot",
    "simulate_shots",
    "ShotResult",
    "BatchResult",
    "load_model",
    "make_dataset",
    "save_dataset",
    "load_dataset",
    "expert_branches",
    "Branches",
]
