"""MetaWorld v3, one folder: the numpy task core (`core`: tasks, cameras, `MetaWorldTask`), its
pure-JAX twin (`jax_core`), the MJX scene recipes (`scene`), the scripted expert (`expert`) and
metaworld's weld reset on this mujoco (`mujoco_compat`).

The names of the former module `vipro_jax.envs.metaworld` still work from here, with a
DeprecationWarning (their home is `core`, the MJX scene's `scene`); this path goes in the next
release.
"""

from vipro_jax import deprecation

_SCENE_NAMES = [
  "MJX_GROUPS",
  "MJX_CONTACTS",
  "MJX_CONES",
  "MJX_RECIPES",
]
_CORE_NAMES = [
  "TASKS",
  "CAMERA_POSITIONS",
  "CAMERAS",
  "CAMERA_TARGET_BODY",
  "HORIZON",
  "PROPRIO_DIM",
  "STATE_DIM",
  "env_class",
  "add_cameras",
  "build_spec",
  "configure_goal_observable",
  "make_reference_env",
  "reference_reset",
  "MetaWorldTask",
]

__getattr__ = deprecation.moved_each(
  __name__,
  {
    **{n: "vipro_jax.envs.metaworld.core" for n in _CORE_NAMES},
    **{n: "vipro_jax.envs.metaworld.scene" for n in _SCENE_NAMES},
  },
)
