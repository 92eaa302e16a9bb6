"""MJX backend vs native MuJoCo on the same MJX scene, same starts and same actions; the scenes
against the stock models (the expert's success, its actions replayed on MJX).

On the task scenes an MJX step compiles in about half a minute on this CPU, so one short parity
run stays in the default suite; whole episodes of every task are slow
(`pytest tests/test_envs_mjx.py -m slow -q`).
"""

import mujoco
import numpy as np
import pytest

import vipro_jax.envs as E
from vipro_jax.envs import experts
from vipro_jax.envs.metaworld import core as M
from vipro_jax.envs.metaworld import scene as mw_scene
from vipro_jax.envs.mjx import scene as mjx_scene

# Tolerances from drawer-open / hammer (docs/measurements.md): MJX's convex-mesh collisions and
# solver differ from native MuJoCo at ~1e-5 per step; errors grow through contacts.
SHORT_ATOL = 1e-3  # state after a few steps
EPISODE_ATOL = 5e-2  # positions in the state over a whole expert episode


@pytest.mark.parametrize("task", ["assembly", "button-press-topdown", "hammer"])
def test_colliding_cylinders_become_prisms(task):
  """The MJX adaptation: colliding cylinders -> convex prisms of the same radius and half-height,
  body masses and inertias unchanged, visual cylinders untouched."""

  def colliding_cylinders(spec):
    return [
      g
      for g in spec.geoms
      if g.type == mujoco.mjtGeom.mjGEOM_CYLINDER and (g.contype or g.conaffinity)
    ]

  spec = M.build_spec(task, for_mjx=False)
  # The cylinders that still collide in the task's MJX scene are the ones made prisms.
  mjx_scene.apply_recipe(spec, mw_scene.MJX_RECIPES[task])
  cyl = colliding_cylinders(spec)
  assert len(cyl) > 0
  spec2 = M.build_spec(task, for_mjx=True)
  assert colliding_cylinders(spec2) == []
  a, b = spec.compile(), spec2.compile()
  np.testing.assert_allclose(b.body_mass, a.body_mass, rtol=1e-12)
  np.testing.assert_allclose(b.body_inertia, a.body_inertia, rtol=1e-12)
  # Each prism's vertices lie on the cylinder's rim: at hypot(radius, half-height) from its
  # centre (the compiler recentres and may rotate meshes; distances survive both).
  assert b.nmesh - a.nmesh == len(cyl)
  rims = []
  for i in range(a.nmesh, b.nmesh):
    adr, n = b.mesh_vertadr[i], b.mesh_vertnum[i]
    v = b.mesh_vert[adr : adr + n].astype(np.float64)
    d = np.linalg.norm(v - v.mean(0), axis=1)
    np.testing.assert_allclose(d, d[0], rtol=1e-5)
    rims.append(d[0])
  want = sorted(float(np.hypot(g.size[0], g.size[1])) for g in cyl)
  np.testing.assert_allclose(sorted(rims), want, rtol=1e-5)


def test_unadapted_hammer_is_rejected_by_mjx():
  from mujoco import mjx

  with pytest.raises(NotImplementedError, match="CYLINDER"):
    mjx.put_model(M.build_spec("hammer", for_mjx=False).compile())


@pytest.mark.parametrize("task", M.TASKS)
def test_mjx_loads_adapted_models(task):
  from mujoco import mjx

  m = M.build_spec(task, for_mjx=True).compile()
  mjx.put_model(m)  # raises NotImplementedError on unsupported collision pairs


def test_mjx_reset_matches_native_and_batches_model_fields():
  """Reset needs no MJX compile: host task logic, per-env model fields, bad inputs."""
  seeds = [3, 4]
  nat = E.make("metaworld", "drawer-open", num_envs=2, render=False, core_kwargs={"for_mjx": True})
  env = E.make("metaworld", "drawer-open", num_envs=2, render=False, backend="mjx")
  assert env.spec.backend == "mjx" and env.horizon == 500 and env.state_dim == 39
  o_n, o_m = nat.reset(seeds), env.reset(seeds)
  np.testing.assert_allclose(o_m["state"], o_n["state"], atol=1e-6)
  np.testing.assert_array_equal(o_m["proprio"], o_n["proprio"])
  # The drawer pose is per-env model data: it differs between the two envs and equals native's.
  bp = np.asarray(env._dev_fields[env.model_fields.index("body_pos")])  # pylint: disable=protected-access
  np.testing.assert_allclose(bp[0], nat.models[0].body_pos, atol=1e-6)
  np.testing.assert_allclose(bp[1], nat.models[1].body_pos, atol=1e-6)
  assert np.abs(bp[0] - bp[1]).max() > 1e-3
  np.testing.assert_allclose(
    np.asarray(env._dev.qpos),
    np.stack([d.qpos for d in nat.datas]),  # pylint: disable=protected-access
    atol=1e-6,
  )
  with pytest.raises(ValueError, match="action_dim=4"):
    env.step(np.zeros((2, 5)))
  nat.close()
  env.close()


