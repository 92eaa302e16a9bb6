"""MetaWorld task core + native batched backend against metaworld's own (unmodified) env."""

import copy
import os

import mujoco
import numpy as np
import pytest

import vipro_jax.envs as E
from vipro_jax.envs import experts, rendering
from vipro_jax.envs.metaworld import core as M

TASKS = M.TASKS


def _core_step(core, a):
  m, d = core.model, core.data
  core.set_action(m, d, a)
  mujoco.mj_step(m, d, nstep=core.frame_skip)
  core.post_step(m, d)


@pytest.mark.parametrize("task", TASKS)
def test_reset_and_steps_match_metaworld(task):
  """Same seed -> same start as metaworld's own env; same actions -> same obs/reward/success."""
  core = M.MetaWorldTask(task)
  ref = M.make_reference_env(task)
  starts = {}
  for seed in (3, 4):
    core.reset(core.model, core.data, seed)
    ref_obs = M.reference_reset(ref, seed)
    np.testing.assert_array_equal(core.raw_obs, ref_obs)
    np.testing.assert_array_equal(core.data.qpos, ref.data.qpos)
    starts[seed] = core.raw_obs.copy()
  # Re-randomised per seed (object and goal), reproducible.
  assert np.abs(starts[3][4:] - starts[4][4:]).max() > 1e-3
  core.reset(core.model, core.data, 3)
  np.testing.assert_array_equal(core.raw_obs, starts[3])
  M.reference_reset(ref, 3)
  rng = np.random.default_rng(0)
  for _ in range(25):
    a = rng.uniform(-2.0, 2.0, 4)  # out of range: both sides must clip to [-1, 1]
    _core_step(core, a)
    o, r, _, _, info = ref.step(np.clip(a, -1, 1))
    np.testing.assert_array_equal(core.raw_obs, o)
    assert core.reward(core.model, core.data) == pytest.approx(r, abs=0)
    assert core.solved(core.model, core.data) == bool(info["success"])
  p, s = core.observe(core.model, core.data)
  assert p.shape == (4,) and s.shape == (39,) and p.dtype == np.float32
  np.testing.assert_array_equal(p, s[:4])
  np.testing.assert_allclose(s[36:39], ref._target_pos, rtol=1e-6)  # goal observable
  core.close()
  ref.close()


@pytest.mark.parametrize("task", TASKS)
def test_expert_solves_and_success_matches_metaworld(task):
  """metaworld's expert solves the task in our env; replaying its actions in metaworld's own env
  gives the same per-step success flags."""
  env = E.make("metaworld", task, num_envs=1, render=False)
  ex = experts.make_expert("metaworld", task)
  seed = 11
  out = experts.rollout(env, ex, [seed], record_pixels=False)
  env.close()
  assert out["actions"].shape == (1, 500, 4)
  assert np.all(np.abs(out["actions"]) <= 1.0)
  assert bool(out["episode_success"][0]), f"expert failed {task} from seed {seed}"
  assert bool(out["success"][0, -1])
  ref = M.make_reference_env(task)
  M.reference_reset(ref, seed)
  flags = [bool(ref.step(a.astype(np.float64))[4]["success"]) for a in out["actions"][0]]
  np.testing.assert_array_equal(np.array(flags), out["success"][0])
  ref.close()


def test_batched_equals_sequential():
  """3 envs stepped together on 2 threads == each env alone (pixels included)."""
  seeds, n_steps = [5, 6, 7], 15
  rng = np.random.default_rng(1)
  acts = rng.uniform(-1.2, 1.2, (n_steps, 3, 4)).astype(np.float32)
  kw = dict(cameras=("top_cap2",), image_size=32)
  env = E.make("metaworld", "hammer", num_envs=3, num_threads=2, **kw)
  obs = env.reset(seeds)
  batched = [obs]
  for t in range(n_steps):
    obs, rew, done, info = env.step(acts[t])
    batched.append(obs)
  env.close()
  for i, s in enumerate(seeds):
    single = E.make("metaworld", "hammer", num_envs=1, **kw)
    o = single.reset([s])
    for t in range(n_steps + 1):
      if t:
        o, _, _, _ = single.step(acts[t - 1, i : i + 1])
      np.testing.assert_array_equal(o["state"][0], batched[t]["state"][i])
      np.testing.assert_array_equal(o["pixels"]["top_cap2"][0], batched[t]["pixels"]["top_cap2"][i])
    single.close()


