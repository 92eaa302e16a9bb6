"""Pure-JAX task protocol over `mjx.Data`: the `TaskState` pytree, the `JaxTask` protocol and the
registry of JAX task cores (`make_jax_task(suite, task)`, found lazily by module name).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import flax.struct
import jax
import ml_collections
import numpy as np

from vipro_jax.envs import suites

# Physics-state fields every start bank holds (besides the task's `model_fields` and extras).
BANK_DATA_FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat")


@flax.struct.dataclass
class TaskState:
  """Per-env task state (small); suites may keep extra arrays in `extra`."""

  t: jax.Array  # int32[] steps taken this episode
  solved_count: jax.Array  # int32[] steps solved so far
  last_action: jax.Array  # f32[A] the clipped action of the last step
  goal: jax.Array  # f32[G] suite-defined (MetaWorld: goal pos f32[3]; kitchen: joint goals f32[9])
  extra: dict  # suite-defined arrays (e.g. MetaWorld's previous-frame observation)


@runtime_checkable
class JaxTask(Protocol):
  """One (suite, task) as pure jnp functions of (mjx.Model, mjx.Data, TaskState).

  Every method but `mj_model` / `start_bank` is pure jnp and vmappable. One env step::

      d, ts = task.apply_action(m, d, ts, action)     # clip as the suite does, write ctrl / mocap
      d = frame_skip x mjx.step(m, d)
      d, ts = task.after_physics(m, d, ts)             # sees t = steps BEFORE this one
      ts = ts.replace(t=t_before + 1)                  # the env owns both counters
      obs = task.observe(m, d, ts); r = task.reward(m, d, ts); flag = task.solved(m, d, ts)
      ts = ts.replace(solved_count=count_before + flag); success = task.success(ts)

  The env sets ``t`` and ``solved_count`` itself. ``m`` is the base ``mjx.Model`` with the
  episode's ``model_fields`` applied (``m.replace(**fields)``). Starts come from a host
  ``start_bank(seeds)`` built by the suite's numpy core, so bank row i is exactly where the native
  backend's ``reset(seeds[i])`` puts the env.
  """

  suite: str
  task: str
  horizon: int
  action_dim: int
  proprio_dim: int
  state_dim: int
  frame_skip: int
  model_fields: tuple[str, ...]  # mjx.Model fields set per episode (from the bank); () if none

  def mj_model(self) -> Any:
    """Host: the task's MJX scene as a `mujoco.MjModel` (the native backend can run it too).

    Returns:
      The compiled `mujoco.MjModel`, cameras included.
    """

  def default_config(self) -> ml_collections.ConfigDict:
    """The MJX env settings of this task (`env_config`, changed where the task needs it).

    Returns:
      See `env_config`.
    """

  def start_bank(self, seeds) -> dict[str, np.ndarray]:
    """Host: the numpy core's seeded reset for every seed, stacked on a leading axis.

    Holds every `BANK_DATA_FIELDS` entry, every `model_fields` entry and whatever `init_state`
    reads (e.g. "goal").

    Args:
      seeds: K integer seeds.

    Returns:
      ``{field: array[K, ...]}``; row i is the start the native backend's ``reset(seeds[i])``
      produces.
    """

  def init_state(self, m: Any, d: Any, start: dict[str, jax.Array]) -> TaskState:
    """TaskState of a fresh episode.

    Args:
      m: the `mjx.Model` with the episode's `model_fields` applied.
      d: the `mjx.Data` already holding the start's physics.
      start: one bank row ``{field: array[...]}`` of `start_bank`.

    Returns:
      The `TaskState` of the start (the env then sets ``t`` and ``solved_count`` to 0).
    """

  def apply_action(self, m: Any, d: Any, ts: TaskState, action: jax.Array) -> tuple[Any, TaskState]:
    """Clips `action` as the suite does and writes it into d.ctrl / d.mocap_*.

    Args:
      m: the episode's `mjx.Model`.
      d: the current `mjx.Data`.
      ts: the current `TaskState`.
      action: f32[A], possibly out of range.

    Returns:
      ``(d, ts)`` with the control written and ``ts.last_action`` the clipped action.
    """

  def after_physics(self, m: Any, d: Any, ts: TaskState) -> tuple[Any, TaskState]:
    """Bookkeeping after the frame_skip physics steps (target sites, cached observations, ...).

    Args:
      m: the episode's `mjx.Model`.
      d: the `mjx.Data` after the physics.
      ts: the `TaskState`; ``ts.t`` still counts the steps before this one.

    Returns:
      ``(d, ts)`` updated.
    """

  def observe(self, m: Any, d: Any, ts: TaskState) -> dict[str, jax.Array]:
    """The observation of the current state (no pixels).

    Args:
      m: the episode's `mjx.Model`.
      d: the current `mjx.Data`.
      ts: the current `TaskState`.

    Returns:
      At least ``{"proprio": f32[P], "state": f32[S]}``.
    """

  def reward(self, m: Any, d: Any, ts: TaskState) -> jax.Array:
    """Dense reward of this step.

    Args:
      m: the episode's `mjx.Model`.
      d: the `mjx.Data` after the step.
      ts: the `TaskState` after `after_physics`.

    Returns:
      f32[].
    """

  def solved(self, m: Any, d: Any, ts: TaskState) -> jax.Array:
    """This step's solved flag.

    Args:
      m: the episode's `mjx.Model`.
      d: the `mjx.Data` after the step.
      ts: the `TaskState` after `after_physics`.

    Returns:
      bool[].
    """

  def success(self, ts: TaskState) -> jax.Array:
    """The suite's episode rule applied to the episode so far.

    Args:
      ts: the `TaskState` with this step's ``t`` and ``solved_count``.

    Returns:
      bool[].
    """


def env_config(task: JaxTask, timestep: float) -> ml_collections.ConfigDict:
  """The MJX env settings every task starts from (mujoco_playground's ``default_config()``).

  Args:
    task: the task core (its horizon and frame skip).
    timestep: the scene's physics timestep (s).

  Returns:
    ``ctrl_dt`` / ``sim_dt`` (s, informative: the scene sets them), ``episode_length`` (env
    steps; a truncation, not a terminal), ``impl`` ("jax" | "warp", for ``mjx.put_model``),
    ``compile_mode`` ("fast_compile" | "xla_default", `vipro_jax.envs.mjx.compile`),
    ``iterations`` / ``ls_iterations`` (0 = the scene's own solver caps).
  """
  return ml_collections.ConfigDict(
    dict(
      ctrl_dt=float(timestep) * int(task.frame_skip),
      sim_dt=float(timestep),
      episode_length=int(task.horizon),
      impl="jax",
      compile_mode="fast_compile",
      iterations=0,
      ls_iterations=0,
    )
  )


def jax_task_available(suite: str) -> bool:
  """Whether `suite`'s JAX task core can be imported here (False for unknown suites).

  Args:
    suite: a suite name.

  Returns:
    True when `make_jax_task` can build its tasks.
  """
  try:
    suites.suite_info(suite).load_jax_factory()
  except (ValueError, ImportError):
    return False
  return True


def make_jax_task(suite: str, task: str, **kw) -> JaxTask:
  """Builds the `JaxTask` of (suite, task), importing the suite's JAX core by module name.

  Args:
    suite: a suite of `vipro_jax.envs.suites.SUITES`.
    task: one of the suite's tasks.
    **kw: passed to the suite's class.

  Returns:
    The task core. Raises ValueError for an unknown suite or task, ImportError naming the
    missing module when the suite's JAX core is not in this checkout.
  """
  info = suites.suite_info(suite)
  suites.check_task(suite, task)
  return info.load_jax_factory()(task, **kw)
