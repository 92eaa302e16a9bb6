"""Franka Kitchen task core (`KitchenTask`, a `vipro_jax.envs.base.TaskCore`): R3M's five kitchen
tasks on the installed gymnasium-robotics kitchen model; actions f32[9], proprio f32[9],
state f32[62].
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from typing import Any

import mujoco
import numpy as np

from vipro_jax.envs.base import TaskCore
from vipro_jax.envs.kitchen import scene
from vipro_jax.envs.mjx import scene as mjx_scene

SUITE = "kitchen"
HORIZON = 50
FRAME_SKIP = 40
TIMESTEP = 0.002
ACTION_DIM = 9
PROPRIO_DIM = 9
NUM_ROBOT_JOINTS = 9
MAX_JOINT_VELOCITY = 2.0  # rad/s (m/s fingers) at |action| = 1 (gymnasium-robotics act_rng)
SOLVE_TOLERANCE = 0.15  # x joint range (docs/protocol.md, Kitchen)
MIN_SOLVED_STEPS = 5  # episode succeeds when solved on MORE than this many steps
ROBOT_JOINT_NOISE = 0.1  # rad, uniform, on the 7 arm joints
DESK_OFFSET_CENTER = (0.2, -0.1)  # m, x y shift of the desk toward the robot's right-front (reach)
DESK_OFFSET_RANGE = (0.05, 0.05)  # m, half-width of the uniform x y shift
DESK_POS0 = (-0.1, 0.75, 0.0)  # m, the desk's pose in the shipped XML (body "desk")
REACH_WEIGHT = 0.5
# Arm start pose (7 joints, rad): a "ready" pose facing the kitchen, the rounded mean of the expert's
# five pre-grasp configurations. The model's keyframe pose (folded to the left) is NOT used: at the
# arm's joint-speed limit (about 0.87 rad/s: damping 100, force limit 87 Nm) unfolding from it takes
# 15-25 of the 50 steps. Fingers start open (0.04 m), objects at the keyframe values.
START_ARM_QPOS = (-0.48, -1.03, 0.8, -2.34, -0.09, 1.57, 0.79)
# Per-task exceptions to the ready pose. micro_open: the arm starts turned toward the microwave,
# the gripper 0.2 m in front of the handle (IK at the desk's centre pose; no start of 50 seeds
# touches the microwave). The handle sits low and far left (z 1.79 m, 0.75 m from the gripper in
# the ready pose); at the arm's joint-speed limit the move from the ready pose takes 18-23 of the
# 50 steps and the door then needs 30+ steps on its 0.49 m arc, so from the ready pose no
# controller of ours opened it in time (0/50, BUILD_NOTES.md).
START_ARM_QPOS_BY_TASK = {
  "micro_open": (-0.87, -0.77, 2.34, -2.62, 0.2, 1.61, 1.43),
}
START_FINGER_QPOS = (0.04, 0.04)

ROBOT_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8)) + (
  "robot:panda0_finger_joint1",
  "robot:panda0_finger_joint2",
)
TRACKED_JOINTS = (
  "knob_Joint_1",
  "knob_Joint_2",
  "knob_Joint_3",
  "knob_Joint_4",
  "light_switch",
  "slide_cabinet",
  "left_hinge_cabinet",
  "right_hinge_cabinet",
  "microwave",
)


@dataclasses.dataclass(frozen=True)
class KitchenTaskSpec:
  joint: str  # task joint (in TRACKED_JOINTS)
  goal: float  # goal value of the task joint
  handle_site: str  # site the robot has to reach (reward)


TASK_SPECS = {
  "knob1_on": KitchenTaskSpec("knob_Joint_1", -1.57, "knob1_site"),
  "light_on": KitchenTaskSpec("light_switch", -0.7, "light_site"),
  "sdoor_open": KitchenTaskSpec("slide_cabinet", 0.44, "slide_site"),
  "ldoor_open": KitchenTaskSpec("left_hinge_cabinet", -1.25, "hinge_site1"),
  "micro_open": KitchenTaskSpec("microwave", -1.25, "microhandle_site"),
}
TASKS = tuple(TASK_SPECS)

# Every task has its MJX scene recipe (`scene.MJX_RECIPES`).
mjx_scene.check_recipes(scene.MJX_RECIPES, TASKS, SUITE)

# name -> (position, look-at point), world frame (m). The desk's default pose puts the knobs at
# (-0.13, 0.64, 2.23), the hinge cabinet handles at y 0.58 z 2.6, the microwave handle at z 1.79.
CAMERA_POSES = {
  "left_cap2": ((-1.1, -0.55, 2.85), (-0.45, 0.55, 2.15)),
  "right_cap2": ((0.7, -0.6, 2.85), (-0.35, 0.55, 2.15)),
}
CAMERAS = tuple(CAMERA_POSES)
SHIPPED_CAMERAS = ("left_cap", "right_cap")
CAMERA_FOVY = 60.0


def kitchen_model_path() -> str:
  """Path of the installed gymnasium-robotics kitchen XML (found without importing the package).

  Returns:
    The XML path; ImportError saying what to install when the package is missing.
  """
  spec = importlib.util.find_spec("gymnasium_robotics")
  if spec is None or not spec.submodule_search_locations:
    raise ImportError(
      "kitchen: gymnasium-robotics is not installed (pip install "
      "gymnasium-robotics==1.4.2); its kitchen model is needed"
    )
  path = os.path.join(
    spec.submodule_search_locations[0],
    "envs",
    "assets",
    "kitchen_franka",
    "kitchen_assets",
    "kitchen_env_model.xml",
  )
  if not os.path.isfile(path):
    raise FileNotFoundError(
      f"kitchen: model XML not found at {path} (gymnasium-robotics 1.4.2 expected)"
    )
  return path


def lookat_quat(pos, target) -> np.ndarray:
  """Quaternion (w x y z) of a MuJoCo camera at `pos` looking at `target` with world z up.

  A MuJoCo camera looks along its -z axis with +y up: z = -(target - pos)/|.|, x = f x up.

  Args:
    pos: camera position f[3].
    target: look-at point f[3].

  Returns:
    f64[4] quaternion (w, x, y, z).
  """
  f = np.asarray(target, float) - np.asarray(pos, float)
  f /= np.linalg.norm(f)
  x = np.cross(f, [0.0, 0.0, 1.0])
  x /= np.linalg.norm(x)
  y = np.cross(x, f)
  mat = np.stack([x, y, -f], axis=1)  # columns = camera axes in world
  quat = np.zeros(4)
  mujoco.mju_mat2Quat(quat, mat.reshape(-1))
  return quat


def velocity_action_to_ctrl(robot_qpos, action, ctrl_low, ctrl_high, dt: float, xp=np):
  """D4RL / gymnasium-robotics velocity action -> position-actuator targets (pure; np or jnp).

  ctrl = clip(q + MAX_JOINT_VELOCITY * clip(a, -1, 1) * dt, ctrl_low, ctrl_high).

  Args:
    robot_qpos: f[..., 9] robot joint positions.
    action: f[..., 9].
    ctrl_low, ctrl_high: actuator ranges f[9].
    dt: control period (frame_skip x timestep).
    xp: ``numpy`` or ``jax.numpy``.

  Returns:
    ctrl f[..., 9].
  """
  a = xp.clip(action, -1.0, 1.0)
  return xp.clip(robot_qpos + MAX_JOINT_VELOCITY * a * dt, ctrl_low, ctrl_high)


def solved_from_qpos(tracked_q, goal, tolerance, xp=np):
  """Per-step solved flag: all |q - goal| <= tolerance (tolerance = 0.15 x range).

  Args:
    tracked_q: f[..., J] tracked joint values.
    goal: f[J] goals.
    tolerance: f[J].
    xp: ``numpy`` or ``jax.numpy``.

  Returns:
    bool[...].
  """
  return xp.all(xp.abs(tracked_q - goal) <= tolerance, axis=-1)


def episode_success_rule(solved_history) -> bool:
  """Kitchen episode success: solved on more than MIN_SOLVED_STEPS steps (docs/protocol.md).

  Args:
    solved_history: bool[T] per-step flags.

  Returns:
    The episode's success.
  """
  return bool(np.sum(np.asarray(solved_history, dtype=bool)) > MIN_SOLVED_STEPS)


class KitchenTask(TaskCore):
  """`TaskCore` of one kitchen task; each number below is a module constant.

  * Model: ``kitchen_env_model.xml`` of the installed gymnasium-robotics package (loaded with
    `mujoco.MjSpec.from_file`, never copied), timestep 0.002, plus the world-fixed cameras
    ``left_cap2`` / ``right_cap2`` (`CAMERA_POSES`; the shipped ``left_cap`` / ``right_cap`` stay
    available). The ``desk`` body is placed per episode through the model field ``body_pos``
    (`per_episode_model_fields`); it is not a mocap body because MJX would not carry a mocap body's
    children with it.
  * Geometry: `scene.adapt_geometry_for_mjx` by default on both backends; ``adapt_geometry=False`` keeps
    the shipped geometry (native only). That adapted model is the stock model; ``for_mjx=True``
    makes it the task's MJX scene (`scene.MJX_RECIPES`: only the contacts the task needs, solver 5 / 8).
  * Tasks (`TASKS`, task joint -> goal): knob1_on knob_Joint_1 -> -1.57, light_on light_switch ->
    -0.7, sdoor_open slide_cabinet -> 0.44, ldoor_open left_hinge_cabinet -> -1.25, micro_open
    microwave -> -1.25. The goal of every other tracked joint (`TRACKED_JOINTS`) is its keyframe
    value.
  * Solved (per step): every tracked joint within ``SOLVE_TOLERANCE`` (0.15) x its joint range of
    its goal. Episode success: solved on more than ``MIN_SOLVED_STEPS`` (5) steps.
  * Action: f32[9] joint velocities (7 arm + 2 fingers), clipped to [-1, 1], scaled by
    ``MAX_JOINT_VELOCITY`` and integrated into the position actuators:
    ``ctrl = clip(qpos[:9] + 2 * a * dt, ctrlrange)``, dt = 40 x 0.002 = 0.08 s
    (`velocity_action_to_ctrl`).
  * Horizon 50, frame skip 40. proprio = qpos[:9] f32[9]; state = [qpos (30), qvel (29), desk
    offset from its default pose (3)] f32[62].
  * Reset (deterministic in the seed): keyframe 0 for the objects; the arm at `START_ARM_QPOS`
    (micro_open: `START_ARM_QPOS_BY_TASK`), fingers open, + U(-ROBOT_JOINT_NOISE,
    +ROBOT_JOINT_NOISE) per arm joint (clipped to the joint ranges); the desk (and the kettle on
    it) shifted by DESK_OFFSET_CENTER (0.2, -0.1) m + U(-DESK_OFFSET_RANGE, +DESK_OFFSET_RANGE)
    (0.05 m) in x and y; zero velocities; ctrl = current robot qpos; then `mj_forward`.
  * Reward (dense): ``-|q_task - g_task| / range_task - 0.5 * ||p_grip - p_handle||`` (m), with
    p_grip the ``end_effector`` site and p_handle the task's handle site.

  Args:
    task: one of `TASKS`.
    adapt_geometry: apply `scene.adapt_geometry_for_mjx` (required for MJX).
    for_mjx: build the task's MJX scene (`scene.MJX_RECIPES`) by default, on the native backend too
      (``envs.make("kitchen", task, core_kwargs={"for_mjx": True})``).
  """

  suite = SUITE
  horizon = HORIZON
  action_dim = ACTION_DIM
  proprio_dim = PROPRIO_DIM
  frame_skip = FRAME_SKIP
  cameras = CAMERAS + SHIPPED_CAMERAS
  per_episode_model_fields = ("body_pos",)  # the desk's row

  def __init__(self, task: str, adapt_geometry: bool = True, for_mjx: bool = False):
    if task not in TASK_SPECS:
      raise ValueError(f"kitchen: unknown task {task!r}; valid tasks: {list(TASKS)}")
    if for_mjx and not adapt_geometry:
      raise ValueError(
        "kitchen: for_mjx=True needs the adapted geometry (KitchenTask(task, "
        "adapt_geometry=True)); MJX 3.11 cannot collide the shipped cylinders"
      )
    self.task = task
    self.spec = TASK_SPECS[task]
    self.adapt_geometry = adapt_geometry
    self.for_mjx = bool(for_mjx)
    self._bound_model = None

  # ---------------------------------------------------------------- model
  def build_spec(self, for_mjx: bool | None = None) -> mujoco.MjSpec:
    """See TaskCore.build_spec; the stock model is the adapted one (when ``adapt_geometry``).

    Args:
      for_mjx: the task's MJX scene: the stock (adapted) model plus `scene.MJX_RECIPES` applied by
        `mjx_scene.apply_recipe`; None uses the core's own ``for_mjx``. ValueError without
        ``adapt_geometry``.

    Returns:
      The `mujoco.MjSpec`.
    """
    for_mjx = self.for_mjx if for_mjx is None else bool(for_mjx)
    if for_mjx and not self.adapt_geometry:
      raise ValueError(
        "kitchen: for_mjx=True needs the adapted geometry (KitchenTask(task, "
        "adapt_geometry=True)); MJX 3.11 cannot collide the shipped cylinders"
      )
    spec = mujoco.MjSpec.from_file(kitchen_model_path())
    spec.option.timestep = TIMESTEP
    for name, (pos, target) in CAMERA_POSES.items():
      spec.worldbody.add_camera(
        name=name, pos=list(pos), quat=list(lookat_quat(pos, target)), fovy=CAMERA_FOVY
      )
    if self.adapt_geometry:
      scene.adapt_geometry_for_mjx(spec)
    if for_mjx:
      mjx_scene.apply_recipe(spec, scene.MJX_RECIPES[self.task])
    return spec

  def bind(self, model: mujoco.MjModel, data: Any = None) -> None:
    """Caches ids and the derived arrays (goal, tolerance) of a compiled model.

    A no-op when `model` is the model already bound.

    Args:
      model: a model compiled from `build_spec`; missing joints, robot joints not at qpos[:9] or
        no desk body under the world raise ValueError.
      data: unused.
    """
    del data
    if self._bound_model is model:
      return

    def jid(name):
      i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
      if i < 0:
        raise ValueError(f"kitchen: joint {name!r} not in the model")
      return i

    robot = [jid(n) for n in ROBOT_JOINTS]
    self.robot_qpos_adr = np.array([model.jnt_qposadr[j] for j in robot])
    if not np.array_equal(self.robot_qpos_adr, np.arange(NUM_ROBOT_JOINTS)):
      raise ValueError(f"kitchen: robot joints expected at qpos[:9], got {self.robot_qpos_adr}")
    self.robot_ranges = model.jnt_range[robot].copy()
    tracked = [jid(n) for n in TRACKED_JOINTS]
    self.tracked_qpos_adr = np.array([model.jnt_qposadr[j] for j in tracked])
    ranges = model.jnt_range[tracked]
    self.tracked_range = ranges[:, 1] - ranges[:, 0]
    self.tolerance = SOLVE_TOLERANCE * self.tracked_range
    self.init_qpos = model.key_qpos[0].copy()
    goal = self.init_qpos[self.tracked_qpos_adr].copy()
    self.task_index = TRACKED_JOINTS.index(self.spec.joint)
    goal[self.task_index] = self.spec.goal
    self.goal = goal
    self.ctrl_low = model.actuator_ctrlrange[:, 0].copy()
    self.ctrl_high = model.actuator_ctrlrange[:, 1].copy()
    self.desk_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "desk")
    if self.desk_body < 0 or model.body_parentid[self.desk_body] != 0:
      raise ValueError("kitchen: no desk body under the world body; build with build_spec()")
    # the XML's pose: reset moves the desk in the model, so the model's value is not the default
    self.desk_pos0 = np.asarray(DESK_POS0, float)
    kettle = jid("kettle")
    self.kettle_qpos_adr = int(model.jnt_qposadr[kettle])
    self.grip_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
    self.handle_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, self.spec.handle_site)
    self.dt = model.opt.timestep * FRAME_SKIP
    self._bound_model = model

  # ---------------------------------------------------------------- episode
  def reset(self, model, data, seed: int) -> None:
    """See TaskCore.reset; arm start + U(+-0.1 rad) noise; desk shifted in the model, kettle too."""
    self.bind(model)
    rng = np.random.default_rng(seed)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    qpos = self.init_qpos.copy()
    qpos[:7] = START_ARM_QPOS_BY_TASK.get(self.task, START_ARM_QPOS)
    qpos[7:9] = START_FINGER_QPOS
    qpos[:7] += rng.uniform(-ROBOT_JOINT_NOISE, ROBOT_JOINT_NOISE, size=7)
    qpos[:9] = np.clip(qpos[:9], self.robot_ranges[:, 0], self.robot_ranges[:, 1])
    offset = np.asarray(DESK_OFFSET_CENTER) + rng.uniform(-1.0, 1.0, 2) * np.asarray(
      DESK_OFFSET_RANGE
    )
    model.body_pos[self.desk_body] = self.desk_pos0 + np.array([offset[0], offset[1], 0.0])
    qpos[self.kettle_qpos_adr : self.kettle_qpos_adr + 2] += offset
    data.qpos[:] = qpos
    data.qvel[:] = 0.0
    data.act[:] = 0.0
    data.ctrl[:] = np.clip(qpos[:9], self.ctrl_low, self.ctrl_high)
    mujoco.mj_forward(model, data)

  def set_action(self, model, data, action) -> None:
    """See TaskCore.set_action; joint velocities f[9] -> clipped position ctrl.

    Raises ValueError when `action` is not of shape (9,) or has NaN/inf.
    """
    self.bind(model)
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
      raise ValueError(f"kitchen.set_action: action must have shape ({ACTION_DIM},), got {a.shape}")
    if not np.all(np.isfinite(a)):
      raise ValueError("kitchen.set_action: action contains NaN or inf")
    data.ctrl[:] = velocity_action_to_ctrl(data.qpos[:9], a, self.ctrl_low, self.ctrl_high, self.dt)

  def post_step(self, model, data) -> None:
    """See TaskCore.post_step (nothing to do in the kitchen)."""
    del model, data

  # ---------------------------------------------------------------- readouts
  def desk_offset(self, model, data) -> np.ndarray:
    """The desk's offset from its default position this episode (the last 3 of state).

    Args:
      model: the env's model (its ``body_pos`` holds this episode's desk position).
      data: unused.

    Returns:
      f64[3], metres.
    """
    self.bind(model)
    del data
    return np.asarray(model.body_pos[self.desk_body]) - self.desk_pos0

  def observe(self, model, data) -> tuple[np.ndarray, np.ndarray]:
    """See TaskCore.observe; proprio = qpos[:9], state = [qpos, qvel, desk offset f[3]]."""
    self.bind(model)
    proprio = np.asarray(data.qpos[:PROPRIO_DIM], dtype=np.float32).copy()
    state = np.concatenate([data.qpos, data.qvel, self.desk_offset(model, data)]).astype(np.float32)
    return proprio, state

  def tracked_qpos(self, model, data) -> np.ndarray:
    """The values of the tracked joints.

    Args:
      model: the env's model.
      data: its data.

    Returns:
      f64[len(TRACKED_JOINTS)], in `TRACKED_JOINTS` order.
    """
    self.bind(model)
    return np.asarray(data.qpos)[self.tracked_qpos_adr]

  def reward(self, model, data) -> float:
    """See TaskCore.reward; -|q - goal| / range of the task joint - 0.5 x gripper-handle distance."""
    self.bind(model)
    q = float(data.qpos[self.tracked_qpos_adr[self.task_index]])
    joint_term = abs(q - self.goal[self.task_index]) / self.tracked_range[self.task_index]
    reach = float(np.linalg.norm(data.site_xpos[self.grip_site] - data.site_xpos[self.handle_site]))
    return float(-joint_term - REACH_WEIGHT * reach)

  def solved(self, model, data) -> bool:
    """See TaskCore.solved; every tracked joint within 0.15 x its range of the goal."""
    return bool(solved_from_qpos(self.tracked_qpos(model, data), self.goal, self.tolerance))

  def episode_success(self, solved_history) -> bool:
    """See TaskCore.episode_success; solved on more than `MIN_SOLVED_STEPS` steps."""
    return episode_success_rule(solved_history)

  def get_task_state(self) -> Any:
    """See TaskCore.get_task_state; the kitchen keeps no Python-side state (returns None)."""
    return None

  def set_task_state(self, task_state: Any) -> None:
    """See TaskCore.set_task_state (nothing to restore)."""
    del task_state
