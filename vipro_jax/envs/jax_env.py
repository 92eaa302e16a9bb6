"""A pure-JAX environment over one `JaxTask`: `JaxEnv.reset(start) -> EnvState` and
`JaxEnv.step(state, action) -> EnvState`, jit/vmap/scan-able; `batched_rollout` scans N envs x T.
"""

from __future__ import annotations

import os
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax.envs.jax_task import BANK_DATA_FIELDS, JaxTask, TaskState

# Physics fields a bank may carry besides BANK_DATA_FIELDS (the solver's warm start, the clock).
OPTIONAL_DATA_FIELDS = ("qacc_warmstart", "time")


@flax.struct.dataclass
class EnvState:
  """State of one env (batch it with vmap)."""

  data: Any  # mjx.Data
  task: TaskState
  fields: dict  # per-episode model fields {name: array}
  obs: dict  # {"proprio": f32[P], "state": f32[S], ...}
  reward: jax.Array  # f32[]
  done: jax.Array  # bool[], True from the horizon on
  solved: jax.Array  # bool[], this step's flag
  success: jax.Array  # bool[], the suite's episode rule so far


def bank_row(bank: dict[str, Any], i) -> dict[str, Any]:
  """Row `i` (int or traced int) of a stacked start bank.

  Args:
    bank: ``{name: array[R, ...]}``.
    i: the row.

  Returns:
    ``{name: array[...]}``.
  """
  return jax.tree.map(lambda x: x[i], bank)


def bank_size(bank: dict[str, Any]) -> int:
  """Rows of a stacked start bank.

  Args:
    bank: ``{name: array[R, ...]}``.

  Returns:
    R; ValueError when the arrays disagree.
  """
  sizes = {int(np.shape(v)[0]) for v in bank.values()}
  if len(sizes) != 1:
    raise ValueError(f"start bank rows disagree: sizes {sorted(sizes)}")
  return sizes.pop()