def test_mjx_pixels_are_rendered_on_the_host_only_when_asked():
  """Pure-JAX backend: no per-env host loop in step; reset pixels equal native's (same model)."""
  from vipro_jax.envs.mjx import backend as mjx_backend

  seeds, kw = [3, 4], dict(num_envs=2, cameras=("top_cap2",), image_size=32)
  env = E.make("metaworld", "drawer-open", backend="mjx", **kw)
  assert isinstance(env, mjx_backend.MjxBatchedEnv)
  nat = E.make("metaworld", "drawer-open", core_kwargs={"for_mjx": True}, **kw)
  o_m = env.reset(seeds)
  nat.reset(seeds)
  # metaworld's reset moves the drawer after its last physics step without mj_forward, so the
  # native data's drawer pose is stale at reset; render native from refreshed kinematics.
  for m, d in zip(nat.models, nat.datas):
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_camlight(m, d)
  px_m, px_n = o_m["pixels"]["top_cap2"].astype(int), nat.render()["top_cap2"].astype(int)
  # The device state is float32: edge pixels may differ by a few levels.
  diff = np.abs(px_m - px_n)
  assert diff.mean() < 0.5 and (diff > 16).mean() < 0.01, (diff.mean(), (diff > 16).mean())
  # Different drawer poses per env (model fields applied per env on the host too).
  assert np.abs(px_m[0] - px_m[1]).max() > 16
  env.close()
  nat.close()
  blind = E.make("metaworld", "drawer-open", backend="mjx", render=False, num_envs=2)
  assert "pixels" not in blind.reset(seeds)
  assert blind.render()["top_cap2"].shape == (2, 256, 256, 3)  # on request only
  blind.close()


def _native_vs_mjx(task, seeds, n_steps, actions_fn):
  nat = E.make("metaworld", task, num_envs=len(seeds), render=False, core_kwargs={"for_mjx": True})
  mjx_env = E.make("metaworld", task, num_envs=len(seeds), render=False, backend="mjx")
  o_n = nat.reset(seeds)
  o_m = mjx_env.reset(seeds)
  np.testing.assert_allclose(o_m["state"], o_n["state"], atol=1e-6)
  errs, flags_n, flags_m = [], [], []
  for t in range(n_steps):
    a = actions_fn(t, o_n)
    o_n, r_n, _, i_n = nat.step(a)
    o_m, r_m, _, i_m = mjx_env.step(a)
    errs.append(np.abs(o_n["state"] - o_m["state"]).max())
    flags_n.append(i_n["success"])
    flags_m.append(i_m["success"])
  nat.close()
  mjx_env.close()
  return np.array(errs), np.array(flags_n), np.array(flags_m)


def test_mjx_matches_native_short_drawer_open():
  """Two envs (different drawer poses -> batched model fields), 4 random steps."""
  rng = np.random.default_rng(0)
  acts = rng.uniform(-1, 1, (4, 2, 4)).astype(np.float32)
  errs, fn, fm = _native_vs_mjx("drawer-open", [3, 4], 4, lambda t, o: acts[t])
  assert errs.max() < SHORT_ATOL, errs
  np.testing.assert_array_equal(fn, fm)


# Measured (docs/measurements.md, MJX scenes: MetaWorld): where MJX's open-loop replay of the
# native actions misses the bounds, a strict xfail with the figures.
REPLAY_MISSES = {
  "bin-picking": "MJX drops the object in 2 of 20 episodes: final flags 0.90, reward r 0.80",
  "button-press-topdown": "flags all equal, but reward r 0.755 (lowest seed 0.29)",
  "hammer": "flags all equal, but reward r 0.940 (lowest seed 0.943)",
}
SCENE_TASKS = [
  pytest.param(t, marks=pytest.mark.xfail(strict=True, reason=REPLAY_MISSES[t]))
  if t in REPLAY_MISSES
  else t
  for t in M.TASKS
]


@pytest.mark.slow
@pytest.mark.parametrize("task", SCENE_TASKS)
def test_scene_keeps_the_expert_and_mjx_tracks_it(task):
  """20 seeds: the expert natively on the MJX scene at >= 0.9 of its stock-model rate; its actions
  replayed on MJX keep the final success flags and track the native rewards (Pearson r >= 0.98)."""
  from experiments.investigations import mjx_scene_parity

  res = mjx_scene_parity.task_parity("metaworld", task, 20)
  assert res["stock_success"] >= 0.9, res
  assert res["scene_over_stock"] >= 0.9, res
  assert res["final_flags_equal"] >= 0.9, res
  assert res["reward_r_pooled"] >= 0.98, res


@pytest.mark.slow
@pytest.mark.parametrize("task", M.TASKS)
def test_mjx_matches_native_expert_episode(task):
  """Whole expert episode (500 steps): the native expert's actions replayed open loop in MJX."""
  ex = experts.make_expert("metaworld", task)
  errs, fn, fm = _native_vs_mjx(task, [21], 500, lambda t, o: ex(o))
  assert fn[-1].all(), "expert failed natively"
  assert errs.max() < EPISODE_ATOL, (errs.max(), int(errs.argmax()))
  np.testing.assert_array_equal(fn[-1], fm[-1])
  assert (fn == fm).mean() > 0.98


@pytest.mark.slow
def test_kitchen_mjx_matches_native_short():
  """Kitchen (its task core, MJX-adapted geometry on both backends): 3 random steps, 1 env."""
  rng = np.random.default_rng(0)
  acts = rng.uniform(-1, 1, (3, 1, 9)).astype(np.float32)
  nat = E.make("kitchen", "light_on", num_envs=1, render=False)
  mj = E.make("kitchen", "light_on", num_envs=1, render=False, backend="mjx")
  o_n, o_m = nat.reset([5]), mj.reset([5])
  np.testing.assert_allclose(o_m["state"], o_n["state"], atol=1e-6)
  for t in range(3):
    o_n, _, _, i_n = nat.step(acts[t])
    o_m, _, _, i_m = mj.step(acts[t])
    np.testing.assert_allclose(o_m["state"], o_n["state"], atol=SHORT_ATOL)
    np.testing.assert_array_equal(i_n["success"], i_m["success"])
  nat.close()
  mj.close()
