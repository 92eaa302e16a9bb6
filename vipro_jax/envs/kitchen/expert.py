"""Scripted expert for the five kitchen tasks (IK to a pre-grasp, then differential IK along the
handle's path): `make_kitchen_expert(task)`; ``expert.act(model, data) -> f32[9]`` in [-1, 1].
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Sequence

import mujoco
import numpy as np

from vipro_jax import verbosity
from vipro_jax.envs.kitchen import core as K

TCP_SITE = "end_effector"
TCP_OFFSET = 0.02  # m along the site's z: the grasp point sits between the finger pads


@dataclasses.dataclass(frozen=True)
class Stage:
  """One grasp-and-drive stage. Vectors are in the handle site's frame when `site_frame` (the frame
  moves with the articulation), else in the world frame."""

  body: str  # moving body of the task joint
  approach: tuple  # pre-grasp = grasp + pre_distance * approach
  tcp_z: tuple  # gripper pointing axis at grasp
  tcp_y: tuple  # finger-opening axis at grasp
  grasp_offset: tuple = (0.0, 0.0, 0.0)  # grasp point relative to the handle site
  pre_distance: float = 0.06
  target: float | None = None  # joint value to drive to (default: task goal)
  rot_follow: float = 1.0  # hand rotation per rad of hinge rotation
  rot_weight: float = 0.02  # orientation weight of the Cartesian steps
  max_joint_step: float = 0.25  # rad or m per env step in the drive phase
  drive_gain: float = 1.0  # position-error gain in the drive phase (pushing needs force)
  close: bool = True  # close the fingers on the handle before driving
  push: bool = False  # fingers closed from the start (push with them, no grasp)
  site_frame: bool = False
  ik_rot_weight: float = 1.0  # orientation weight of the pre-grasp IK
  orient: str = "y"  # "full" or "y" (only the finger axis is constrained)


_FRONT = dict(approach=(0.0, -1.0, 0.0), tcp_z=(0.0, 1.0, 0.0), tcp_y=(1.0, 0.0, 0.0))
PLANS = {
  # knob: push the left side of the handle bar's upper half with the closed fingers, opening axis
  # along the bar (thin pusher; the bar's top turns toward +x as the knob goes to -1.57);
  # light: push the lever tip from its right (approached from the right-front, so a lateral
  # error cannot put the lever between the weakly closed fingers)
  "knob1_on": Stage(
    body="knob 1",
    approach=(0.0, 0.0, 1.0),
    tcp_z=(0.0, 0.0, -1.0),
    tcp_y=(0.0, 1.0, 0.0),
    grasp_offset=(-0.04, 0.03, 0.03),
    target=-1.6,
    push=True,
    close=False,
    site_frame=True,
    rot_follow=0.0,
    rot_weight=0.1,
    max_joint_step=0.8,
    drive_gain=2.0,
  ),
  "light_on": Stage(
    body="lightswitchroot",
    approach=(0.6, -0.8, 0.0),
    tcp_z=(0.0, 1.0, 0.0),
    tcp_y=(1.0, 0.0, 0.0),
    grasp_offset=(0.035, -0.01, 0.0),
    target=-0.75,
    push=True,
    close=False,
    rot_follow=0.0,
    rot_weight=0.1,
    max_joint_step=0.4,
  ),
  "sdoor_open": Stage(body="slidelink", target=0.46, max_joint_step=0.08, **_FRONT),
  # hinged doors: pull the handle (friction grasp) along its arc
  "ldoor_open": Stage(
    body="hingeleftdoor", target=-1.35, rot_follow=0.5, pre_distance=0.15, **_FRONT
  ),
  # microwave: same pull; the hand turns 1.3x the door angle (the handle is a low bump near the
  # door's edge: the fingers keep it only while the hand leads the door slightly), orientation
  # weighted lightly so the wrist does not saturate (a sweep over rot_follow x rot_weight:
  # BUILD_NOTES.md). Alone it opens the door on 15 of 20 starts; planned over `VARIANTS`, 50 of 50.
  "micro_open": Stage(
    body="microdoorroot", target=-1.35, rot_follow=1.3, rot_weight=0.08, drive_gain=2.0, **_FRONT
  ),
}
# Controller variants the expert may plan over (overrides of the task's Stage, tried in this
# order): at reset it simulates each on a copy of the episode's MjData and follows the first whose
# simulated episode succeeds (the physics is deterministic, so the real episode then replays it),
# else the one ending nearest the goal. A shooting planner over a few controller settings: tasks
# absent here run their single Stage unplanned.
VARIANTS = {
  "micro_open": (
    dict(),
    dict(rot_weight=0.05, drive_gain=4.0),
    dict(rot_follow=1.5, rot_weight=0.05),
    dict(rot_follow=1.2, rot_weight=0.12),
    dict(rot_follow=1.4),
    dict(rot_follow=1.2),
    dict(rot_weight=0.12),
    dict(rot_follow=1.0, rot_weight=0.1),
  ),
}
PUSH_CLOSED = 0.008  # m: a push stage moves in only once the fingers are closed

# controller constants
MAX_POS_STEP = 0.08  # m of position error used per env step
MAX_ROT_STEP = 0.4  # rad of orientation error used per env step
DAMPING = 1e-2
LIMIT_MARGIN = 0.03  # rad
POSTURE_WEIGHT = 1e-3
GAIN = 2.0  # the position servos cover about half of a commanded step in one env step
PRE_TOL, INSERT_TOL = 0.12, 0.02  # rad (max joint error), m
PRE_MAX_STEPS, INSERT_MAX_STEPS, CLOSE_STEPS = 22, 6, 2


def _rotation(axis, angle) -> np.ndarray:
  quat = np.zeros(4)
  mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, float), float(angle))
  mat = np.zeros(9)
  mujoco.mju_quat2Mat(mat, quat)
  return mat.reshape(3, 3)


def _rot_error(r_cur, r_des) -> np.ndarray:
  """Axis-angle vector (world) of the rotation taking r_cur to r_des."""
  q_cur, q_des, q_err = np.zeros(4), np.zeros(4), np.zeros(4)
  mujoco.mju_mat2Quat(q_cur, r_cur.reshape(-1))
  mujoco.mju_mat2Quat(q_des, r_des.reshape(-1))
  neg = np.zeros(4)
  mujoco.mju_negQuat(neg, q_cur)
  mujoco.mju_mulQuat(q_err, q_des, neg)
  if q_err[0] < 0:
    q_err = -q_err
  v = np.zeros(3)
  mujoco.mju_quat2Vel(v, q_err, 1.0)
  return v


def _orient_error(r_cur, r_des, mode: str) -> np.ndarray:
  """Orientation error: "full" = axis-angle to r_des; "y" = only align the finger-opening (y) axes
  (rotation about that axis left free)."""
  if mode == "full":
    return _rot_error(r_cur, r_des)
  return np.cross(r_cur[:, 1], r_des[:, 1])


def _frame(tcp_z, tcp_y) -> np.ndarray:
  z = np.asarray(tcp_z, float)
  z /= np.linalg.norm(z)
  y = np.asarray(tcp_y, float)
  y = y - z * (y @ z)
  y /= np.linalg.norm(y)
  return np.stack([np.cross(y, z), y, z], axis=1)


# Arm configurations (7 joints) IK restarts from besides the current one: the keyframe family of
# poses the kitchen starts in, and "ready" poses facing forward, left and right.
IK_STARTS = (
  (0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.785),
  (-1.0, -0.3, 0.5, -2.0, 0.0, 1.8, 0.785),
  (-0.5, -1.0, 0.8, -2.3, 0.0, 1.5, 0.8),
  (-1.4, -0.8, 1.4, -2.3, 0.0, 1.8, 1.1),
  (0.5, -0.3, -0.5, -1.8, 0.0, 1.6, 0.785),
  (-0.6, 0.3, 0.0, -1.6, 0.0, 1.9, 0.785),
)


def solve_ik(
  model,
  data,
  scratch,
  site,
  site_body,
  pos,
  rot,
  rot_weight,
  q_starts,
  q_nom,
  iters=120,
  orient="full",
):
  """Best 7-joint configuration putting the grasp point at `pos` with orientation ~`rot`.

  Levenberg-Marquardt on [position error; rot_weight x orientation error] from each start in
  `q_starts` (kinematics only, on `scratch`, a spare MjData of the same model; joint limits by
  clipping). The best start minimises position error + 0.05 x rot_weight x orientation error +
  0.01 x joint travel from ``q_starts[0]``.

  Args:
    model: the kitchen `mujoco.MjModel`.
    data: its `mujoco.MjData` (qpos and mocap are copied into `scratch`; not written).
    scratch: a spare `mujoco.MjData` of `model`, overwritten.
    site: id of the end-effector site; the grasp point is `TCP_OFFSET` m along its z axis.
    site_body: id of the body carrying `site` (for the Jacobian).
    pos: f[3] target grasp point, metres (world frame).
    rot: f[3, 3] target orientation of the site frame.
    rot_weight: weight of the orientation error against the position error.
    q_starts: sequence of f[7] start configurations; the first is the current arm pose.
    q_nom: f[7] nominal configuration the damping pulls toward.
    iters: Levenberg-Marquardt iterations per start at most.
    orient: ``"full"`` (match `rot`) or ``"y"`` (align only the finger-opening axes).

  Returns:
    ``(q f64[7], position error m, orientation error rad)`` of the best start.
  """
  lo, hi = model.jnt_range[:7, 0] + 1e-3, model.jnt_range[:7, 1] - 1e-3
  w = np.array([1.0, 1.0, 1.0] + [rot_weight] * 3)
  jacp = np.zeros((3, model.nv))
  jacr = np.zeros((3, model.nv))
  best = None
  scratch.qpos[:] = data.qpos
  scratch.mocap_pos[:] = data.mocap_pos
  scratch.mocap_quat[:] = data.mocap_quat
  for q_start in q_starts:
    scratch.qpos[:7] = np.clip(q_start, lo, hi)
    for _ in range(iters):
      mujoco.mj_kinematics(model, scratch)
      mujoco.mj_comPos(model, scratch)
      r = scratch.site_xmat[site].reshape(3, 3)
      p = scratch.site_xpos[site] + TCP_OFFSET * r[:, 2]
      e = np.concatenate([pos - p, _orient_error(r, rot, orient)])
      cost = float(np.sum(w * e * e))
      if cost < 1e-7:
        break
      mujoco.mj_jac(model, scratch, jacp, jacr, p, site_body)
      jac = np.vstack([jacp[:, :7], jacr[:, :7]])
      dq = np.linalg.solve(
        jac.T @ (w[:, None] * jac) + (1e-3 + cost) * np.eye(7),
        jac.T @ (w * e) + 1e-3 * (q_nom - scratch.qpos[:7]),
      )
      scratch.qpos[:7] = np.clip(scratch.qpos[:7] + dq, lo, hi)
    mujoco.mj_kinematics(model, scratch)
    r = scratch.site_xmat[site].reshape(3, 3)
    p = scratch.site_xpos[site] + TCP_OFFSET * r[:, 2]
    ep, er = float(np.linalg.norm(pos - p)), float(np.linalg.norm(_orient_error(r, rot, orient)))
    # prefer the solution nearest the first start (the current arm pose): the arm's joint speed
    # (about 0.07 rad per env step) makes long joint-space moves eat the 50-step budget
    travel = float(np.max(np.abs(scratch.qpos[:7] - q_starts[0])))
    score = ep + 0.05 * rot_weight * er + 0.01 * travel
    if best is None or score < best[0]:
      best = (score, scratch.qpos[:7].copy(), ep, er)
  return best[1], best[2], best[3]


class KitchenExpert:
  """Phase-based expert for one kitchen task, reading the true state of the native MuJoCo model
  built by `vipro_jax.envs.kitchen.core.KitchenTask`.

  Use::

      expert.reset(model, data, seed)   # after KitchenTask.reset(model, data, seed)
      action = expert.act(model, data)  # f32[9] in [-1, 1], feed to KitchenTask.set_action

  Phases per task (`PLANS[task]`, one `Stage`): 0 reach the pre-grasp configuration (`solve_ik`
  once, for the point ``pre_distance`` m from the grasp point along the approach direction, then a
  joint-space move of every joint at once); 1 Cartesian move to the grasp point; 2 close the
  fingers (grasp stages); 3 drive: every step the target is the grasp point carried along the
  articulation's own motion (rotation about the hinge axis, translation for the slide) by
  ``min(|target - q|, max_joint_step)``; knob and light switch are pushed with closed fingers.
  The episode ends in phase 3.

  Planning (`VARIANTS`, micro_open only): at reset the expert simulates its Stage's variants on a
  copy of the episode's MjData and follows the first that succeeds (physics is deterministic).

  Cartesian steps: weighted damped least squares on the 6 x 7 Jacobian of the grasp point,
  ``dq = (J^T W J + (lambda + mu) I)^-1 (J^T W e + mu (q_pre - q))``, e = [position error (capped at
  MAX_POS_STEP), orientation error (capped)], W = diag(1, 1, 1, w, w, w); joints at a limit and
  pushed outward drop out. Action = GAIN x dq / (MAX_JOINT_VELOCITY x dt), scaled so that
  max |a| <= 1; fingers +1 open, -1 close. ``seed`` is accepted for interface symmetry (the
  controller is deterministic).
  """

  def __init__(self, task: str, plan: bool = True, stage: Stage | None = None):
    if task not in PLANS:
      raise ValueError(f"kitchen expert: unknown task {task!r}; valid tasks: {list(PLANS)}")
    self.task = task
    self.base_stage = stage or PLANS[task]
    self.stages = (self.base_stage,)
    self.variants = VARIANTS.get(task, ()) if plan else ()
    self.core = K.KitchenTask(task)
    self._model = None
    self.chosen_variant = None

  def _bind(self, model):
    if self._model is model:
      return
    self.core.bind(model)
    self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)
    self.site_body = int(model.site_bodyid[self.site])
    self.joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, self.core.spec.joint)
    self.qadr = int(model.jnt_qposadr[self.joint])
    self.hinge = model.jnt_type[self.joint] == mujoco.mjtJoint.mjJNT_HINGE
    self.handle = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, self.core.spec.handle_site)
    for st in self.stages:
      if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, st.body) < 0:
        raise ValueError(f"kitchen expert: body {st.body!r} not in the model")
    self.q_nom = model.key_qpos[0][:7].copy()
    self.dt = model.opt.timestep * K.FRAME_SKIP
    self.scratch = mujoco.MjData(model)
    self._model = model

  # ------------------------------------------------------------------ episode
  def reset(self, model, data, seed: int = 0) -> None:
    """Starts an episode: plans the stage (tasks with variants) and enters phase 0.

    Args:
      model: the kitchen `mujoco.MjModel`, after `KitchenTask.reset`.
      data: its `mujoco.MjData` at the episode start (read, not written).
      seed: unused (the controller is deterministic).
    """
    del seed  # deterministic controller
    self._bind(model)
    if self.variants:
      self.stages = (self._plan(model, data),)
    self.t = 0
    self._start_stage(model, data, 0)

  def _plan(self, model, data) -> Stage:
    """The first variant whose simulated episode (from a copy of `data`) succeeds, else the one
    ending nearest the goal; records its index in `chosen_variant`."""
    best = None
    sim = mujoco.MjData(model)
    for i, overrides in enumerate(self.variants):
      stage = dataclasses.replace(self.base_stage, **overrides)
      mujoco.mj_copyData(sim, model, data)
      success, _, q = run_episode(
        self.task, None, self.core, model, sim, KitchenExpert(self.task, plan=False, stage=stage)
      )
      err = abs(q - self.core.spec.goal)
      if success:
        self.chosen_variant = i
        return stage
      if best is None or err < best[0]:
        best = (err, i, stage)
    self.chosen_variant = best[1]
    return best[2]

  def _start_stage(self, model, data, k: int) -> None:
    st = self.plan = self.stages[k]
    self.stage = k
    self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, st.body)
    xpos, xmat = data.xpos[self.body], data.xmat[self.body].reshape(3, 3)
    frame = data.site_xmat[self.handle].reshape(3, 3) if st.site_frame else np.eye(3)
    grasp = data.site_xpos[self.handle] + frame @ np.asarray(st.grasp_offset, float)
    self.grasp_local = xmat.T @ (grasp - xpos)
    self.approach = frame @ np.asarray(st.approach, float)
    self.rot0 = _frame(frame @ np.asarray(st.tcp_z, float), frame @ np.asarray(st.tcp_y, float))
    self.q0 = float(data.qpos[self.qadr])
    self.target = self.core.spec.goal if st.target is None else st.target
    starts = [data.qpos[:7].copy()] + [np.asarray(q, float) for q in IK_STARTS]
    self.q_pre, self.ik_pos_err, self.ik_rot_err = solve_ik(
      model,
      data,
      self.scratch,
      self.site,
      self.site_body,
      grasp + st.pre_distance * self.approach,
      self.rot0,
      st.ik_rot_weight,
      starts,
      data.qpos[:7].copy(),
      orient=st.orient,
    )
    self.phase = 0
    self.phase_steps = 0

  def _grasp_world(self, data) -> np.ndarray:
    return data.xpos[self.body] + data.xmat[self.body].reshape(3, 3) @ self.grasp_local

  def _tcp(self, data):
    r = data.site_xmat[self.site].reshape(3, 3)
    return data.site_xpos[self.site] + TCP_OFFSET * r[:, 2], r

  def _cartesian_targets(self, model, data):
    """(position, rotation, gripper) targets of phases 1-3; advances phases."""
    st = self.plan
    grasp = self._grasp_world(data)
    q = float(data.qpos[self.qadr])
    tcp, _ = self._tcp(data)
    axis = data.xaxis[self.joint]
    rot_now = _rotation(axis, st.rot_follow * (q - self.q0)) if self.hinge else np.eye(3)
    open_grip = -1.0 if st.push else 1.0
    if self.phase == 1:
      if np.linalg.norm(grasp - tcp) < INSERT_TOL or self.phase_steps >= INSERT_MAX_STEPS:
        self.phase, self.phase_steps = (2 if st.close else 3), 0
      return grasp, rot_now @ self.rot0, open_grip
    if self.phase == 2:
      if self.phase_steps >= CLOSE_STEPS:
        self.phase, self.phase_steps = 3, 0
      return grasp, rot_now @ self.rot0, -1.0
    # drive: carry the grasp point along the joint's motion
    delta = float(np.clip(self.target - q, -st.max_joint_step, st.max_joint_step))
    if self.hinge:
      anchor = data.xanchor[self.joint]
      pos = anchor + _rotation(axis, delta) @ (grasp - anchor)
      rot = _rotation(axis, st.rot_follow * (q + delta - self.q0)) @ self.rot0
    else:
      pos = grasp + delta * axis
      rot = self.rot0
    return pos, rot, (-1.0 if (st.close or st.push) else 1.0)

  def _joint_action(self, dq) -> np.ndarray:
    arm = GAIN * dq / (K.MAX_JOINT_VELOCITY * self.dt)
    peak = np.max(np.abs(arm))
    if peak > 1.0:  # scale uniformly: keeps the direction of the step
      arm = arm / peak
    return arm

  def act(self, model, data) -> np.ndarray:
    """This step's action from the true state (advances the phase machine).

    Args:
      model: the native `MjModel` of the episode.
      data: its `MjData`.

    Returns:
      f32[9] in [-1, 1] for `KitchenTask.set_action`.
    """
    self._bind(model)
    self.t += 1
    if self.phase == 0:
      dq = self.q_pre - data.qpos[:7]
      dq = np.where(np.abs(dq) < 0.01, 0.0, dq)
      self.phase_steps += 1
      closed = not self.plan.push or np.max(data.qpos[7:9]) < PUSH_CLOSED
      if (np.max(np.abs(dq)) < PRE_TOL and closed) or self.phase_steps >= PRE_MAX_STEPS:
        self.phase, self.phase_steps = 1, 0
      grip = -1.0 if self.plan.push else 1.0
      return np.concatenate([self._joint_action(dq), [grip, grip]]).astype(np.float32)
    pos_des, rot_des, grip = self._cartesian_targets(model, data)
    self.phase_steps += 1
    tcp, rot = self._tcp(data)
    e_pos = pos_des - tcp
    if self.phase == 3:
      e_pos = e_pos * self.plan.drive_gain
    n = np.linalg.norm(e_pos)
    if n > MAX_POS_STEP:
      e_pos *= MAX_POS_STEP / n
    e_rot = _orient_error(rot, rot_des, self.plan.orient)
    n = np.linalg.norm(e_rot)
    if n > MAX_ROT_STEP:
      e_rot *= MAX_ROT_STEP / n
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, jacr, tcp, self.site_body)
    jac = np.vstack([jacp[:, :7], jacr[:, :7]])
    w = np.array([1.0, 1.0, 1.0] + [self.plan.rot_weight] * 3)
    e = np.concatenate([e_pos, e_rot])
    q = data.qpos[:7]
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    free = np.ones(7, bool)
    for _ in range(2):  # joints at a limit and pushed outward drop out of the solve
      jf = jac * free[None, :]
      lhs = jf.T @ (w[:, None] * jf) + (DAMPING + POSTURE_WEIGHT) * np.eye(7)
      rhs = jf.T @ (w * e) + POSTURE_WEIGHT * (self.q_pre - q) * free
      dq = np.linalg.solve(lhs, rhs)
      blocked = ((q > hi - LIMIT_MARGIN) & (dq > 0)) | ((q < lo + LIMIT_MARGIN) & (dq < 0))
      if not np.any(blocked & free):
        break
      free &= ~blocked
    dq = dq * free
    return np.concatenate([self._joint_action(dq), [grip, grip]]).astype(np.float32)


def make_kitchen_expert(task: str) -> KitchenExpert:
  """A fresh expert (stateful within an episode: one per env).

  Args:
    task: a kitchen task name.

  Returns:
    A `KitchenExpert`; call ``reset(model, data, seed)`` at each episode start.
  """
  return KitchenExpert(task)


# ---------------------------------------------------------------------------- measurement
class KitchenBatchExpert:
  """Batches the per-env kitchen controller (`make_kitchen_expert`) over a native
  BatchedEnv: it reads each env's TRUE state from the env's (model, data) pairs."""

  def __init__(self, task: str, env: Any):
    if env is None or not hasattr(env, "datas"):
      raise ValueError(
        "the kitchen expert reads the true state: pass the native BatchedEnv it "
        "drives (make_expert('kitchen', task, env=env), backend='native')"
      )
    self.task = task
    self.env = env
    self.experts = [make_kitchen_expert(task) for _ in range(env.num_envs)]

  def reset(self, obs: dict[str, Any]) -> None:
    """See Expert.reset; resets each env's controller from the env's true state (`obs` unused)."""
    del obs
    seeds = getattr(self.env, "last_seeds", [0] * self.env.num_envs)
    for ex, m, d, s in zip(self.experts, self.env.models, self.env.datas, seeds):
      ex.reset(m, d, s)

  def __call__(self, obs: dict[str, Any]) -> np.ndarray:
    del obs
    acts = [ex.act(m, d) for ex, m, d in zip(self.experts, self.env.models, self.env.datas)]
    return np.clip(np.stack(acts).astype(np.float32), -1.0, 1.0)


def run_episode(
  task: str,
  seed: int | None,
  core: K.KitchenTask | None = None,
  model=None,
  data=None,
  expert: KitchenExpert | None = None,
):
  """One native episode of the expert.

  Args:
    task: a kitchen task name.
    seed: reset seed; None starts from `data` as given (no `core.reset`; the planner's rollouts).
    core, model, data, expert: reused when given, built otherwise.

  Returns:
    ``(success, solved bool[T], final task-joint q)``.
  """
  core = core or K.KitchenTask(task)
  if model is None:
    model = core.build_spec().compile()
    data = mujoco.MjData(model)
  expert = expert or make_kitchen_expert(task)
  if seed is not None:
    core.reset(model, data, seed)
  expert.reset(model, data, 0 if seed is None else seed)
  solved = np.zeros(core.horizon, bool)
  for t in range(core.horizon):
    core.set_action(model, data, expert.act(model, data))
    mujoco.mj_step(model, data, nstep=core.frame_skip)
    core.post_step(model, data)
    solved[t] = core.solved(model, data)
  q = float(data.qpos[core.tracked_qpos_adr[core.task_index]])
  return core.episode_success(solved), solved, q


def evaluate(task: str, episodes: int, seed0: int = 0, progress: bool = True):
  """Success rate of the expert on `episodes` randomised starts.

  Args:
    task: a kitchen task name.
    episodes: number of episodes, seeds ``seed0 .. seed0 + episodes - 1``.
    seed0: first seed.
    progress: show a progress bar.

  Returns:
    ``{"task", "episodes", "success_rate", "failed_seeds", "final_q"}``.
  """
  core = K.KitchenTask(task)
  model = core.build_spec().compile()
  data = mujoco.MjData(model)
  expert = make_kitchen_expert(task)
  seeds = range(seed0, seed0 + episodes)
  if progress:
    import tqdm

    seeds = tqdm.tqdm(seeds, desc=f"kitchen expert {task}", leave=False)
  results = [run_episode(task, s, core, model, data, expert) for s in seeds]
  return {
    "task": task,
    "episodes": episodes,
    "success_rate": float(np.mean([r[0] for r in results])),
    "failed_seeds": [seed0 + i for i, r in enumerate(results) if not r[0]],
    "final_q": [round(r[2], 3) for r in results],
  }


def main(argv: Sequence[str]) -> None:
  """Prints the expert's success rate per kitchen task over ``--episodes`` seeded starts.

  Args:
    argv: absl's leftover arguments (unused).
  """
  verbosity.quiet()
  del argv
  tasks = K.TASKS if FLAGS.task == "all" else tuple(FLAGS.task.split(","))
  for task in tasks:
    t0 = time.time()
    res = evaluate(task, FLAGS.episodes, FLAGS.seed)
    print(
      f"{task}: success {res['success_rate']:.2f} over {FLAGS.episodes} starts "
      f"(seeds {FLAGS.seed}..{FLAGS.seed + FLAGS.episodes - 1}), failed seeds "
      f"{res['failed_seeds']}, {time.time() - t0:.1f} s",
      flush=True,
    )


if __name__ == "__main__":
  from absl import app, flags

  FLAGS = flags.FLAGS
  flags.DEFINE_string("task", "all", "kitchen task, comma list, or 'all'")
  flags.DEFINE_integer("episodes", 50, "randomised starts per task")
  flags.DEFINE_integer("seed", 0, "first seed")
  app.run(main)
