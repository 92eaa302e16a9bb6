"""Franka Kitchen, one folder: the numpy task core (`core`: tasks, goals, cameras, `KitchenTask`),
its pure-JAX twin (`jax_core`), the MJX scene (`scene`: recipes, geometry edits) and the scripted
expert (`expert`, `KitchenBatchExpert`).

The names of the former module `vipro_jax.envs.kitchen` still work from here, with a
DeprecationWarning (their home is `core`, the MJX scene's `scene`); this path goes in the next
release.
"""

from vipro_jax import deprecation

_SCENE_NAMES = [
  "MJX_GROUPS",
  "MJX_KETTLE",
  "MJX_CONTACTS",
  "MJX_SOLVER",
  "MJX_SOLVER_DEFAULT",
  "MJX_RECIPES",
  "adapt_geometry_for_mjx",
]
_CORE_NAMES = [
  "SUITE",
  "HORIZON",
  "FRAME_SKIP",
  "TIMESTEP",
  "ACTION_DIM",
  "PROPRIO_DIM",
  "NUM_ROBOT_JOINTS",
  "MAX_JOINT_VELOCITY",
  "SOLVE_TOLERANCE",
  "MIN_SOLVED_STEPS",
  "ROBOT_JOINT_NOISE",
  "DESK_OFFSET_CENTER",
  "DESK_OFFSET_RANGE",
  "DESK_POS0",
  "REACH_WEIGHT",
  "START_ARM_QPOS",
  "START_ARM_QPOS_BY_TASK",
  "START_FINGER_QPOS",
  "ROBOT_JOINTS",
  "TRACKED_JOINTS",
  "KitchenTaskSpec",
  "TASK_SPECS",
  "TASKS",
  "CAMERA_POSES",
  "CAMERAS",
  "SHIPPED_CAMERAS",
  "CAMERA_FOVY",
  "kitchen_model_path",
  "lookat_quat",
  "velocity_action_to_ctrl",
  "solved_from_qpos",
  "episode_success_rule",
  "KitchenTask",
]

__getattr__ = deprecation.moved_each(
  __name__,
  {
    **{n: "vipro_jax.envs.kitchen.core" for n in _CORE_NAMES},
    **{n: "vipro_jax.envs.kitchen.scene" for n in _SCENE_NAMES},
  },
)
