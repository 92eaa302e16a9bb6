"""JAX core of the five kitchen tasks (`JaxTask`): the numpy core's rules (`kitchen.KitchenTask`,
the reference) as pure jnp functions of (`mjx.Model`, `mjx.Data`, `TaskState`), float32,
vmappable; starts (and the per-episode desk pose, model field ``body_pos``) come from a host bank
built by `KitchenTask.reset`, so they equal the native backend's resets.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vipro_jax.envs.jax_task import BANK_DATA_FIELDS, TaskState, env_config
from vipro_jax.envs.kitchen import core as K

STATE_DIM = 62  # qpos (30) + qvel (29) + desk offset (3)
# Physics fields of a start (what `KitchenTask.reset` writes; everything else is derived).
START_FIELDS = BANK_DATA_FIELDS


class KitchenJaxTask:
  """`JaxTask` of one kitchen task; same rules and constants as `kitchen.KitchenTask`, on the
  task's MJX scene (`kitchen.scene.MJX_RECIPES`; ``scene=False``: the stock model).

  Step order (`vipro_jax.envs.jax_task`): `apply_action` -> frame_skip x mjx.step ->
  `after_physics` (counts the step) -> `observe` / `reward` / `solved`, the caller adds the flag to
  `solved_count` -> `success`. The desk pose is the per-episode model field ``body_pos`` (the
  caller gives every env its own `m.replace(body_pos=bank["body_pos"][i])`); everything else in
  the model is shared.
  """

  suite = K.SUITE
  horizon = K.HORIZON
  action_dim = K.ACTION_DIM
  proprio_dim = K.PROPRIO_DIM
  state_dim = STATE_DIM
  frame_skip = K.FRAME_SKIP
  model_fields: tuple[str, ...] = K.KitchenTask.per_episode_model_fields  # ("body_pos",)

  def __init__(self, task: str, scene: bool = True):
    self.core = K.KitchenTask(task)  # raises ValueError listing the valid tasks
    self.task = task
    # The task's MJX scene (`kitchen.scene.MJX_RECIPES`); scene=False keeps the stock (adapted) model,
    # for before/after measurements only (it compiles for many minutes on a CPU).
    self._model = self.core.build_spec(for_mjx=bool(scene)).compile()
    self._data = mujoco.MjData(self._model)
    c = self.core
    c.bind(self._model)
    # Static constants (numpy, closed over by the pure functions).
    self.tracked_qpos_adr = np.asarray(c.tracked_qpos_adr, np.int32)
    self.task_qpos_adr = int(c.tracked_qpos_adr[c.task_index])
    self.goal = np.asarray(c.goal, np.float32)
    self.tolerance = np.asarray(c.tolerance, np.float32)
    self.task_range = np.float32(c.tracked_range[c.task_index])
    self.ctrl_low = np.asarray(c.ctrl_low)
    self.ctrl_high = np.asarray(c.ctrl_high)
    self.dt = float(c.dt)
    self.grip_site = int(c.grip_site)
    self.handle_site = int(c.handle_site)
    self.desk_body = int(c.desk_body)
    self.desk_pos0 = np.asarray(c.desk_pos0, np.float32)

  # ---------------------------------------------------------------- host
  def mj_model(self) -> mujoco.MjModel:
    """The task's MJX scene (``KitchenTask(task, for_mjx=True)`` runs it natively).

    Returns:
      The task's `mujoco.MjModel` itself (not a copy; its ``body_pos`` holds the XML desk pose).
    """
    return self._model

  def default_config(self):
    """See JaxTask.default_config; the kitchen's episodes and control period."""
    return env_config(self, self._model.opt.timestep)

  def start_bank(self, seeds: Sequence[int]) -> dict[str, np.ndarray]:
    """Starts of the numpy core's seeded reset, one per seed (host).

    Args:
      seeds: ints; start i is `KitchenTask.reset(seeds[i])`.

    Returns:
      {field: f64[len(seeds), ...]} for `START_FIELDS` (data) and "body_pos" (the model field
      holding the desk's pose), plus "seed" int64[len(seeds)].
    """
    if seeds is None:
      raise ValueError(f"kitchen/{self.task}: start_bank needs a sequence of seeds, got None")
    seeds = [int(s) for s in np.asarray(seeds).reshape(-1)]
    if not seeds:
      raise ValueError(f"kitchen/{self.task}: start_bank needs at least one seed")
    m, d = self._model, self._data
    model_fields = {f: getattr(m, f).copy() for f in self.model_fields}
    rows = {f: [] for f in START_FIELDS + self.model_fields}
    for s in seeds:
      self.core.reset(m, d, s)  # writes the desk pose into m.body_pos
      for f in START_FIELDS:
        rows[f].append(np.array(getattr(d, f), np.float64))
      for f in self.model_fields:
        rows[f].append(np.array(getattr(m, f), np.float64))
    for f, v in model_fields.items():  # mj_model() keeps the XML's desk pose
      getattr(m, f)[:] = v
    bank = {f: np.stack(v) for f, v in rows.items()}
    bank["seed"] = np.asarray(seeds, np.int64)
    return bank

  # ---------------------------------------------------------------- pure jnp
  def init_state(self, m: Any, d: Any, start: dict[str, jax.Array]) -> TaskState:
    """See JaxTask.init_state; zero counters and action, the task's joint goals f32[9]."""
    del m, d, start
    return TaskState(
      t=jnp.zeros((), jnp.int32),
      solved_count=jnp.zeros((), jnp.int32),
      last_action=jnp.zeros((self.action_dim,), jnp.float32),
      goal=jnp.asarray(self.goal),
      extra={},
    )

  def apply_action(self, m: Any, d: Any, ts: TaskState, action: jax.Array):
    """Writes the position targets of a velocity action into `d.ctrl`.

    Args:
      m: this env's mjx.Model (unused).
      d: this env's mjx.Data.
      ts: this env's TaskState.
      action: f32[9] (one env; vmap over envs), clipped to [-1, 1], then mapped by
        `kitchen.velocity_action_to_ctrl` and clipped to the actuators' ctrlrange.

    Returns:
      (d with the new ctrl, ts with last_action = the clipped action).
    """
    del m
    action = jnp.asarray(action)
    if action.shape != (self.action_dim,):
      raise ValueError(
        f"kitchen/{self.task}: action must have shape ({self.action_dim},) per env (vmap over "
        f"envs), got {action.shape}"
      )
    dtype = d.qpos.dtype
    a = jnp.clip(action.astype(dtype), -1.0, 1.0)
    ctrl = K.velocity_action_to_ctrl(
      d.qpos[: K.NUM_ROBOT_JOINTS],
      a,
      jnp.asarray(self.ctrl_low, dtype),
      jnp.asarray(self.ctrl_high, dtype),
      self.dt,
      xp=jnp,
    )
    return d.replace(ctrl=ctrl.astype(d.ctrl.dtype)), ts.replace(last_action=a.astype(jnp.float32))

  def after_physics(self, m: Any, d: Any, ts: TaskState):
    """See JaxTask.after_physics; counts the step taken (``ts.t + 1``), `d` unchanged.

    The caller adds this step's `solved` flag to `ts.solved_count` (the `jax_task` step order).
    """
    del m
    return d, ts.replace(t=ts.t + 1)

  def observe(self, m: Any, d: Any, ts: TaskState) -> dict[str, jax.Array]:
    """See JaxTask.observe; {"proprio": qpos[:9] f32[9], "state": [qpos, qvel, desk offset] f32[62]}.

    The desk offset is read from this env's `m.body_pos`.
    """
    del ts
    desk = m.body_pos[self.desk_body].astype(jnp.float32) - self.desk_pos0
    state = jnp.concatenate(
      [d.qpos.astype(jnp.float32), d.qvel.astype(jnp.float32), desk.astype(jnp.float32)]
    )
    return {"proprio": d.qpos[: self.proprio_dim].astype(jnp.float32), "state": state}

  def reward(self, m: Any, d: Any, ts: TaskState) -> jax.Array:
    """See JaxTask.reward; -|q_task - g_task| / range_task - REACH_WEIGHT * ||p_grip - p_handle||."""
    del m
    q = d.qpos[self.task_qpos_adr].astype(jnp.float32)
    g = ts.goal[self.tracked_index]
    joint_term = jnp.abs(q - g) / self.task_range
    diff = (d.site_xpos[self.grip_site] - d.site_xpos[self.handle_site]).astype(jnp.float32)
    return -joint_term - jnp.float32(K.REACH_WEIGHT) * jnp.linalg.norm(diff)

  def solved(self, m: Any, d: Any, ts: TaskState) -> jax.Array:
    """See JaxTask.solved; every tracked joint within 0.15 x its range of its goal."""
    del m
    q = d.qpos[self.tracked_qpos_adr].astype(jnp.float32)
    return K.solved_from_qpos(q, ts.goal, jnp.asarray(self.tolerance), xp=jnp)

  def success(self, ts: TaskState) -> jax.Array:
    """See JaxTask.success; solved on more than `kitchen.MIN_SOLVED_STEPS` steps so far."""
    return ts.solved_count > K.MIN_SOLVED_STEPS

  @property
  def tracked_index(self) -> int:
    """Returns: the index of the task joint in `kitchen.TRACKED_JOINTS` (and `TaskState.goal`)."""
    return int(self.core.task_index)
