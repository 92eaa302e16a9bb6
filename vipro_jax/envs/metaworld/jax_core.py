"""MetaWorld v3 tasks as pure-JAX task cores (`MetaWorldJaxTask`, a
`vipro_jax.envs.jax_task.JaxTask`) with the numpy `vipro_jax.envs.metaworld.core.MetaWorldTask`
step, observation, reward and success.
"""

from __future__ import annotations

import copy
import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vipro_jax.envs.jax_task import TaskState, env_config
from vipro_jax.envs.metaworld import core as mw

TASKS = mw.TASKS
_OBS_OBJ_MAX_LEN = 14  # SawyerXYZEnv._obs_obj_max_len
_F32 = jnp.float32

# --- metaworld.utils.reward_utils, in jnp -----------------------------------------------------

_SIGMOIDS = ("gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear")
_SIGMOIDS += ("quadratic", "tanh_squared")


def _sigmoids(x: jax.Array, value_at_1: float, sigmoid: str) -> jax.Array:
  """reward_utils._sigmoids: maps x >= 0 to (0, 1], 1 at x = 0 and `value_at_1` at x = 1."""
  v = float(value_at_1)
  if sigmoid in ("cosine", "linear", "quadratic"):
    if not 0 <= v < 1:
      raise ValueError(f"`value_at_1` must be nonnegative and smaller than 1, got {v}.")
  elif sigmoid in _SIGMOIDS:
    if not 0 < v < 1:
      raise ValueError(f"`value_at_1` must be strictly between 0 and 1, got {v}.")
  else:
    raise ValueError(f"Unknown sigmoid type {sigmoid!r}; valid: {list(_SIGMOIDS)}")
  # Scales are computed in float64 on the host, as metaworld does, then cast.
  if sigmoid == "gaussian":
    scale = _F32(np.sqrt(-2 * np.log(v)))
    return jnp.exp(-0.5 * (x * scale) ** 2)
  if sigmoid == "hyperbolic":
    scale = _F32(np.arccosh(1 / v))
    return 1 / jnp.cosh(x * scale)
  if sigmoid == "long_tail":
    scale = _F32(np.sqrt(1 / v - 1))
    return 1 / ((x * scale) ** 2 + 1)
  if sigmoid == "reciprocal":
    scale = _F32(1 / v - 1)
    return 1 / (jnp.abs(x) * scale + 1)
  if sigmoid == "cosine":
    scaled = x * _F32(np.arccos(2 * v - 1) / np.pi)
    return jnp.where(jnp.abs(scaled) < 1, (1 + jnp.cos(jnp.pi * scaled)) / 2, 0.0)
  if sigmoid == "linear":
    scaled = x * _F32(1 - v)
    return jnp.where(jnp.abs(scaled) < 1, 1 - scaled, 0.0)
  if sigmoid == "quadratic":
    scaled = x * _F32(np.sqrt(1 - v))
    return jnp.where(jnp.abs(scaled) < 1, 1 - scaled**2, 0.0)
  scale = _F32(np.arctanh(np.sqrt(1 - v)))
  return 1 - jnp.tanh(x * scale) ** 2


def tolerance(
  x: Any,
  bounds: tuple[Any, Any] = (0.0, 0.0),
  margin: Any = 0.0,
  sigmoid: str = "gaussian",
  value_at_margin: float = 0.1,
) -> jax.Array:
  """reward_utils.tolerance: 1 inside [lower, upper], sigmoidal decay over `margin` outside.

  Args:
    x: the input (any shape).
    bounds: inclusive (lower, upper); python floats or arrays.
    margin: decay distance (may be traced); 0 gives a hard 0 outside the bounds.
    sigmoid, value_at_margin: the decay's shape and its value at `margin` (static).

  Returns:
    f32 array of x's shape. Unlike metaworld, a traced negative margin cannot raise; the
    tasks here only pass norms and absolute values.
  """
  lower, upper = bounds
  if isinstance(lower, (int, float)) and isinstance(upper, (int, float)) and lower > upper:
    raise ValueError("Lower bound must be <= upper bound.")
  if isinstance(margin, (int, float)) and margin < 0:
    raise ValueError(f"`margin` must be non-negative. Current value: {margin}")
  x = jnp.asarray(x, _F32)
  margin = jnp.asarray(margin, _F32)
  in_bounds = (lower <= x) & (x <= upper)
  safe_margin = jnp.where(margin == 0, 1.0, margin)
  dist = jnp.where(x < lower, lower - x, x - upper) / safe_margin
  outside = jnp.where(margin == 0, 0.0, _sigmoids(dist, value_at_margin, sigmoid))
  return jnp.where(in_bounds, 1.0, outside).astype(_F32)


