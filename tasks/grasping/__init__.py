"""The object-grasping task (CGP-Flows paper, section 6), simulated in MuJoCo.

Units of the public API: lengths in **cm**, angles in **degrees**.

* state ``(chair_rot, obstacle_rot)``: the chair's rotation about the vertical axis, in
  [-45, 45) (the chair is four-fold symmetric), and the obstacle's azimuth about the chair's centre
  (world frame), in [-180, 180); the obstacle stands 14 cm from the chair's centre;
* action ``(x, y, z, yaw)``: the grasp point (centre between the finger pads) relative to the
  chair's centre on the table (z = height above the table), and the wrist yaw (closing axis
  ``(cos yaw, sin yaw)``), limited to [-67.5, 67.5].

Geometry: :mod:`cgp_gpytorch_tasks.grasping.scene`; the grasp and its success check:
:mod:`cgp_gpytorch_tasks.grasping.simulate`; the expert and the mode structure: :mod:`cgp_gpytorch_tasks.grasping.expert`.

Importing this package registers the Gymnasium environment ``"cgp/Grasping-v0"``.
"""

import gymnasium as gym

from .dataset import load_dataset, make_dataset, sample_states, save_dataset
from .env import GraspingEnv, render_top_view
from .expert import (
    EXCLUSION_RADIUS_CM,
    GRASP_HEIGHT_CM,
    Expert,
    candidate_grasps,
    mode_count_probabilities,
    modes,
    num_modes,
)
from .scene import YAW_LIMIT_DEG, load_model, scene_xml
from .simulate import (
    REASONS,
    GraspBatchResult,
    GraspResult,
    evaluate_grasps,
    simulate_grasp,
)

ENV_ID = "cgp/Grasping-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="cgp_gpytorch_tasks.grasping.env:GraspingEnv")

__all__ = [
    "ENV_ID",
    "GraspingEnv",
    "render_top_view",
    "Expert",
    "modes",
    "num_modes",
    "candidate_grasps",
    "mode_count_probabilities",
    "EXCLUSION_RADIUS_CM",
    "GRASP_HEIGHT_CM",
    "YAW_LIMIT_DEG",
    "REASONS",
    "GraspResult",
    "GraspBatchResult",
    "simulate_grasp",
    "evaluate_grasps",
    "load_model",
    "scene_xml",
    "make_dataset",
    "save_dataset",
    "load_dataset",
    "sample_states",
]
