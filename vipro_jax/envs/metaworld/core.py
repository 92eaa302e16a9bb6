"""MetaWorld task core (`MetaWorldTask`, a `vipro_jax.envs.base.TaskCore`) on metaworld 3.0.0's own
v3 env classes: actions f32[4] in [-1, 1], proprio f32[4], state f32[39] (the goal-observable obs).
"""

from __future__ import annotations

import copy
import functools
from typing import Any

import mujoco
import numpy as np

from vipro_jax.envs.base import TaskCore
from vipro_jax.envs.metaworld import scene
from vipro_jax.envs.mjx import geometry as mjx_geometry
from vipro_jax.envs.mjx import scene as mjx_scene

TASKS = ("assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer")
# R3M's MetaWorld cameras (docs/protocol.md): name -> position; all targetbody "tablelink".
CAMERA_POSITIONS = {
  "top_cap2": (0.0, 0.9, 0.6),
  "left_cap2": (-0.5, 0.0, 0.4),
  "right_cap2": (0.3, 0.0, 0.5),
}
CAMERAS = tuple(CAMERA_POSITIONS)
CAMERA_TARGET_BODY = "tablelink"
HORIZON = 500
PROPRIO_DIM = 4
STATE_DIM = 39

# Every task has its MJX scene recipe (`scene.MJX_RECIPES`).
mjx_scene.check_recipes(scene.MJX_RECIPES, TASKS, "metaworld")


def env_class(task: str) -> type:
  """metaworld's own (unmodified) v3 env class of `task`.

  Args:
    task: one of `TASKS`.

  Returns:
    The class.
  """
  from metaworld.env_dict import ALL_V3_ENVIRONMENTS

  from vipro_jax.envs.metaworld import mujoco_compat

  mujoco_compat.patch_metaworld()
  if task not in TASKS:
    raise ValueError(f"unknown metaworld task {task!r}; valid tasks: {list(TASKS)}")
  return ALL_V3_ENVIRONMENTS[f"{task}-v3"]


def add_cameras(spec: mujoco.MjSpec) -> mujoco.MjSpec:
  """Adds R3M's three cameras to `spec` in place.

  ``top_cap2`` (pos 0 0.9 0.6), ``left_cap2`` (-0.5 0 0.4), ``right_cap2`` (0.3 0 0.5), all
  ``targetbody`` tracking ``tablelink``.

  Args:
    spec: a MetaWorld `mujoco.MjSpec`.

  Returns:
    The same spec.
  """
  names = {b.name for b in spec.bodies}
  if CAMERA_TARGET_BODY not in names:
    raise ValueError(f"metaworld model has no body {CAMERA_TARGET_BODY!r} to aim cameras at")
  for name, pos in CAMERA_POSITIONS.items():
    spec.worldbody.add_camera(
      name=name,
      pos=list(pos),
      mode=mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY,
      targetbody=CAMERA_TARGET_BODY,
    )
  return spec


def build_spec(task: str, for_mjx: bool = False) -> mujoco.MjSpec:
  """MjSpec of `task`'s model (metaworld's `model_name` XML) with R3M's cameras.

  Args:
    task: one of `TASKS`.
    for_mjx: the task's MJX scene: `scene.MJX_RECIPES` applied (`mjx_scene.apply_recipe`), then
      `vipro_jax.envs.mjx.geometry.adapt_for_mjx` on what still collides.

  Returns:
    The `mujoco.MjSpec`.
  """
  cls = env_class(task)
  # model_name is a property that only needs the class; evaluate it without constructing the env.
  path = cls.model_name.fget(None)
  spec = mujoco.MjSpec.from_file(path)
  add_cameras(spec)
  if for_mjx:
    mjx_scene.apply_recipe(spec, scene.MJX_RECIPES[task])
    mjx_geometry.adapt_for_mjx(spec)
  return spec


@functools.lru_cache(maxsize=None)
def _patched_class(task: str, for_mjx: bool) -> type:
  """Subclass of metaworld's env class whose model is compiled from our MjSpec."""
  base = env_class(task)

  def _initialize_simulation(self):
    model = build_spec(task, for_mjx).compile()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
    return model, mujoco.MjData(model)

  return type(
    f"{base.__name__}ViPro{'Mjx' if for_mjx else ''}",
    (base,),
    {"_initialize_simulation": _initialize_simulation},
  )


def configure_goal_observable(env) -> None:
  """metaworld's goal-observable setup, but with the rand vec re-drawn (seeded) at every reset.

  Args:
    env: a metaworld v3 env, configured in place.

  Returns:
    None.
  """
  env._partially_observable = False
  env.__dict__.pop("sawyer_observation_space", None)  # cached_property: recompute (39-d, goal)
  env._set_task_called = True
  env._freeze_rand_vec = False
  env.seeded_rand_vec = True