class JaxEnv:
  """Pure-JAX env of one task.

  ``start`` is one row of the task's start bank (`bank_row`): its physics fields go into a
  template ``mjx.Data``, its ``model_fields`` travel in the state and are applied to the shared
  ``mjx.Model`` with ``replace`` at every step (so they vmap per env). One step follows the
  `JaxTask` order; ``done`` is True from the horizon on (terminal). ``solver_iterations`` /
  ``ls_iterations`` lower the constraint solver's iteration caps (cheap CPU smoke runs only;
  results then differ from the native model's).
  """

  def __init__(
    self,
    task: JaxTask,
    *,
    horizon: int | None = None,
    solver_iterations: int | None = None,
    ls_iterations: int | None = None,
  ):
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from mujoco import mjx  # pylint: disable=import-outside-toplevel

    self.task = task
    self.horizon = int(horizon or task.horizon)
    if self.horizon < 1:
      raise ValueError(f"{task.suite}/{task.task}: horizon must be >= 1, got {horizon}")
    mj = task.mj_model()
    if solver_iterations is not None:
      mj.opt.iterations = int(solver_iterations)
    if ls_iterations is not None:
      mj.opt.ls_iterations = int(ls_iterations)
    self.mj_model = mj
    try:
      self.mjx_model = mjx.put_model(mj)
    except NotImplementedError as e:
      raise NotImplementedError(
        f"MJX cannot load {task.suite}/{task.task} ({e}); its mj_model() must be MJX-adapted"
      ) from e
    self._data0 = mjx.make_data(mj)
    self.frame_skip = int(task.frame_skip)
    self.model_fields = tuple(task.model_fields)
    self._where = f"{task.suite}/{task.task} (jax)"

  # --- pieces ----------------------------------------------------------------------------------
  def model(self, fields: dict) -> Any:
    """The mjx.Model with one episode's model fields.

    Args:
      fields: ``{model field: array}`` (an `EnvState.fields`); empty gives the base model.

    Returns:
      The `mjx.Model`.
    """
    return self.mjx_model.replace(**fields) if fields else self.mjx_model

  def physics(self, m, d):
    """frame_skip calls of mjx.step (dtypes of the carry kept: mjx.step may widen ints).

    Args:
      m: the episode's `mjx.Model`.
      d: the `mjx.Data` after the action was written.

    Returns:
      The `mjx.Data` after the physics of one env step.
    """
    from mujoco import mjx  # pylint: disable=import-outside-toplevel

    def body(_, x):
      return jax.tree.map(lambda new, old: new.astype(old.dtype), mjx.step(m, x), x)

    return jax.lax.fori_loop(0, self.frame_skip, body, d)

  def check_action(self, action) -> jax.Array:
    """One env's action, shape-checked.

    Args:
      action: array-like of shape (action_dim,).

    Returns:
      f32[A]; raises ValueError on another shape.
    """
    action = jnp.asarray(action)
    if action.shape != (self.task.action_dim,):
      raise ValueError(
        f"{self._where}: action must have shape ({self.task.action_dim},) per env, got "
        f"{action.shape}"
      )
    return action.astype(jnp.float32)

  # --- API -------------------------------------------------------------------------------------
  def reset(self, start: dict[str, Any]) -> EnvState:
    """The env at bank row `start` (no physics is run: the row is the numpy core's reset).

    Args:
      start: one start-bank row ``{field: array}``; a missing `BANK_DATA_FIELDS` or model field
        raises ValueError.

    Returns:
      The `EnvState` with t = 0, reward 0 and done False.
    """
    missing = [k for k in BANK_DATA_FIELDS + self.model_fields if k not in start]
    if missing:
      raise ValueError(f"{self._where}: start bank row lacks {missing}")
    d0 = self._data0
    put = {}
    for k in BANK_DATA_FIELDS + OPTIONAL_DATA_FIELDS:
      if k in start:
        ref = getattr(d0, k)
        put[k] = jnp.asarray(start[k], ref.dtype).reshape(ref.shape)
    d = d0.replace(**put)
    fields = {k: jnp.asarray(start[k], getattr(self.mjx_model, k).dtype) for k in self.model_fields}
    m = self.model(fields)
    ts = self.task.init_state(m, d, start)
    ts = ts.replace(t=jnp.zeros((), jnp.int32), solved_count=jnp.zeros((), jnp.int32))
    obs = self.task.observe(m, d, ts)
    false = jnp.zeros((), bool)
    return EnvState(
      data=d,
      task=ts,
      fields=fields,
      obs=obs,
      reward=jnp.zeros((), jnp.float32),
      done=false,
      solved=false,
      success=jnp.asarray(self.task.success(ts), bool),
    )

  def step(self, state: EnvState, action) -> EnvState:
    """One env step (the JaxTask order); pure.

    Args:
      state: the current `EnvState` of one env (vmap for a batch).
      action: f32[A]; another shape raises ValueError.

    Returns:
      The next `EnvState` (done at the horizon; no auto-reset).
    """
    action = self.check_action(action)
    task = self.task
    m = self.model(state.fields)
    ts = state.task
    t0, count0 = ts.t, ts.solved_count
    d, ts = task.apply_action(m, state.data, ts, action)
    d = self.physics(m, d)
    d, ts = task.after_physics(m, d, ts)
    ts = ts.replace(t=t0 + 1)
    obs = task.observe(m, d, ts)
    reward = jnp.asarray(task.reward(m, d, ts), jnp.float32)
    solved = jnp.asarray(task.solved(m, d, ts), bool)
    ts = ts.replace(solved_count=count0 + solved.astype(jnp.int32))
    return EnvState(
      data=d,
      task=ts,
      fields=state.fields,
      obs=obs,
      reward=reward,
      done=ts.t >= self.horizon,
      solved=solved,
      success=jnp.asarray(task.success(ts), bool),
    )


def batched_rollout(env: JaxEnv):
  """jit((states [N], actions f32[T, N, A]) -> (states [N], {"reward", "done", "success"} [T, N])).

  T steps of N envs in one compiled `lax.scan` (no auto-reset: T should not pass the horizon).

  Args:
    env: the `JaxEnv`.

  Returns:
    The jitted ``run(states, actions)``.
  """

  def run(states: EnvState, actions: jax.Array):
    def body(s, a):
      s = jax.vmap(env.step)(s, a)
      return s, {"reward": s.reward, "done": s.done, "success": s.success}

    return jax.lax.scan(body, states, actions)

  return jax.jit(run)
