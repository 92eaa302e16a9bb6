"""brax env over the pure-JAX MetaWorld core: starts, wrappers, time-outs as truncations, bad
input, the brax shim, and the brax PPO entry point's files.

The plumbing tests here replace the physics (`MjxEnv.physics` -> identity, `after_physics` -> its
bookkeeping without `mjx.kinematics`): what they check is the env/wrapper/trainer logic, not MJX.
The real MJX runs are in tests/test_envs_mjx.py and tests/test_ppo_mjx.py.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vipro_jax.envs as E
from vipro_jax.envs.metaworld import jax_core as MJ
from vipro_jax.envs.mjx import brax_compat
from vipro_jax.envs.mjx import env as mjx_env

SEEDS = [3, 4, 5, 6]


@pytest.fixture
def no_physics(monkeypatch):
  """Physics replaced by the identity (see module docstring); task logic unchanged."""
  monkeypatch.setattr(mjx_env.MjxEnv, "physics", lambda self, m, d: d)
  monkeypatch.setattr(MJ.MetaWorldJaxTask, "after_physics", MJ.MetaWorldJaxTask.bookkeeping)


def test_shim_is_still_needed_and_replicates():
  """Fails once brax stops calling jax.device_put_replicated (then delete brax_compat)."""
  assert brax_compat.brax_needs_shim(), "brax no longer needs the device_put_replicated shim"
  devs = jax.devices()[:2]
  x = {"a": jnp.arange(3.0), "b": jnp.ones((2, 2), jnp.int32)}
  y = brax_compat.device_put_replicated(x, devs)
  assert y["a"].shape == (2, 3) and y["b"].shape == (2, 2, 2)
  np.testing.assert_array_equal(np.asarray(y["a"]), np.stack([np.arange(3.0)] * 2))
  assert y["a"].sharding.mesh.axis_names == (brax_compat.AXIS_NAME,) == ("i",)
  assert {s.device for s in y["a"].addressable_shards} == set(devs)
  assert all(s.data.shape == (1, 3) for s in y["a"].addressable_shards)
  brax_compat.install()
  assert jax.device_put_replicated is brax_compat.device_put_replicated
  with pytest.raises(ValueError, match="at least one device"):
    brax_compat.device_put_replicated(x, [])


def test_bad_input_is_rejected_clearly():
  with pytest.raises(ValueError, match="unknown suite 'nope'"):
    E.make_brax_env("nope", "drawer-open", seeds=SEEDS)
  with pytest.raises(ValueError, match="unknown metaworld task 'drawer-close'"):
    E.make_brax_env("metaworld", "drawer-close", seeds=SEEDS)
  with pytest.raises(ValueError, match="seeds are required"):
    E.make_brax_env("metaworld", "drawer-open", seeds=None)
  with pytest.raises(ValueError, match="sequence of ints"):
    E.make_brax_env("metaworld", "drawer-open", seeds=4)
  with pytest.raises(ValueError, match="must not be empty"):
    E.make_brax_env("metaworld", "drawer-open", seeds=[])
  with pytest.raises(ValueError, match="obs='pixels' is not available"):
    E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, obs="pixels")
  with pytest.raises(TypeError):
    E.make_brax_env("metaworld", "drawer-open")  # seeds is keyword-only and required
  with pytest.raises(ValueError, match=r"unknown env settings \['horizon'\].*episode_length"):
    E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, horizon=3)
  with pytest.raises(ValueError, match="impl='cuda'; valid"):
    E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, impl="cuda")
  with pytest.raises(ValueError, match="compile mode 'fast'"):
    E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, compile_mode="fast")
  with pytest.raises(ValueError, match="no pure-JAX task core|unknown suite"):
    E.make("nope", "drawer-open", backend="mjx")


@pytest.mark.skipif(mjx_env.importlib.util.find_spec("warp") is not None, reason="warp installed")
def test_warp_without_warp_says_what_to_install():
  with pytest.raises(ImportError, match="impl='warp' needs MuJoCo Warp.*pip install mujoco-warp"):
    E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, impl="warp")


def test_default_config_is_the_tasks_own():
  c = mjx_env.default_config("metaworld", "drawer-open")
  assert c.episode_length == 500 and c.impl == "jax" and c.compile_mode == "fast_compile"
  assert c.ctrl_dt == pytest.approx(0.0125) and c.sim_dt == pytest.approx(0.0025)
  env = E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, episode_length=7, iterations=3)
  assert env.episode_length == 7 and env.mj_model.opt.iterations == 3
  assert env.mj_model.opt.ls_iterations == 8  # the scene's own


def test_reset_starts_from_the_bank_and_step_rejects_bad_shapes(no_physics):
  env = E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, episode_length=3)
  nat = E.make(
    "metaworld", "drawer-open", num_envs=len(SEEDS), render=False, core_kwargs={"for_mjx": True}
  )
  native_obs = nat.reset(SEEDS)["state"]
  nat.close()
  st = jax.jit(env.reset)(jax.random.PRNGKey(0))
  assert st.obs["state"].shape == (39,) and st.obs["proprio"].shape == (4,)
  # The start is one of the native resets of the same MJX scene, exactly.
  hits = [np.array_equal(np.asarray(st.obs["state"]), o) for o in native_obs]
  assert sum(hits) == 1
  assert float(st.done) == 0.0 and set(st.metrics) == set(mjx_env.METRIC_KEYS)
  # Every metrics key the env is given survives its step (brax's wrappers add their own).
  st2 = env.step(st.replace(metrics=dict(st.metrics, reward=jnp.float32(7.0))), jnp.zeros(4))
  assert set(st2.metrics) == set(mjx_env.METRIC_KEYS) | {"reward"}
  # No terminal states: the bare env never sets done, not even past its episode length.
  for _ in range(4):
    st2 = env.step(st2, jnp.zeros(4))
  assert float(st2.done) == 0.0 and int(st2.info["task_state"].t) == 5
  with pytest.raises(ValueError, match=r"action must have shape \(4,\) per env"):
    env.step(st, jnp.zeros(5))
  with pytest.raises(ValueError, match="raw jax.random.PRNGKey"):
    env.reset(jax.random.split(jax.random.PRNGKey(0), 3))
  assert env.observation_size == {"state": (39,), "proprio": (4,)} and env.action_size == 4


def test_training_wrappers_restart_from_new_bank_starts(no_physics):
  """vmap -> episode -> bank auto-reset: done at the horizon, then a NEW start per env (not brax's
  cached first state), wrapper info and every metrics key kept."""
  horizon, n = 2, 8
  env = E.make_brax_env(
    "metaworld", "drawer-open", seeds=list(range(40, 60)), episode_length=horizon
  )
  bank_obs = np.asarray(env.bank["obs"])
  wenv = mjx_env.wrap_for_training(env, episode_length=horizon)
  st = jax.jit(wenv.reset)(jax.random.split(jax.random.PRNGKey(1), n))
  step = jax.jit(wenv.step)

  def rows(obs):
    return [int(np.flatnonzero((bank_obs == o).all(1))[0]) for o in np.asarray(obs["state"])]

  seen = [rows(st.obs)]
  for t in range(3 * horizon):
    st = step(st, jnp.zeros((n, 4)))
    assert "sum_reward" in st.info["episode_metrics"] and "success" in st.metrics
    if (t + 1) % horizon == 0:
      assert np.all(np.asarray(st.done) == 1)
      # A time-out, not a terminal: brax's PPO bootstraps the value where truncation is 1.
      assert np.all(np.asarray(st.info["truncation"]) == 1)
      assert np.all(np.asarray(st.info["task_state"].t) == 0)  # restarted
      seen.append(rows(st.obs))
    else:
      assert np.all(np.asarray(st.done) == 0)
      assert np.all(np.asarray(st.info["truncation"]) == 0)
      np.testing.assert_array_equal(np.asarray(st.info["task_state"].t), (t + 1) % horizon)
  seen = np.array(seen)  # [episodes, envs] bank rows
  # New draws: episodes of one env do not all start where its first one did.
  assert (seen[1:] != seen[0]).any(axis=0).mean() > 0.5
  # Model fields follow the start: each env's drawer pose is its bank row's.
  bp = np.asarray(st.info["model_fields"]["body_pos"])
  np.testing.assert_array_equal(bp, np.asarray(env.bank["body_pos"])[seen[-1]])
  with pytest.raises(ValueError, match="episode_length=5 differs"):
    mjx_env.wrap_for_training(env, episode_length=5)


def test_brax_ppo_unroll_carries_the_truncation(no_physics):
  """What brax's PPO trains on: its own unroll (`acting.generate_unroll`, as `ppo.train` calls it)
  records ``truncation`` 1 and done 1 at the time-out, so `compute_gae` bootstraps there."""
  from brax.training import acting
  from brax.training.agents.ppo import losses as ppo_losses

  horizon, n = 3, 2
  env = E.make_brax_env("metaworld", "drawer-open", seeds=SEEDS, episode_length=horizon)
  wenv = mjx_env.wrap_for_training(env)
  st = wenv.reset(jax.random.split(jax.random.PRNGKey(0), n))

  def policy(obs, key):
    del key
    return jnp.zeros((obs["state"].shape[0], 4)), {}

  _, data = acting.generate_unroll(
    wenv, st, policy, jax.random.PRNGKey(1), 2 * horizon, extra_fields=("truncation",)
  )
  trunc = np.asarray(data.extras["state_extras"]["truncation"])  # [T, N]
  disc = np.asarray(data.discount)
  np.testing.assert_array_equal(trunc[:, 0], [0, 0, 1, 0, 0, 1])
  np.testing.assert_array_equal(disc[:, 0], [1, 1, 0, 1, 1, 0])  # discount = 1 - done
  # brax's GAE: at a truncated step the target bootstraps from the next value (not 0).
  values = jnp.ones((2 * horizon, n))
  vs, _ = ppo_losses.compute_gae(
    truncation=jnp.asarray(trunc),
    termination=jnp.asarray((1 - disc) * (1 - trunc)),
    rewards=jnp.zeros((2 * horizon, n)),
    values=values,
    bootstrap_value=jnp.ones(n),
    lambda_=0.95,
    discount=0.9,
  )
  assert float(vs[2, 0]) == pytest.approx(1.0)  # bootstrapped: v = 0 + ... keeps the value


@pytest.mark.timeout(1800)  # ~100 s of CPU (brax's compiles), far longer on a loaded host
@pytest.mark.slow  # about 60-70 s on 2 cores; `make test-slow`
def test_ppo_mjx_entry_point_writes_its_files_and_its_own_table_column(
  no_physics, tmp_path, monkeypatch
):
  """The tiny config end to end through brax's ppo.train (shimmed), physics replaced."""
  from experiments.configs import ppo_mjx
  from vipro_jax import protocol
  from vipro_jax.evaluation import tables
  from vipro_jax.policies import brax_ppo

  cfg = ppo_mjx.get_config("tiny")
  cfg.ppo.num_timesteps = 192
  cfg.ppo.num_evals = 2
  res = brax_ppo.train_and_evaluate(cfg, str(tmp_path))
  assert res["cell"]["method"] == "ppo_mjx" and res["backend"] == "mjx"
  assert 0.0 <= res["best_success"] <= 1.0 and len(res["curve"]) == 2
  conf = json.loads((tmp_path / "config.json").read_text())
  assert conf["resolved"]["horizon"] == 12 and conf["resolved"]["solver_iterations"] == 5
  assert conf["resolved"]["env"]["episode_length"] == 12
  lines = (tmp_path / "progress.jsonl").read_text().splitlines()
  assert len(lines) == 2 and "eval/episode_reward" in json.loads(lines[-1])
  assert any(os.scandir(tmp_path / "checkpoints"))
  assert (tmp_path / "curve.png").stat().st_size > 0
  loaded = protocol.load_results(str(tmp_path))
  assert len(loaded) == 1 and loaded[0]["best_success"] == res["best_success"]
  # Its own column: present in the all-encoders table, absent from Table IV's native PPO column.
  header = tables.build_all_encoders(loaded).header
  assert "MetaWorld PPO_MJX" in header and "MetaWorld PPO" not in header
  rows4 = tables.build_table("IV", loaded).rows
  assert all(c == "-" for r in rows4 for c in r[1:-1:2])