def make_reference_env(task: str):
  """An UNMODIFIED metaworld env (its own class and XML), configured like ours: the reference.

  Args:
    task: one of `TASKS`.

  Returns:
    The env.
  """
  env = env_class(task)()
  configure_goal_observable(env)
  return env


def reference_reset(env, seed: int) -> np.ndarray:
  """Seeds and resets a metaworld env the way `MetaWorldTask.reset` does.

  Args:
    env: a metaworld env (`make_reference_env`).
    seed: the episode seed.

  Returns:
    obs f64[39].
  """
  env.seed(int(seed))
  obs, _ = env.reset()
  return obs


class MetaWorldTask(TaskCore):
  """One MetaWorld v3 env as a `TaskCore`.

  * Tasks: assembly, bin-picking, button-press-topdown, drawer-open, hammer (``<task>-v3`` of
    `metaworld.env_dict.ALL_V3_ENVIRONMENTS`), goal-observable (obs[36:39] = goal), horizon 500,
    frame skip 5, action f[4] (xyz mocap delta x 1/100, gripper) clipped to [-1, 1].
  * Reset: object and goal positions re-drawn at every reset from the seed (``env.seed(seed);
    env.reset()`` with metaworld's seeded rand vec), equal to what an unmodified metaworld env
    seeded the same way produces (`reference_reset`).
  * Model: the env's own XML plus R3M's cameras (`add_cameras`); ``for_mjx=True`` applies
    `vipro_jax.envs.mjx.geometry.adapt_for_mjx`.
  * Step (as `SawyerXYZEnv.step`): `set_action` (mocap xyz delta + gripper ctrl), the backend's
    ``mj_step(nstep=5)``, `post_step` (rnePostConstraint, target sites, mj_forward, obs,
    metaworld's ``evaluate_state``). proprio = obs[:4] (hand xyz, gripper), state = obs f32[39],
    reward = metaworld's v3 reward, solved = ``info["success"]``; episode success = the flag at the
    last step.
  """

  suite = "metaworld"
  horizon = HORIZON
  action_dim = 4
  proprio_dim = PROPRIO_DIM
  state_dim = STATE_DIM
  frame_skip = 5
  cameras = CAMERAS
  # metaworld's reset_model moves the object / goal by writing model.body_pos and model.site_pos.
  per_episode_model_fields = ("body_pos", "body_quat", "site_pos", "site_quat")
  action_low = -1.0
  action_high = 1.0

  def __init__(self, task: str, for_mjx: bool = False):
    if task not in TASKS:
      raise ValueError(f"unknown metaworld task {task!r}; valid tasks: {list(TASKS)}")
    self.task = task
    self.for_mjx = bool(for_mjx)
    self.env = _patched_class(task, self.for_mjx)()
    configure_goal_observable(self.env)
    self.frame_skip = int(self.env.frame_skip)
    self.horizon = int(self.env.max_path_length)
    self._obs = None
    self._reward = 0.0
    self._info: dict[str, Any] = {}
    self._action = np.zeros(4)

  # --- model -----------------------------------------------------------------------------------
  def build_spec(self, for_mjx: bool | None = None) -> mujoco.MjSpec:
    """See TaskCore.build_spec; `for_mjx=None` uses the core's own ``for_mjx``."""
    return build_spec(self.task, self.for_mjx if for_mjx is None else for_mjx)

  @property
  def model(self) -> mujoco.MjModel:
    """Returns: the `mujoco.MjModel` the metaworld env currently reads (the bound one)."""
    return self.env.model

  @property
  def data(self) -> mujoco.MjData:
    """Returns: the `mujoco.MjData` the metaworld env currently reads and writes."""
    return self.env.data

  def bind(self, model, data) -> None:
    """Makes the metaworld env read/write the backend's (model, data).

    Also applies, in place on `model`, the one post-compile change metaworld's env makes to its
    model (`reset_mocap_welds`: the mocap weld's relpose); backends bind before copying the model
    to a device.

    Args:
      model: a compiled model of this task (same nq and nbody, else ValueError).
      data: its `mujoco.MjData`.
    """
    if model.nq != self.env.model.nq or model.nbody != self.env.model.nbody:
      raise ValueError(f"metaworld {self.task}: bound model differs from the task's model")
    self.env.model = model
    self.env.data = data
    self.env.reset_mocap_welds()

  def _check_bound(self, model, data) -> None:
    if self.env.data is not data:
      self.bind(model, data)

  # --- episode ---------------------------------------------------------------------------------
  def reset(self, model, data, seed: int) -> None:
    """See TaskCore.reset; ``env.seed(seed); env.reset()`` on the metaworld env (binds if needed)."""
    self._check_bound(model, data)
    obs = reference_reset(self.env, seed)
    self._obs = obs
    self._reward = 0.0
    self._info = {"success": False}
    self._action = np.zeros(4)

  def clip_action(self, action: np.ndarray) -> np.ndarray:
    """The action clipped to the action space ([-1, 1]).

    Args:
      action: array-like of 4 values (any shape that flattens to 4).

    Returns:
      f64[4]; raises ValueError when `action` does not have 4 values.
    """
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (4,):
      raise ValueError(f"metaworld {self.task}: action must have shape (4,), got {a.shape}")
    return np.clip(a, self.action_low, self.action_high)

  def set_action(self, model, data, action: np.ndarray) -> None:
    """See TaskCore.set_action; raises ValueError once the episode reached the horizon."""
    self._check_bound(model, data)
    env = self.env
    if env.curr_path_length >= env.max_path_length:
      raise ValueError(f"metaworld {self.task}: episode is over (horizon {self.horizon}); reset")
    a = self.clip_action(action)
    self._action = a
    env.set_xyz_action(a[:3])
    data.ctrl[:] = (a[-1], -a[-1])

  def post_step(self, model, data) -> None:
    """See TaskCore.post_step; computes obs, reward and info as `SawyerXYZEnv.step` does."""
    env = self.env
    mujoco.mj_rnePostConstraint(model, data)
    env.curr_path_length += 1
    for site in env._target_site_config:
      env._set_pos_site(*site)
    mujoco.mj_forward(model, data)
    obs = env._get_obs()
    obs = np.clip(obs, env.sawyer_observation_space.low, env.sawyer_observation_space.high)
    env._last_stable_obs = obs
    self._obs = obs
    self._reward, self._info = env.evaluate_state(obs, self._action)

  def observe(self, model, data) -> tuple[np.ndarray, np.ndarray]:
    """See TaskCore.observe; state f32[39] = the last reset/step obs, proprio = state[:4]."""
    del model, data
    s = np.asarray(self._obs, dtype=np.float32)
    return s[:PROPRIO_DIM].copy(), s

  def reward(self, model, data) -> float:
    """See TaskCore.reward; metaworld's v3 reward computed in `post_step` (0 after reset)."""
    return float(self._reward)

  def solved(self, model, data) -> bool:
    """See TaskCore.solved; metaworld's ``info["success"]`` from `post_step`."""
    return bool(self._info.get("success", False))

  @property
  def info(self) -> dict[str, Any]:
    """Returns: metaworld's ``evaluate_state`` info dict of the last step (the live dict)."""
    return self._info

  @property
  def raw_obs(self) -> np.ndarray:
    """Returns: the metaworld observation f64[39] of the current step (what its policies use)."""
    return self._obs

  def episode_success(self, solved_history: np.ndarray) -> bool:
    """See TaskCore.episode_success; the flag at the last step (False when empty)."""
    h = np.asarray(solved_history, dtype=bool).reshape(-1)
    return bool(h[-1]) if h.size else False

  # --- multiplexing (MJX backend) --------------------------------------------------------------
  _SKIP = frozenset(
    {
      "model",
      "data",
      "mujoco_renderer",
      "np_random",
      "_np_random",
      "action_space",
      "observation_space",
      "goal_space",
      "_random_reset_space",
      "sawyer_observation_space",
      "spec",
    }
  )

  def get_task_state(self) -> dict[str, Any]:
    """See TaskCore.get_task_state; copies of the env's scalar/array attributes plus the core's.

    Returns:
      A dict of deep copies: the metaworld env's array and scalar attributes (not model, data,
      spaces or RNGs) and ``"__core__"``: (obs, reward, info, last action).
    """
    st = {
      k: copy.deepcopy(v)
      for k, v in self.env.__dict__.items()
      if k not in self._SKIP and isinstance(v, (np.ndarray, float, int, bool, np.generic))
    }
    st["__core__"] = (
      copy.deepcopy(self._obs),
      float(self._reward),
      dict(self._info),
      self._action.copy(),
    )
    return st

  def set_task_state(self, task_state: dict[str, Any]) -> None:
    """See TaskCore.set_task_state.

    Args:
      task_state: a dict `get_task_state` returned.
    """
    st = dict(task_state)
    self._obs, self._reward, self._info, self._action = st.pop("__core__")
    for k, v in st.items():
      setattr(self.env, k, copy.deepcopy(v) if isinstance(v, np.ndarray) else v)

  def close(self) -> None:
    try:
      self.env.close()
    except Exception:  # pylint: disable=broad-except
      pass
