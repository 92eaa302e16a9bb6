"""The suite table (`SUITES`): which modules hold each suite's numpy and pure-JAX task cores,
imported lazily; task and camera lists and their checks. Imports no backend (native, MJX, brax).
"""

from __future__ import annotations

import dataclasses
from types import ModuleType
from typing import Any, Callable, Sequence

import ml_collections

from vipro_jax import registry


@dataclasses.dataclass(frozen=True)
class SuiteInfo:
  """One suite: its numpy core module (which defines TASKS, CAMERAS, HORIZON and PROPRIO_DIM, the
  one place those lists live) and factory class, and its JAX core module and class (imported
  lazily, so a checkout without one fails only when it is used)."""

  name: str
  module: str  # numpy task core: TASKS, CAMERAS, HORIZON, PROPRIO_DIM and the factory
  factory: str  # factory(task, **kw) -> TaskCore
  jax_module: str  # pure-JAX task core module
  jax_factory: str  # jax_factory(task, **kw) -> JaxTask

  def load_module(self) -> ModuleType:
    """The numpy task core module (imported on first use).

    Returns:
      The module; ImportError naming the suite when it cannot be imported.
    """
    try:
      return registry.load(self.module)
    except ImportError as e:
      raise ImportError(f"suite {self.name!r}: {e}") from e

  def load_factory(self) -> Callable[..., Any]:
    """The numpy task core's factory.

    Returns:
      ``factory(task, **kw) -> TaskCore``; ImportError naming the suite when it cannot be
      imported.
    """
    try:
      return registry.load(f"{self.module}:{self.factory}")
    except ImportError as e:
      raise ImportError(f"suite {self.name!r}: {e}") from e

  def load_jax_factory(self) -> Callable[..., Any]:
    """The pure-JAX task core's class.

    Returns:
      ``jax_factory(task, **kw) -> JaxTask``; ImportError naming the suite when its module is
      missing or fails to import.
    """
    try:
      return registry.load(f"{self.jax_module}:{self.jax_factory}")
    except ModuleNotFoundError as e:
      if e.name != self.jax_module:
        raise
      raise ImportError(
        f"suite {self.name!r} has no pure-JAX task core in this checkout: module "
        f"{self.jax_module} is missing"
      ) from e
    except ImportError as e:
      raise ImportError(f"suite {self.name!r}: {e}") from e

  @property
  def tasks(self) -> tuple[str, ...]:
    """Returns: the suite's task names (the core module's ``TASKS``)."""
    return tuple(self.load_module().TASKS)

  @property
  def cameras(self) -> tuple[str, ...]:
    """Returns: the suite's camera names (the core module's ``CAMERAS``)."""
    return tuple(self.load_module().CAMERAS)

  @property
  def horizon(self) -> int:
    """Returns: the episode length in env steps (the core module's ``HORIZON``)."""
    return int(self.load_module().HORIZON)

  @property
  def proprio_dim(self) -> int:
    """Returns: P, the proprio size (the core module's ``PROPRIO_DIM``)."""
    return int(self.load_module().PROPRIO_DIM)


SUITES: dict[str, SuiteInfo] = {
  "metaworld": SuiteInfo(
    name="metaworld",
    module="vipro_jax.envs.metaworld.core",
    factory="MetaWorldTask",
    jax_module="vipro_jax.envs.metaworld.jax_core",
    jax_factory="MetaWorldJaxTask",
  ),
  "kitchen": SuiteInfo(
    name="kitchen",
    module="vipro_jax.envs.kitchen.core",
    factory="KitchenTask",
    jax_module="vipro_jax.envs.kitchen.jax_core",
    jax_factory="KitchenJaxTask",
  ),
}


def suite_info(suite: str) -> SuiteInfo:
  """The static description of a suite.

  Args:
    suite: a key of ``SUITES``.

  Returns:
    Its `SuiteInfo`; ValueError listing the valid suites otherwise.
  """
  if suite not in SUITES:
    raise ValueError(f"unknown suite {suite!r}; valid suites: {sorted(SUITES)}")
  return SUITES[suite]


def list_suites() -> tuple[str, ...]:
  """The registered suite names.

  Returns:
    A tuple of names.
  """
  return tuple(SUITES)


def list_tasks(suite: str) -> tuple[str, ...]:
  """The tasks of a suite (the single source of truth for task lists).

  Args:
    suite: a suite name.

  Returns:
    A tuple of task names.
  """
  return suite_info(suite).tasks


def list_cameras(suite: str) -> tuple[str, ...]:
  """The evaluation cameras of a suite.

  Args:
    suite: a suite name.

  Returns:
    A tuple of camera names.
  """
  return suite_info(suite).cameras


def check_task(suite: str, task: str) -> None:
  """Raises ValueError listing the valid tasks when `task` is not one of `suite`'s.

  Args:
    suite: a suite name.
    task: a task name.

  Returns:
    None.
  """
  tasks = list_tasks(suite)
  if task not in tasks:
    raise ValueError(f"unknown {suite} task {task!r}; valid tasks: {list(tasks)}")


def check_cameras(suite: str, cameras: Sequence[str]) -> tuple[str, ...]:
  """Validates camera names (unknown or duplicate ones raise ValueError).

  Args:
    suite: a suite name.
    cameras: a camera name or a sequence of them.

  Returns:
    The cameras as a tuple.
  """
  valid = list_cameras(suite)
  if isinstance(cameras, str):
    cameras = (cameras,)
  cams = tuple(cameras)
  bad = [c for c in cams if c not in valid]
  if bad:
    raise ValueError(f"unknown {suite} camera(s) {bad}; valid cameras: {list(valid)}")
  if len(set(cams)) != len(cams):
    raise ValueError(f"duplicate cameras in {cams}")
  return cams


def default_config(suite: str, task: str | None = None) -> ml_collections.ConfigDict:
  """Default env config of a suite (the fields `make` accepts).

  Args:
    suite: a suite name.
    task: a task (default the suite's first).

  Returns:
    A ConfigDict (suite, task, cameras, image_size 256, num_envs 1, backend "native", seed,
    render, horizon, proprio_dim, num_threads).
  """
  info = suite_info(suite)
  if task is not None:
    check_task(suite, task)
  return ml_collections.ConfigDict(
    dict(
      suite=suite,
      task=task or info.tasks[0],
      cameras=list(info.cameras),
      image_size=256,
      num_envs=1,
      backend="native",
      seed=0,
      render=True,
      horizon=info.horizon,
      proprio_dim=info.proprio_dim,
      num_threads=0,
    )
  )


def make_core(suite: str, task: str, **core_kwargs):
  """Builds one numpy `TaskCore` of (suite, task), importing the suite's module by name.

  Args:
    suite: a suite name.
    task: one of its tasks.
    **core_kwargs: passed to the core's constructor.

  Returns:
    The `TaskCore`.
  """
  info = suite_info(suite)
  check_task(suite, task)
  return info.load_factory()(task, **core_kwargs)
