"""MetaWorld v3, one folder: the numpy task core (`core`: tasks, cameras, the MJX scene recipes,
`MetaWorldTask`), its pure-JAX twin (`jax_core`) and metaworld's weld reset on this mujoco
(`mujoco_compat`).

The names of the former module `vipro_jax.envs.metaworld` still work from here, with a
DeprecationWarning (their home is `core`); this path goes in the next release.
"""

from vipro_jax import deprecation

_CORE_NAMES = [
  "TASKS",
  "CAMERA_POSITIONS",
  "CAMERAS",
  "CAMERA_TARGET_BODY",
  "HORIZON",
  "PROPRIO_DIM",
  "STATE_DIM",
  "MJX_GROUPS",
  "MJX_CONTACTS",
  "MJX_CONES",
  "MJX_RECIPES",
  "env_class",
  "add_cameras",
  "build_spec",
  "configure_goal_observable",
  "make_reference_env",
  "reference_reset",
  "MetaWorldTask",
]

__getattr__ = deprecation.moved(__name__, "vipro_jax.envs.metaworld.core", _CORE_NAMES)
