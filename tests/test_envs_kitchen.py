"""Kitchen task core (vipro_jax.envs.kitchen.core): goals, solved/success rule, action map, resets,
MJX adaptation. References are hand-computed from docs/protocol.md and the shipped XML's ranges."""

import mujoco
import numpy as np
import pytest

from vipro_jax.envs.kitchen import core as K

# joint ranges of the gymnasium-robotics 1.4.2 kitchen (docs/protocol.md), in TRACKED_JOINTS order
RANGES = {
  "knob_Joint_1": 1.57,
  "knob_Joint_2": 1.57,
  "knob_Joint_3": 1.57,
  "knob_Joint_4": 1.57,
  "light_switch": 0.7,
  "slide_cabinet": 0.44,
  "left_hinge_cabinet": 1.57,
  "right_hinge_cabinet": 1.57,
  "microwave": 2.094,
}
GOALS = {
  "knob1_on": ("knob_Joint_1", -1.57),
  "light_on": ("light_switch", -0.7),
  "sdoor_open": ("slide_cabinet", 0.44),
  "ldoor_open": ("left_hinge_cabinet", -1.25),
  "micro_open": ("microwave", -1.25),
}


@pytest.fixture(scope="module")
def built():
  core = K.KitchenTask("ldoor_open")
  model = core.build_spec().compile()
  return core, model, mujoco.MjData(model)


def _qadr(model, name):
  return model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]


def test_tasks_and_errors():
  assert K.TASKS == ("knob1_on", "light_on", "sdoor_open", "ldoor_open", "micro_open")
  with pytest.raises(ValueError, match="valid tasks"):
    K.KitchenTask("kettle_move")
  core = K.KitchenTask("light_on")
  assert (core.horizon, core.frame_skip, core.action_dim, core.proprio_dim) == (50, 40, 9, 9)
  assert {"left_cap2", "right_cap2"} <= set(core.cameras)
  with pytest.raises(ValueError, match="adapted geometry"):
    K.KitchenTask("light_on", adapt_geometry=False).build_spec(for_mjx=True)


def test_model_loaded_from_installed_package(built):
  core, model, _ = built
  assert "gymnasium_robotics" in K.kitchen_model_path()
  assert model.opt.timestep == pytest.approx(0.002)
  for cam in core.cameras:
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0
  desk = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "desk")
  # the desk is placed through the model (not a mocap body: MJX would not move its children)
  assert model.nmocap == 0 and core.per_episode_model_fields == ("body_pos",)
  fresh = K.KitchenTask("ldoor_open").build_spec().compile()
  np.testing.assert_array_equal(fresh.body_pos[desk], K.DESK_POS0)  # the XML's desk pose
  # ranges read from the model equal the published ones
  core.bind(model)
  np.testing.assert_allclose(core.tracked_range, [RANGES[j] for j in K.TRACKED_JOINTS], atol=1e-6)


@pytest.mark.parametrize("task", K.TASKS)
def test_goals(task, built):
  _, model, _ = built
  core = K.KitchenTask(task)
  core.bind(model)
  joint, value = GOALS[task]
  key = model.key_qpos[0]
  for i, name in enumerate(K.TRACKED_JOINTS):
    expected = value if name == joint else key[_qadr(model, name)]
    assert core.goal[i] == pytest.approx(expected), name
  np.testing.assert_allclose(core.tolerance, [0.15 * RANGES[j] for j in K.TRACKED_JOINTS])


def test_solved_rule_on_hand_set_states(built):
  core, model, data = built  # ldoor_open: left_hinge_cabinet -> -1.25, tol 0.2355
  core.reset(model, data, 0)
  adr = _qadr(model, "left_hinge_cabinet")
  assert not core.solved(model, data)
  for q, want in [
    (-1.25, True),
    (-1.25 + 0.235, True),
    (-1.25 - 0.235, True),
    (-1.25 + 0.237, False),
    (-0.9, False),
    (0.0, False),
  ]:
    data.qpos[adr] = q
    mujoco.mj_forward(model, data)
    assert core.solved(model, data) == want, q
  data.qpos[adr] = -1.25
  micro = _qadr(model, "microwave")  # an untouched joint moved beyond 0.15 x 2.094 = 0.314
  data.qpos[micro] = -0.32
  assert not core.solved(model, data)
  data.qpos[micro] = -0.31
  assert core.solved(model, data)


def test_episode_success_more_than_five():
  core = K.KitchenTask("light_on")
  h = np.zeros(50, bool)
  h[10:15] = True
  assert not core.episode_success(h)  # exactly 5 solved steps
  h[40] = True
  assert core.episode_success(h)  # 6, not contiguous
  assert not core.episode_success(np.zeros(50, bool))


