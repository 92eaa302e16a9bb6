"""Manipulation suites (MetaWorld, Franka Kitchen) behind one batched API: `make(...) ->
BatchedEnv`, `make_brax_env(...)`, the suite table and its lists. MUJOCO_GL defaults to "egl"
when unset (it must be set before mujoco is first imported).
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

from vipro_jax.envs.base import BatchedEnv, EnvSpec, TaskCore  # noqa: E402
from vipro_jax.envs.registry import (  # noqa: E402
  BACKENDS,
  SUITES,
  check_cameras,
  check_task,
  default_config,
  list_cameras,
  list_suites,
  list_tasks,
  make,
  make_core,
)


def make_brax_env(suite: str, task: str, **kwargs):
  """`vipro_jax.envs.mjx.env.make_brax_env` (imported on first use: it needs jax and brax).

  Args:
    suite: a suite with a pure-JAX core.
    task: one of its tasks.
    **kwargs: passed on (``seeds``, ``config``, env settings).

  Returns:
    The brax env (`mjx_env.MjxEnv`).
  """
  from vipro_jax.envs.mjx import env as mjx_env  # pylint: disable=import-outside-toplevel

  return mjx_env.make_brax_env(suite, task, **kwargs)


__all__ = [
  "BACKENDS",
  "BatchedEnv",
  "EnvSpec",
  "SUITES",
  "TaskCore",
  "check_cameras",
  "check_task",
  "default_config",
  "list_cameras",
  "list_suites",
  "list_tasks",
  "make",
  "make_brax_env",
  "make_core",
]
