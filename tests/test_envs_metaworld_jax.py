"""MetaWorld's pure-JAX task cores against the numpy core (metaworld's own v3 env classes).

The JAX functions are evaluated on the numpy core's own states: native MjData fields along
metaworld's scripted-expert episodes are copied into an `mjx.Data`, so no `mjx.step` is compiled
here (the physics parity is in tests/test_envs_mjx.py and tests/test_envs_brax.py).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from metaworld.utils import reward_utils

import vipro_jax.envs as E
from vipro_jax.envs import experts
from vipro_jax.envs.metaworld import core as M
from vipro_jax.envs.metaworld import jax_core as MJ

# Fields of the native data the JAX observation/reward read (positions are forward-computed).
_DATA_FIELDS = ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat", "xpos", "xquat", "site_xpos")


def test_tolerance_and_hamacher_match_metaworld():
  rng = np.random.default_rng(0)
  x = np.concatenate([rng.uniform(-1, 2, 200), [0.0, 0.5, 1.0, 0.3]])
  for sigmoid in MJ._SIGMOIDS:
    vm = 0.0 if sigmoid in ("linear", "cosine", "quadratic") else 0.1
    for bounds, margin in (((0.0, 0.0), 0.0), ((0.0, 0.5), 0.3), ((0.2, 0.3), 1.7)):
      want = reward_utils.tolerance(
        x, bounds=bounds, margin=margin, sigmoid=sigmoid, value_at_margin=vm or 0.1
      )
      got = MJ.tolerance(
        x, bounds=bounds, margin=margin, sigmoid=sigmoid, value_at_margin=vm or 0.1
      )
      np.testing.assert_allclose(np.asarray(got), want, atol=2e-6, err_msg=f"{sigmoid} {bounds}")
  # A traced margin, including 0 (the hard-edge branch).
  got = jax.jit(lambda x, m: MJ.tolerance(x, bounds=(0.0, 0.1), margin=m, sigmoid="long_tail"))(
    jnp.asarray(x, jnp.float32), jnp.float32(0.0)
  )
  np.testing.assert_array_equal(np.asarray(got), reward_utils.tolerance(x, (0.0, 0.1), 0.0))
  a, b = rng.uniform(0, 1, 50), rng.uniform(0, 1, 50)
  want = [reward_utils.hamacher_product(float(p), float(q)) for p, q in zip(a, b)]
  np.testing.assert_allclose(np.asarray(MJ.hamacher_product(a, b)), want, rtol=1e-6)
  assert float(MJ.hamacher_product(0.0, 0.0)) == reward_utils.hamacher_product(0.0, 0.0) == 0
  with pytest.raises(ValueError, match="Unknown sigmoid"):
    MJ.tolerance(0.5, (0, 0.1), 0.2, sigmoid="bogus")
  with pytest.raises(ValueError, match="Lower bound"):
    MJ.tolerance(0.5, (0.2, 0.1), 0.2)


def _native_episode(jt, seed, noise, rng):
  """Steps the numpy core with the expert (+ noise); per step: JAX inputs and native outputs."""
  core = jt._core  # pylint: disable=protected-access
  for f, v in jt._base_fields.items():  # pylint: disable=protected-access
    getattr(core.model, f)[:] = v
  core.reset(core.model, core.data, seed)
  ex = experts.make_expert("metaworld", jt.task)
  rows = []
  for _ in range(core.horizon):
    before = jt.snapshot(core)
    a = ex({"state": core.raw_obs[None]})[0] + noise * rng.normal(size=4)
    if noise:
      a = a * 1.3  # some actions out of range: both sides clip
    a = a.astype(np.float32)
    core.set_action(core.model, core.data, a)
    row = {"before": before, "action": a}
    row["mocap_pos"] = core.data.mocap_pos.astype(np.float32)
    row["ctrl"] = core.data.ctrl.astype(np.float32)
    mujoco.mj_step(core.model, core.data, nstep=core.frame_skip)
    core.post_step(core.model, core.data)
    row["after"] = {k: np.asarray(getattr(core.data, k), np.float32) for k in _DATA_FIELDS}
    row["obs"] = np.asarray(core.raw_obs, np.float64)
    row["reward"] = core.reward(core.model, core.data)
    row["solved"] = core.solved(core.model, core.data)
    rows.append(row)
  return jax.tree.map(lambda *xs: np.stack(xs), *rows)


# About 17 s of compile per task on 2 CPU cores: the default suite checks two tasks (a drawer and
# the gripper-caging pick of bin-picking), `-m slow` all five.
DEFAULT_TASKS = ("drawer-open", "bin-picking")


@pytest.mark.parametrize(
  "task", [t if t in DEFAULT_TASKS else pytest.param(t, marks=pytest.mark.slow) for t in M.TASKS]
)
def test_jax_core_matches_numpy_core_along_expert_episodes(task):
  """Action mapping, observation (both frames), reward and success on 2 x 500 native states."""
  from mujoco import mjx

  jt = MJ.cached_task(task)
  mx = mjx.put_model(jt.mj_model())
  core = jt._core  # pylint: disable=protected-access
  core.reset(core.model, core.data, 0)
  d0 = mjx.put_data(core.model, core.data)

  def one(row):
    ts = jt.init_state(mx, d0, row["before"])
    d_before = d0.replace(
      mocap_pos=row["before"]["mocap_pos"], mocap_quat=row["before"]["mocap_quat"]
    )
    d_act, ts = jt.apply_action(mx, d_before, ts, row["action"])
    d = d0.replace(**row["after"])
    _, ts = jt.bookkeeping(mx, d, ts)
    return {
      "mocap_pos": d_act.mocap_pos,
      "ctrl": d_act.ctrl,
      "obs": jt.observe(mx, d, ts),
      "reward": jt.reward(mx, d, ts),
      "solved": jt.solved(mx, d, ts),
      "success": jt.success(ts),
    }

  f = jax.jit(jax.vmap(one))
  rng = np.random.default_rng(1)
  for seed, noise in ((21, 0.0), (5, 0.5)):
    ep = _native_episode(jt, seed, noise, rng)
    jrows = {k: ep[k] for k in ("before", "action", "after")}
    got = jax.device_get(f(jrows))
    np.testing.assert_allclose(got["mocap_pos"], ep["mocap_pos"], atol=1e-6)
    np.testing.assert_allclose(got["ctrl"], ep["ctrl"], atol=1e-7)
    np.testing.assert_allclose(got["obs"]["state"], ep["obs"], atol=1e-5)
    np.testing.assert_array_equal(got["obs"]["proprio"], got["obs"]["state"][:, :4])
    np.testing.assert_allclose(got["reward"], ep["reward"], atol=1e-4, rtol=1e-5)
    np.testing.assert_array_equal(got["solved"], ep["solved"])
    np.testing.assert_array_equal(got["success"], ep["solved"])
    if noise == 0.0:
      # The expert solves the task on the adapted model: both flags are exercised.
      assert ep["solved"][-1] and not ep["solved"][0], task
      assert np.ptp(ep["reward"]) > 1.0


@pytest.mark.parametrize("task", M.TASKS)
def test_start_bank_equals_native_resets(task):
  seeds = [3, 4, 11]
  jt = MJ.cached_task(task)
  bank = jt.start_bank(seeds)
  env = E.make("metaworld", task, num_envs=3, render=False, core_kwargs={"for_mjx": True})
  obs = env.reset(seeds)
  np.testing.assert_array_equal(bank["obs"], obs["state"])
  np.testing.assert_array_equal(bank["qpos"], np.stack([d.qpos for d in env.datas]).astype("f4"))
  np.testing.assert_array_equal(
    bank["mocap_pos"], np.stack([d.mocap_pos for d in env.datas]).astype("f4")
  )
  for f in jt.model_fields:
    np.testing.assert_array_equal(
      bank[f], np.stack([getattr(m, f) for m in env.models]).astype("f4")
    )
  assert np.abs(bank["obs"][0, 4:] - bank["obs"][1, 4:]).max() > 1e-3  # re-randomised per seed
  goals = np.stack([c.env._target_pos for c in env.cores]).astype("f4")
  np.testing.assert_array_equal(bank["goal"], goals)
  env.close()
  # Same seeds again (rows in another order): identical rows, independent of history.
  again = jt.start_bank([11, 3])
  np.testing.assert_array_equal(again["qpos"], bank["qpos"][[2, 0]])
  # The stock model (the native default) draws the same goals from the same seeds; objects may
  # settle differently on the MJX scene, whose contacts and solver differ.
  nat = E.make("metaworld", task, num_envs=3, render=False)
  np.testing.assert_array_equal(bank["obs"][:, 36:], nat.reset(seeds)["state"][:, 36:])
  nat.close()


def test_bad_inputs():
  with pytest.raises(ValueError, match="unknown metaworld task"):
    MJ.MetaWorldJaxTask("drawer-close")
  jt = MJ.cached_task("drawer-open")
  with pytest.raises(ValueError, match="needs seeds"):
    jt.start_bank(None)
  with pytest.raises(ValueError, match="at least one seed"):
    jt.start_bank([])
  bank = jt.start_bank([0])
  start = {k: v[0] for k, v in bank.items()}
  ts = jt.init_state(None, None, start)
  with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
    jt.apply_action(None, None, ts, jnp.zeros(5))