def test_cameras_exist_render_nontrivial_and_r3m_orientation():
  env = E.make("metaworld", "drawer-open", num_envs=2, image_size=64)
  assert env.cameras == ("top_cap2", "left_cap2", "right_cap2")
  model = env.model
  for name, pos in M.CAMERA_POSITIONS.items():
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    assert cid >= 0
    np.testing.assert_allclose(model.cam_pos[cid], pos)
    assert model.cam_mode[cid] == mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
    assert model.body(model.cam_targetbodyid[cid]).name == "tablelink"
  assert model.vis.quality.offsamples == 0
  obs = env.reset([1, 2])
  pix = obs["pixels"]
  for c in env.cameras:
    assert pix[c].shape == (2, 64, 64, 3) and pix[c].dtype == np.uint8
    assert pix[c].std() > 10.0
  assert np.abs(pix["top_cap2"].astype(int) - pix["left_cap2"]).mean() > 10
  # Different seeds move the drawer -> different images.
  assert np.abs(pix["left_cap2"][0].astype(int) - pix["left_cap2"][1]).max() > 0
  # R3M's orientation: the raw GL buffer (bottom row first, what mujoco-py returned) flipped
  # vertically. Read the raw buffer with our own context and compare.
  d = env.datas[0]
  ctx_gl = mujoco.GLContext(64, 64)
  ctx_gl.make_current()
  try:
    scn = mujoco.MjvScene(model, maxgeom=10000)
    scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "left_cap2")
    mujoco.mjv_updateScene(model, d, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
    rect = mujoco.MjrRect(0, 0, 64, 64)
    mujoco.mjr_render(rect, scn, con)
    raw = np.empty((64, 64, 3), np.uint8)
    mujoco.mjr_readPixels(raw, None, rect, con)
    con.free()
  finally:
    ctx_gl.free()
  np.testing.assert_array_equal(pix["left_cap2"][0], raw[::-1])
  # Upright: the floor/table (bottom of the scene) is not at the top - the top rows of the
  # left view show the scene above the table, which differs from the flipped image.
  assert not np.array_equal(pix["left_cap2"][0], raw)
  env.close()


def test_render_false_and_done_at_horizon():
  env = E.make("metaworld", "button-press-topdown", num_envs=2, render=False)
  obs = env.reset([0, 1])
  assert "pixels" not in obs and obs["proprio"].shape == (2, 4) and obs["state"].shape == (2, 39)
  assert env.horizon == 500 and env.action_dim == 4 and env.proprio_dim == 4
  zeros = np.zeros((2, 4), np.float32)
  for t in range(500):
    obs, rew, done, info = env.step(zeros)
    assert rew.shape == (2,) and rew.dtype == np.float32
    assert bool(done.all()) == (t == 499)
  assert info["t"].tolist() == [500, 500]
  with pytest.raises(RuntimeError, match="horizon"):
    env.step(zeros)
  env.reset([0, 1])
  env.step(zeros)
  env.close()


def test_bad_inputs():
  with pytest.raises(ValueError, match="metaworld"):
    E.make("nosuch", "drawer-open")
  with pytest.raises(ValueError, match="drawer-open"):
    E.make("metaworld", "drawer-close")
  with pytest.raises(ValueError, match="top_cap2"):
    E.make("metaworld", "drawer-open", cameras=("corner9",))
  with pytest.raises(ValueError, match="native"):
    E.make("metaworld", "drawer-open", backend="warp")
  with pytest.raises(ValueError, match="kitchen"):
    E.list_tasks("kitchn")
  env = E.make("metaworld", "drawer-open", num_envs=2, render=False)
  with pytest.raises(RuntimeError, match="reset"):
    env.step(np.zeros((2, 4)))
  env.reset([0, 1])
  with pytest.raises(ValueError, match=r"\(num_envs=2, action_dim=4\)"):
    env.step(np.zeros((2, 3)))
  with pytest.raises(ValueError, match=r"\(num_envs=2, action_dim=4\)"):
    env.step(np.zeros(4))
  with pytest.raises(ValueError, match="NaN"):
    env.step(np.full((2, 4), np.nan))
  with pytest.raises(ValueError, match="seeds"):
    env.reset([0])
  # Out-of-range actions are clipped to [-1, 1]: same trajectory as the clipped action.
  env.reset([0, 0])
  o, _, _, _ = env.step(np.array([[5.0, -7.0, 3.0, 9.0], [1.0, -1.0, 1.0, 1.0]]))
  np.testing.assert_array_equal(o["state"][0], o["state"][1])
  env.close()


def test_registry_and_config():
  assert set(E.SUITES) == {"metaworld", "kitchen"}
  assert E.list_tasks("metaworld") == TASKS
  assert E.list_cameras("metaworld") == ("top_cap2", "left_cap2", "right_cap2")
  cfg = E.default_config("metaworld", "hammer")
  assert cfg.horizon == 500 and cfg.image_size == 256 and cfg.proprio_dim == 4
  assert E.SUITES["kitchen"].module == "vipro_jax.envs.kitchen.core"
  assert E.SUITES["kitchen"].factory == "KitchenTask"
  assert isinstance(M.MetaWorldTask("drawer-open"), E.TaskCore)


def test_gl_error_message_names_the_fix(monkeypatch):
  msg = rendering.GL_FIX.format(gl="egl", err="boom")
  assert "libegl1" in msg and "libosmesa6" in msg and "MUJOCO_GL" in msg

  def broken(*a, **k):
    raise RuntimeError("no EGL display")

  monkeypatch.setattr(rendering.mujoco, "Renderer", broken)
  monkeypatch.setattr(rendering, "_osmesa_renderer", broken)
  model = M.build_spec("drawer-open").compile()
  with pytest.raises(rendering.GLUnavailableError, match="libegl1.*libosmesa6"):
    rendering.make_renderer(model, 32)
  with pytest.raises(rendering.GLUnavailableError, match="no EGL display"):
    rendering.BatchRenderer(model, 32, ("top_cap2",))


def test_process_workers_equal_threads():
  """workers="processes" (one subprocess per core) gives exactly the thread backend's results."""
  seeds = [8, 9]
  acts = np.random.default_rng(2).uniform(-1, 1, (5, 2, 4)).astype(np.float32)
  out = {}
  for w in ("threads", "processes"):
    env = E.make(
      "metaworld",
      "bin-picking",
      num_envs=2,
      num_threads=2,
      workers=w,
      cameras=("right_cap2",),
      image_size=32,
    )
    obs = [env.reset(seeds)]
    for t in range(5):
      obs.append(env.step(acts[t])[0])
    env.close()
    out[w] = obs
  for a, b in zip(out["threads"], out["processes"]):
    np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(a["pixels"]["right_cap2"], b["pixels"]["right_cap2"])


def test_process_workers_leave_ctrl_c_to_the_parent():
  """A Ctrl-C reaches every process of the group: workers ignore it (no traceback of their own,
  no env lost mid-step); the parent's KeyboardInterrupt is what ends a run."""
  import signal

  env = E.make(
    "metaworld", "drawer-open", num_envs=2, num_threads=2, workers="processes", render=False
  )
  env.reset([1, 2])
  for p in env._procs:  # pylint: disable=protected-access
    os.kill(p.pid, signal.SIGINT)
  obs, _, _, _ = env.step(np.zeros((2, 4), np.float32))
  assert obs["state"].shape == (2, 39)
  assert all(p.is_alive() for p in env._procs)  # pylint: disable=protected-access
  env.close()


def test_simplified_visual_meshes_render_alike_and_leave_physics_alone():
  env = E.make("metaworld", "drawer-open", num_envs=1, render=False, seed=3)
  env.reset()
  model = env.model
  simple = copy.copy(model)
  faces = simple.mesh_face.copy()
  before, after = rendering.simplify_visual_meshes(simple, 0.008)
  assert 0 < after < 0.6 * before
  assert rendering.simplify_visual_meshes(simple, 0.008) == (after, after)  # idempotent
  colliding = {
    int(model.geom_dataid[g])
    for g in range(model.ngeom)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
    and (model.geom_contype[g] or model.geom_conaffinity[g])
  }
  assert colliding, "drawer-open has colliding meshes: the test would not check they are kept"
  for mid in colliding:  # meshes that collide keep every face
    a, n = model.mesh_faceadr[mid], model.mesh_facenum[mid]
    assert simple.mesh_facenum[mid] == n
    np.testing.assert_array_equal(simple.mesh_face[a : a + n], faces[a : a + n])
  # Physics: the same actions give the same trajectory bit for bit.
  d0, d1 = mujoco.MjData(model), mujoco.MjData(simple)
  d0.qpos[:] = d1.qpos[:] = env.datas[0].qpos
  rng = np.random.default_rng(0)
  for _ in range(30):
    d0.ctrl[:] = d1.ctrl[:] = rng.uniform(-1, 1, model.nu)
    mujoco.mj_step(model, d0)
    mujoco.mj_step(simple, d1)
  np.testing.assert_array_equal(d0.qpos, d1.qpos)
  # Rendering: at 64 px the picture barely changes (mean over pixels and channels < 1 level).
  images = []
  for m, d in ((model, d0), (simple, d1)):
    r = rendering.BatchRenderer(m, 64, ("top_cap2", "left_cap2"))
    images.append(r.render([d]))
    r.close()
  for cam in ("top_cap2", "left_cap2"):
    diff = np.abs(images[0][cam].astype(int) - images[1][cam].astype(int))
    assert 0 < diff.mean() < 1.0, (cam, diff.mean())
  with pytest.raises(ValueError, match="cell must be > 0"):
    rendering.simplify_visual_meshes(simple, 0.0)