def hamacher_product(a: Any, b: Any) -> jax.Array:
  """reward_utils.hamacher_product: a*b / (a + b - a*b), 0 when the denominator is 0.

  Args:
    a, b: values in [0, 1].

  Returns:
    The product (float32).
  """
  a = jnp.asarray(a, _F32)
  b = jnp.asarray(b, _F32)
  den = a + b - a * b
  return jnp.where(den > 0, a * b / jnp.where(den > 0, den, 1.0), 0.0)


def gripper_caging_reward(
  action: jax.Array,
  obj_pos: jax.Array,
  *,
  obj_init_pos: jax.Array,
  init_tcp: jax.Array,
  left_pad: jax.Array,
  right_pad: jax.Array,
  tcp: jax.Array,
  obj_radius: float,
  pad_success_thresh: float,
  object_reach_radius: float,
  xz_thresh: float,
  desired_gripper_effort: float = 1.0,
  high_density: bool = False,
  medium_density: bool = False,
) -> jax.Array:
  """SawyerXYZEnv._gripper_caging_reward with the env's state passed in (see metaworld).

  Args:
    action: f[4] (the gripper effort is action[-1]).
    obj_pos: f[3] object position.
    obj_init_pos, init_tcp: the episode's initial object and tool-centre positions.
    left_pad, right_pad, tcp: current finger-pad and tool-centre positions.
    obj_radius, pad_success_thresh, object_reach_radius, xz_thresh, desired_gripper_effort,
      high_density, medium_density: metaworld's per-task parameters of the same names.

  Returns:
    The caging reward in [0, 1].
  """
  if high_density and medium_density:
    raise ValueError("Can only be either high_density or medium_density")
  pad_y_lr = jnp.stack([left_pad[1], right_pad[1]])
  pad_to_obj_lr = jnp.abs(pad_y_lr - obj_pos[1])
  pad_to_objinit_lr = jnp.abs(pad_y_lr - obj_init_pos[1])
  caging_lr_margin = jnp.abs(pad_to_objinit_lr - pad_success_thresh)
  caging_lr = [
    tolerance(
      pad_to_obj_lr[i],
      bounds=(obj_radius, pad_success_thresh),
      margin=caging_lr_margin[i],
      sigmoid="long_tail",
    )
    for i in range(2)
  ]
  caging_y = hamacher_product(*caging_lr)
  xz = jnp.array([0, 2])
  caging_xz_margin = jnp.linalg.norm(obj_init_pos[xz] - init_tcp[xz]) - xz_thresh
  caging_xz = tolerance(
    jnp.linalg.norm(tcp[xz] - obj_pos[xz]),
    bounds=(0, xz_thresh),
    margin=caging_xz_margin,
    sigmoid="long_tail",
  )
  gripper_closed = jnp.minimum(jnp.maximum(0.0, action[-1]), desired_gripper_effort)
  gripper_closed = gripper_closed / desired_gripper_effort
  caging = hamacher_product(caging_y, caging_xz)
  gripping = jnp.where(caging > 0.97, gripper_closed, 0.0)
  caging_and_gripping = hamacher_product(caging, gripping)
  if high_density:
    caging_and_gripping = (caging_and_gripping + caging) / 2
  if medium_density:
    tcp_to_obj = jnp.linalg.norm(obj_pos - tcp)
    tcp_to_obj_init = jnp.linalg.norm(obj_init_pos - init_tcp)
    reach_margin = jnp.abs(tcp_to_obj_init - object_reach_radius)
    reach = tolerance(
      tcp_to_obj, bounds=(0, object_reach_radius), margin=reach_margin, sigmoid="long_tail"
    )
    caging_and_gripping = (caging_and_gripping + reach) / 2
  return caging_and_gripping