def test_reset_determinism_and_observe(built):
  core, model, data = built
  core.reset(model, data, 7)
  desk = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "desk")
  q1, m1 = data.qpos.copy(), model.body_pos[desk].copy()
  proprio, state = core.observe(model, data)
  core.reset(model, data, 8)
  assert not np.allclose(data.qpos[:7], q1[:7])
  assert not np.allclose(model.body_pos[desk], m1)
  core.reset(model, data, 7)
  np.testing.assert_array_equal(data.qpos, q1)
  np.testing.assert_array_equal(model.body_pos[desk], m1)
  assert proprio.dtype == np.float32 and proprio.shape == (9,)
  np.testing.assert_allclose(proprio, q1[:9].astype(np.float32))
  assert state.shape == (model.nq + model.nv + 3,)
  off = m1 - np.asarray(K.DESK_POS0)
  np.testing.assert_allclose(state[-3:], off, atol=1e-6)
  lo = np.array(K.DESK_OFFSET_CENTER) - K.DESK_OFFSET_RANGE
  hi = np.array(K.DESK_OFFSET_CENTER) + K.DESK_OFFSET_RANGE
  assert np.all(off[:2] >= lo) and np.all(off[:2] <= hi) and off[2] == 0
  # the kettle moved with the desk; nothing in contact with the robot at the start
  kettle = _qadr(model, "kettle")
  np.testing.assert_allclose(
    data.qpos[kettle : kettle + 2] - model.key_qpos[0][kettle : kettle + 2], off[:2], atol=1e-9
  )
  # robot proprio stays the robot qpos after stepping
  core.set_action(model, data, np.full(9, 0.3))
  mujoco.mj_step(model, data, nstep=core.frame_skip)
  np.testing.assert_allclose(core.observe(model, data)[0], data.qpos[:9].astype(np.float32))


def test_action_mapping_and_clipping(built):
  core, model, data = built
  core.reset(model, data, 0)
  with pytest.raises(ValueError, match=r"shape \(9,\)"):
    core.set_action(model, data, np.zeros(8))
  a = np.array([0.5, -0.5, 0.1, 0.0, 1.0, -1.0, 0.25, 1.0, -1.0])
  core.set_action(model, data, a)
  expected = np.clip(
    data.qpos[:9] + 2.0 * a * 0.08, model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
  )
  np.testing.assert_allclose(data.ctrl, expected)
  ctrl = data.ctrl.copy()
  core.set_action(model, data, a * 7.0)  # out of range: clipped to [-1, 1] first
  np.testing.assert_allclose(
    data.ctrl,
    np.clip(
      data.qpos[:9] + 2.0 * np.clip(7 * a, -1, 1) * 0.08,
      model.actuator_ctrlrange[:, 0],
      model.actuator_ctrlrange[:, 1],
    ),
  )
  assert not np.allclose(ctrl[:7], data.ctrl[:7])
  import jax.numpy as jnp

  got = K.velocity_action_to_ctrl(
    jnp.asarray(data.qpos[:9]),
    jnp.asarray(a),
    model.actuator_ctrlrange[:, 0],
    model.actuator_ctrlrange[:, 1],
    0.08,
    xp=jnp,
  )
  np.testing.assert_allclose(np.asarray(got), expected, atol=1e-6)
  # positive velocity on joint 1 turns joint 1 positive (the map integrates into position servos)
  core.reset(model, data, 0)
  q0 = data.qpos[0]
  for _ in range(3):
    core.set_action(model, data, np.eye(9)[0])
    mujoco.mj_step(model, data, nstep=core.frame_skip)
  assert data.qpos[0] - q0 > 0.1


def test_reward_prefers_progress(built):
  core, model, data = built
  core.reset(model, data, 0)
  r0 = core.reward(model, data)
  data.qpos[_qadr(model, "left_hinge_cabinet")] = -1.0
  mujoco.mj_forward(model, data)
  assert core.reward(model, data) > r0


def test_mjx_adaptation_loads_and_keeps_native_physics():
  from mujoco import mjx

  spec = K.KitchenTask("micro_open").build_spec(for_mjx=True)
  kinds = {g.type for g in spec.geoms if g.contype or g.conaffinity}
  assert mujoco.mjtGeom.mjGEOM_CYLINDER not in kinds
  assert all(g.margin == 0 and g.gap == 0 for g in spec.geoms)
  adapted = spec.compile()
  original = K.KitchenTask("micro_open", adapt_geometry=False).build_spec().compile()
  with pytest.raises(NotImplementedError, match="CYLINDER"):
    mjx.put_model(original)
  mjx.put_model(adapted)  # loads
  assert (adapted.nq, adapted.nv, adapted.nu) == (original.nq, original.nv, original.nu)
  # same start, same actions: the arm moves the same in free space on both geometries
  rng = np.random.default_rng(0)
  actions = rng.uniform(-0.5, 0.5, (8, 9))
  finals = []
  for model in (adapted, original):
    core = K.KitchenTask("micro_open", adapt_geometry=model is adapted)
    data = mujoco.MjData(model)
    core.reset(model, data, 3)
    for a in actions:
      core.set_action(model, data, a)
      mujoco.mj_step(model, data, nstep=core.frame_skip)
    finals.append(data.qpos.copy())
  np.testing.assert_allclose(finals[0][:9], finals[1][:9], atol=2e-3)
  np.testing.assert_allclose(finals[0][9:23], finals[1][9:23], atol=2e-3)


def test_batched_renders_show_each_envs_desk_pose():
  """The desk pose is a per-env model field: in a batched native env every env renders its own
  kitchen, equal to a single env reset with the same seed."""
  import vipro_jax.envs as E

  seeds = [0, 5]
  kw = dict(cameras=["left_cap2"], image_size=64)
  env = E.make("kitchen", "sdoor_open", num_envs=2, **kw)
  px = env.reset(seeds)["pixels"]["left_cap2"].astype(int)
  env.close()
  assert np.abs(px[0] - px[1]).mean() > 1.0  # different desk poses, different images
  for i, s in enumerate(seeds):
    one = E.make("kitchen", "sdoor_open", num_envs=1, **kw)
    ref = one.reset([s])["pixels"]["left_cap2"][0].astype(int)
    one.close()
    assert np.abs(px[i] - ref).mean() < 0.5