# --- the task core ------------------------------------------------------------------------------

# Per-episode scalars/vectors of metaworld's env object that the rewards read (bank -> extra).
_EXTRA_KEYS = ("init_tcp", "obj_init_pos", "obj_to_target_init", "target_to_obj_init")


class MetaWorldJaxTask:
  """One MetaWorld v3 task as pure jnp functions of (mjx.Model, mjx.Data, TaskState).

  The same env step as `MetaWorldTask` in float32 jnp: action f[4] clipped to [-1, 1] (mocap xyz
  delta x action_scale, clipped to the mocap box, mocap quat (1, 0, 1, 0); gripper ctrl (a, -a));
  kinematics recomputed after the physics; the 39-d observation is (current frame f[18], previous
  frame f[18], goal f[3]) clipped to the observation space; reward and success are metaworld
  3.0.0's v3 ``compute_reward`` / ``evaluate_state`` (reward_function_version "v2"), with
  `tolerance`, `hamacher_product` and `gripper_caging_reward` ported. ``start_bank(seeds)`` runs
  the numpy core's seeded reset on the MJX-adapted model, so bank row i is where
  ``reset(seeds[i])`` puts the env.
  """

  suite = "metaworld"
  action_dim = 4
  proprio_dim = mw.PROPRIO_DIM
  state_dim = mw.STATE_DIM
  # metaworld's reset moves objects and goals through these model fields (as the numpy core).
  model_fields = tuple(mw.MetaWorldTask.per_episode_model_fields)

  def __init__(self, task: str):
    if task not in TASKS:
      raise ValueError(f"unknown metaworld task {task!r}; valid tasks: {list(TASKS)}")
    self.task = task
    core = mw.MetaWorldTask(task, for_mjx=True)
    self._core = core  # host reference core: builds the start bank
    env = core.env
    # A copy before any reset: the base model (resets write object/goal poses into core.model).
    self._model = copy.copy(core.model)
    self._base_fields = {f: getattr(self._model, f).copy() for f in self.model_fields}
    self.horizon = int(core.horizon)
    self.frame_skip = int(core.frame_skip)
    self.cameras = mw.CAMERAS
    self.action_scale = float(env.action_scale)
    self.mocap_low = np.asarray(env.mocap_low, np.float32)
    self.mocap_high = np.asarray(env.mocap_high, np.float32)
    space = env.sawyer_observation_space
    self.obs_low = np.asarray(space.low, np.float32)
    self.obs_high = np.asarray(space.high, np.float32)
    self.target_radius = float(env.TARGET_RADIUS)
    self.max_dist = float(getattr(env, "maxDist", 0.0))  # drawer-open's opening distance
    m = self._model

    def body(name):
      return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))

    def site(name):
      return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name))

    self._ids = {
      "hand": body("hand"),
      "rightclaw": body("rightclaw"),
      "leftclaw": body("leftclaw"),
      "leftpad": body("leftpad"),
      "rightpad": body("rightpad"),
      "right_ee": site("rightEndEffector"),
      "left_ee": site("leftEndEffector"),
    }
    if task == "assembly":
      self._ids.update(nut8=site("RoundNut-8"), nut_body=body("RoundNut"), nut=site("RoundNut"))
    elif task == "bin-picking":
      self._ids.update(obj=body("obj"))
    elif task == "button-press-topdown":
      self._ids.update(button=body("button"))
    elif task == "drawer-open":
      self._ids.update(drawer_link=body("drawer_link"))
    elif task == "hammer":
      jid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "NailSlideJoint"))
      self._ids.update(
        hammer=body("hammer"), nail=body("nail_link"), nail_qpos=int(m.jnt_qposadr[jid])
      )
    bad = [k for k, v in self._ids.items() if v < 0]
    if bad:
      raise ValueError(f"metaworld {task}: model lacks {bad}")

  # --- host ------------------------------------------------------------------------------------
  def mj_model(self) -> mujoco.MjModel:
    """A fresh copy of the task's MJX scene (base object/goal poses, metaworld's mocap welds).

    Returns:
      A `mujoco.MjModel`, ``copy.copy`` of the scene (`metaworld.scene.MJX_RECIPES`).
    """
    return copy.copy(self._model)

  def default_config(self):
    """See JaxTask.default_config; MetaWorld's 500-step episodes, 12.5 ms control period."""
    return env_config(self, self._model.opt.timestep)

  def start_bank(self, seeds: Sequence[int]) -> dict[str, np.ndarray]:
    """The numpy core's seeded reset of every seed (on the adapted model), stacked.

    Args:
      seeds: one int per bank row.

    Returns:
      {field: array[len(seeds), ...]}: BANK_DATA_FIELDS, qacc_warmstart, time, the model fields,
      "obs" f32[39] (the reset observation), "goal" f32[3] and the reward's per-episode values.
    """
    if seeds is None:
      raise ValueError(f"metaworld {self.task}: start_bank needs seeds (got None)")
    seeds = [int(s) for s in np.asarray(seeds).reshape(-1)]
    if not seeds:
      raise ValueError(f"metaworld {self.task}: start_bank needs at least one seed")
    core = self._core
    rows = []
    for s in seeds:
      # Every row starts from the base model fields, as a freshly made env does.
      for f, v in self._base_fields.items():
        getattr(core.model, f)[:] = v
      core.reset(core.model, core.data, s)
      rows.append(self.snapshot(core))
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}

  def snapshot(self, core: mw.MetaWorldTask) -> dict[str, np.ndarray]:
    """The live state of a numpy core as one bank row (also used on mid-episode states).

    Args:
      core: a `MetaWorldTask` of this task, bound to its own model and data.

    Returns:
      ``{field: array}``, the keys of a `start_bank` row plus "curr" f32[18] (this frame),
      "last_action" f32[4], "t" int32 and "success" bool.
    """
    env, d, m = core.env, core.data, core.model
    row = {f: np.array(getattr(d, f), np.float32) for f in ("qpos", "qvel", "act", "ctrl")}
    row.update(
      mocap_pos=np.array(d.mocap_pos, np.float32),
      mocap_quat=np.array(d.mocap_quat, np.float32),
      qacc_warmstart=np.array(d.qacc_warmstart, np.float32),
      time=np.float32(d.time),
    )
    for f in self.model_fields:
      row[f] = np.array(getattr(m, f), np.float32)
    row["obs"] = np.asarray(core.raw_obs, np.float32)
    # The current frame unclipped (metaworld's _prev_obs after the last _get_obs).
    row["curr"] = np.asarray(env._prev_obs, np.float32)
    row["goal"] = np.asarray(env._target_pos, np.float32)
    row["init_tcp"] = np.asarray(env.init_tcp, np.float32)
    row["obj_init_pos"] = np.asarray(env.obj_init_pos, np.float32).reshape(-1)[:3]
    row["obj_to_target_init"] = np.float32(getattr(env, "_obj_to_target_init", 0.0) or 0.0)
    tti = getattr(env, "_target_to_obj_init", None)
    row["target_to_obj_init"] = np.float32(np.nan if tti is None else tti)
    row["last_action"] = np.asarray(getattr(core, "_action", np.zeros(4)), np.float32)
    row["t"] = np.int32(env.curr_path_length)
    row["success"] = np.bool_(core.solved(m, d))
    return row

  # --- pure jnp --------------------------------------------------------------------------------
  def init_state(self, m, d, start: dict[str, jax.Array]) -> TaskState:
    """See JaxTask.init_state; `start` may also be a `snapshot` row (mid-episode t, action)."""
    del m, d
    obs = jnp.asarray(start["obs"], _F32)
    extra = {k: jnp.asarray(start[k], _F32) for k in _EXTRA_KEYS}
    extra["curr"] = jnp.asarray(start.get("curr", obs[:18]), _F32)
    extra["prev"] = obs[18:36]
    extra["success"] = jnp.asarray(start.get("success", False), bool)
    return TaskState(
      t=jnp.asarray(start.get("t", 0), jnp.int32),
      solved_count=jnp.zeros((), jnp.int32),
      last_action=jnp.asarray(start.get("last_action", jnp.zeros(4)), _F32),
      goal=jnp.asarray(start["goal"], _F32),
      extra=extra,
    )

  def check_action(self, action: jax.Array) -> jax.Array:
    """One env's action, shape-checked.

    Args:
      action: array-like of shape (4,).

    Returns:
      f32[4]; raises ValueError on another shape.
    """
    action = jnp.asarray(action, _F32)
    if action.shape != (self.action_dim,):
      raise ValueError(
        f"metaworld {self.task}: action must have shape ({self.action_dim},), got {action.shape}"
      )
    return action

  def apply_action(self, m, d, ts: TaskState, action: jax.Array):
    """See JaxTask.apply_action; clip to [-1, 1], mocap xyz delta x `action_scale`, gripper."""
    del m
    a = jnp.clip(self.check_action(action), -1.0, 1.0)
    # SawyerXYZEnv.set_xyz_action: mocap delta, the first mocap body clipped to the mocap box.
    pos = d.mocap_pos + (a[:3] * self.action_scale)[None]
    pos = pos.at[0].set(jnp.clip(pos[0], self.mocap_low, self.mocap_high))
    quat = jnp.broadcast_to(jnp.array([1.0, 0.0, 1.0, 0.0], _F32), d.mocap_quat.shape)
    ctrl = jnp.stack([a[-1], -a[-1]]).astype(d.ctrl.dtype)
    d = d.replace(mocap_pos=pos.astype(d.mocap_pos.dtype), mocap_quat=quat, ctrl=ctrl)
    return d, ts.replace(last_action=a)

  def after_physics(self, m, d, ts: TaskState):
    """See JaxTask.after_physics; `mjx.kinematics` then `bookkeeping`."""
    from mujoco import mjx  # pylint: disable=import-outside-toplevel

    # The reference runs mj_forward after the physics; observations read positions only.
    return self.bookkeeping(m, mjx.kinematics(m, d), ts)

  def bookkeeping(self, m, d, ts: TaskState) -> tuple[Any, TaskState]:
    """after_physics without the kinematics (d must already hold positions of its qpos).

    Args:
      m: the episode's `mjx.Model`.
      d: the `mjx.Data` after the physics, positions computed.
      ts: the `TaskState` before this step.

    Returns:
      ``(d, ts)``: ts with the new frame, ``t + 1`` and this step's success flag in
      ``extra["success"]``.
    """
    extra = dict(ts.extra)
    extra["prev"] = extra["curr"]
    extra["curr"] = self.current_frame(d)
    if self.task == "bin-picking":
      # metaworld sets _target_to_obj_init at the first reward of the episode.
      ts1 = ts.replace(extra=extra)
      obj = self.observe(m, d, ts1)["state"][4:7]
      dist = jnp.linalg.norm(obj - ts.goal)
      tti = extra["target_to_obj_init"]
      extra["target_to_obj_init"] = jnp.where(jnp.isnan(tti), dist, tti)
    ts = ts.replace(t=ts.t + 1, extra=extra)
    _, success = self._reward_and_success(m, d, ts)
    extra = dict(ts.extra, success=success)
    return d, ts.replace(extra=extra)

  def current_frame(self, d) -> jax.Array:
    """SawyerXYZEnv._get_curr_obs_combined_no_goal: hand xyz, gripper opening, objects.

    Args:
      d: an `mjx.Data` with positions computed.

    Returns:
      f32[18]: hand xyz, gripper opening in [0, 1], the objects' (pos, quat), zero padded.
    """
    ids = self._ids
    hand = d.xpos[ids["hand"]]
    apart = jnp.linalg.norm(d.xpos[ids["rightclaw"]] - d.xpos[ids["leftclaw"]])
    grip = jnp.clip(apart / 0.1, 0.0, 1.0)
    objs = self._objects(d)
    pad = jnp.zeros(_OBS_OBJ_MAX_LEN - objs.shape[0], _F32)
    return jnp.concatenate([hand, grip[None], objs, pad]).astype(_F32)

  def _objects(self, d) -> jax.Array:
    """(pos, quat) of the task's objects, as each env's _get_pos_objects/_get_quat_objects."""
    ids, t = self._ids, self.task
    if t == "assembly":
      return jnp.concatenate([d.site_xpos[ids["nut8"]], d.xquat[ids["nut_body"]]])
    if t == "bin-picking":
      return jnp.concatenate([d.xpos[ids["obj"]], d.xquat[ids["obj"]]])
    if t == "button-press-topdown":
      pos = d.xpos[ids["button"]] + jnp.array([0.0, 0.0, 0.193], _F32)
      return jnp.concatenate([pos, d.xquat[ids["button"]]])
    if t == "drawer-open":
      pos = d.xpos[ids["drawer_link"]] + jnp.array([0.0, -0.16, 0.0], _F32)
      return jnp.concatenate([pos, d.xquat[ids["drawer_link"]]])
    h, n = ids["hammer"], ids["nail"]
    return jnp.concatenate([d.xpos[h], d.xquat[h], d.xpos[n], d.xquat[n]])

  def observe(self, m, d, ts: TaskState) -> dict[str, jax.Array]:
    """See JaxTask.observe; state f32[39] = clip([curr, prev, goal]), proprio = state[:4]."""
    del m, d
    obs = jnp.concatenate([ts.extra["curr"], ts.extra["prev"], ts.goal])
    obs = jnp.clip(obs, self.obs_low, self.obs_high).astype(_F32)
    return {"proprio": obs[: self.proprio_dim], "state": obs}

  def reward(self, m, d, ts: TaskState) -> jax.Array:
    """See JaxTask.reward; metaworld 3.0.0's v3 reward of the task."""
    return self._reward_and_success(m, d, ts)[0]

  def solved(self, m, d, ts: TaskState) -> jax.Array:
    """See JaxTask.solved; metaworld's ``info["success"]``."""
    return self._reward_and_success(m, d, ts)[1]

  def success(self, ts: TaskState) -> jax.Array:
    """See JaxTask.success; this step's flag (``ts.extra["success"]``)."""
    # MetaWorld's episode rule is the flag at the last step: the rule so far = this step's flag.
    return ts.extra["success"]

  # --- rewards (metaworld 3.0.0 v3, reward_function_version "v2") --------------------------------
  def _pads_tcp(self, d):
    ids = self._ids
    tcp = (d.site_xpos[ids["right_ee"]] + d.site_xpos[ids["left_ee"]]) / 2.0
    return d.xpos[ids["leftpad"]], d.xpos[ids["rightpad"]], tcp

  def _reward_and_success(self, m, d, ts: TaskState) -> tuple[jax.Array, jax.Array]:
    obs = self.observe(m, d, ts)["state"]
    fn = getattr(self, "_r_" + self.task.replace("-", "_"))
    r, s = fn(d, ts, obs)
    return jnp.asarray(r, _F32), jnp.asarray(s, bool)

  def _r_drawer_open(self, d, ts, obs):
    gripper, handle = obs[:3], obs[4:7]
    target = ts.goal
    handle_error = jnp.linalg.norm(handle - target)
    opening = tolerance(handle_error, bounds=(0, 0.02), margin=self.max_dist, sigmoid="long_tail")
    handle_pos_init = target + jnp.array([0.0, self.max_dist, 0.0], _F32)
    scale = jnp.array([3.0, 3.0, 1.0], _F32)
    gripper_error = (handle - gripper) * scale
    gripper_error_init = (handle_pos_init - ts.extra["init_tcp"]) * scale
    caging = tolerance(
      jnp.linalg.norm(gripper_error),
      bounds=(0, 0.01),
      margin=jnp.linalg.norm(gripper_error_init),
      sigmoid="long_tail",
    )
    reward = (caging + opening) * 5.0
    return reward, handle_error <= 0.03

  def _r_button_press_topdown(self, d, ts, obs):
    _, _, tcp = self._pads_tcp(d)
    obj = obs[4:7]
    tcp_to_obj = jnp.linalg.norm(obj - tcp)
    tcp_to_obj_init = jnp.linalg.norm(obj - ts.extra["init_tcp"])
    obj_to_target = jnp.abs(ts.goal[2] - obj[2])
    tcp_closed = 1 - obs[3]
    near_button = tolerance(
      tcp_to_obj, bounds=(0, 0.01), margin=tcp_to_obj_init, sigmoid="long_tail"
    )
    button_pressed = tolerance(
      obj_to_target,
      bounds=(0, 0.005),
      margin=ts.extra["obj_to_target_init"],
      sigmoid="long_tail",
    )
    reward = 5 * hamacher_product(tcp_closed, near_button)
    reward = reward + jnp.where(tcp_to_obj <= 0.03, 5 * button_pressed, 0.0)
    return reward, obj_to_target <= 0.024

  def _caging(self, d, ts, action, obj, **kw):
    left, right, tcp = self._pads_tcp(d)
    return gripper_caging_reward(
      action,
      obj,
      obj_init_pos=ts.extra["obj_init_pos"],
      init_tcp=ts.extra["init_tcp"],
      left_pad=left,
      right_pad=right,
      tcp=tcp,
      **kw,
    )

  def _r_bin_picking(self, d, ts, obs):
    hand, obj = obs[:3], obs[4:7]
    target = ts.goal
    target_to_obj = jnp.linalg.norm(obj - target)
    tti = ts.extra["target_to_obj_init"]
    tti = jnp.where(jnp.isnan(tti), target_to_obj, tti)
    in_place = tolerance(
      target_to_obj, bounds=(0, self.target_radius), margin=tti, sigmoid="long_tail"
    )
    threshold = 0.03
    obj_init = ts.extra["obj_init_pos"]
    radii = jnp.stack(
      [jnp.linalg.norm(hand[:2] - obj_init[:2]), jnp.linalg.norm(hand[:2] - target[:2])]
    )
    funnel = jnp.where(
      radii > threshold,
      0.02 * jnp.log(jnp.where(radii > threshold, radii - threshold, 1.0)) + 0.2,
      0.0,
    )
    floor = jnp.min(funnel)
    above_floor = jnp.where(
      hand[2] >= floor,
      1.0,
      tolerance(
        jnp.maximum(floor - hand[2], 0.0), bounds=(0.0, 0.01), margin=0.05, sigmoid="long_tail"
      ),
    )
    object_grasped = self._caging(
      d,
      ts,
      ts.last_action,
      obj,
      obj_radius=0.015,
      pad_success_thresh=0.05,
      object_reach_radius=0.01,
      xz_thresh=0.01,
      desired_gripper_effort=0.7,
      high_density=True,
    )
    reward = hamacher_product(object_grasped, in_place)
    near_object = jnp.linalg.norm(obj - hand) < 0.04
    pinched_without_obj = obs[3] < 0.43
    lifted = obj[2] - 0.02 > obj_init[2]
    grasp_success = near_object & lifted & ~pinched_without_obj
    reward = jnp.where(
      grasp_success, reward + 1.0 + 5.0 * hamacher_product(above_floor, in_place), reward
    )
    reward = jnp.where(target_to_obj < self.target_radius, 10.0, reward)
    return reward, target_to_obj <= 0.05

  @staticmethod
  def _reward_quat(obs, ideal):
    error = jnp.linalg.norm(obs[7:11] - jnp.array(ideal, _F32))
    return jnp.maximum(1.0 - error / 0.4, 0.0)

  def _r_hammer(self, d, ts, obs):
    hand, hammer = obs[:3], obs[4:7]
    hammer_head = hammer + jnp.array([0.16, 0.06, 0.0], _F32)
    threshold = 0.14 / 2.0  # SawyerHammerEnvV3.HAMMER_HANDLE_LENGTH / 2
    hammer_threshed = hammer.at[0].set(
      jnp.where(jnp.abs(hammer[0] - hand[0]) < threshold, hand[0], hammer[0])
    )
    reward_quat = self._reward_quat(obs, (1.0, 0.0, 0.0, 0.0))
    reward_grab = self._caging(
      d,
      ts,
      ts.last_action,
      hammer_threshed,
      object_reach_radius=0.01,
      obj_radius=0.015,
      pad_success_thresh=0.02,
      xz_thresh=0.01,
      high_density=True,
    )
    pos_error = ts.goal - hammer_head
    lifted = hammer_head[2] > 0.02
    in_place = 0.1 * lifted.astype(_F32) + 0.9 * tolerance(
      jnp.linalg.norm(pos_error), bounds=(0, 0.02), margin=0.2, sigmoid="long_tail"
    )
    reward = (2.0 * reward_grab + 6.0 * in_place) * reward_quat
    success = d.qpos[self._ids["nail_qpos"]] > 0.09
    reward = jnp.where(success & (reward > 5.0), 10.0, reward)
    return reward, success

  def _r_assembly(self, d, ts, obs):
    hand, wrench = obs[:3], obs[4:7]
    wrench_center = d.site_xpos[self._ids["nut"]]
    threshold = 0.02 / 2.0  # SawyerNutAssemblyEnvV3.WRENCH_HANDLE_LENGTH / 2
    wrench_threshed = wrench.at[0].set(
      jnp.where(jnp.abs(wrench[0] - hand[0]) < threshold, hand[0], wrench[0])
    )
    reward_quat = self._reward_quat(obs, (0.707, 0.0, 0.0, 0.707))
    reward_grab = self._caging(
      d,
      ts,
      ts.last_action,
      wrench_threshed,
      object_reach_radius=0.01,
      obj_radius=0.015,
      pad_success_thresh=0.02,
      xz_thresh=0.01,
      medium_density=True,
    )
    # SawyerNutAssemblyEnvV3._reward_pos: a funnel around the peg, widened once on it.
    pos_error = ts.goal - wrench_center
    radius = jnp.linalg.norm(pos_error[:2])
    aligned = radius < 0.02
    hooked = pos_error[2] > 0.0
    success = aligned & hooked
    thresh = jnp.where(success, 0.02, 0.01)
    safe = jnp.where(radius > thresh, radius - thresh, 1.0)
    target_height = jnp.where(radius > thresh, 0.02 * jnp.log(safe) + 0.2, 0.0)
    pos_error = pos_error.at[2].set(target_height - wrench_center[2])
    scale = jnp.array([1.0, 1.0, 3.0], _F32)
    lifted = (wrench_center[2] > 0.02) | (radius < thresh)
    in_place = 0.1 * lifted.astype(_F32) + 0.9 * tolerance(
      jnp.linalg.norm(pos_error * scale), bounds=(0, 0.02), margin=0.4, sigmoid="long_tail"
    )
    reward = (2.0 * reward_grab + 6.0 * in_place) * reward_quat
    reward = jnp.where(success, 10.0, reward)
    return reward, success


@functools.lru_cache(maxsize=None)
def cached_task(task: str) -> MetaWorldJaxTask:
  """One shared `MetaWorldJaxTask` per task and process (building one constructs a metaworld env).

  Args:
    task: a MetaWorld task.

  Returns:
    The cached task core.
  """
  return MetaWorldJaxTask(task)
