"""Batched rollouts, feature cache and a BC cell end to end, on a fake env (fast)."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import eval_bc
from vipro_jax import protocol
from vipro_jax.data import demos as demo_io
from vipro_jax.evaluation import cells as cells_lib
from vipro_jax.evaluation.features import FeatureCache, embed_frames, encoder_fingerprint
from vipro_jax.evaluation.rollout import rollout_seeds, run_episodes


class PointEnv:
  """1-D point: x_{t+1} = x_t + 0.2 clip(a); start x0 = (seed % 7) / 10; success: |x - 1| < 0.15.

  Pixels encode x (so a pixel policy can act on them); the horizon ends the episode.
  """

  suite, task, action_dim, proprio_dim = "metaworld", "drawer-open", 1, 1

  def __init__(self, num_envs, horizon=12, camera="top_cap2", image_size=8, **_):
    self.num_envs, self.horizon, self.camera, self.size = num_envs, horizon, camera, image_size
    self.steps = 0
    self.closed = False

  def _obs(self):
    pix = np.clip(self.x * 100, 0, 255).astype(np.uint8)[:, None, None, None]
    pix = np.broadcast_to(pix, (self.num_envs, self.size, self.size, 3)).copy()
    return {
      "pixels": {self.camera: pix},
      "proprio": self.x[:, None].astype(np.float32),
      "state": np.stack([self.x, np.ones_like(self.x)], 1).astype(np.float32),
    }

  def reset(self, seeds):
    assert len(seeds) == self.num_envs
    self.x = np.array([(s % 7) / 10 for s in seeds], np.float64)
    self.t = 0
    return self._obs()

  def step(self, a):
    a = np.asarray(a)
    assert a.shape == (self.num_envs, 1)
    assert self.t < self.horizon, "stepped past the horizon"
    self.x = self.x + 0.2 * np.clip(a[:, 0], -1, 1)
    self.t += 1
    self.steps += 1
    ok = np.abs(self.x - 1) < 0.15
    return (
      self._obs(),
      -np.abs(self.x - 1).astype(np.float32),
      np.full(self.num_envs, self.t >= self.horizon),
      {"success": ok},
    )

  def close(self):
    self.closed = True


def towards_one(obs, slot_cell, key):
  return {"action": jnp.asarray(np.sign(1.0 - obs["proprio"]) * 0.5)}


def test_rollout_success_packing_and_pipeline_agree():
  seeds = rollout_seeds(100, 3, 11)
  np.testing.assert_array_equal(seeds, rollout_seeds(100, 3, 11))
  assert not np.array_equal(seeds, rollout_seeds(100, 4, 11))
  assert not np.array_equal(seeds, rollout_seeds(125, 3, 11))
  one = run_episodes([PointEnv(4)], towards_one, seeds)
  two = run_episodes([PointEnv(2), PointEnv(3)], towards_one, seeds)  # uneven groups, padding
  np.testing.assert_array_equal(one.success, two.success)
  np.testing.assert_allclose(one.returns, two.returns, rtol=1e-6)
  assert one.success.all() and (one.lengths == 12).all()
  # Success is the flag at the LAST step: a policy that overshoots fails though it passed x = 1.
  over = run_episodes([PointEnv(4)], lambda o, c, k: {"action": jnp.ones((4, 1))}, seeds)
  assert not over.success.any()


def test_each_slot_runs_its_own_cell_and_recording():
  seeds = np.arange(6)
  cells = np.array([0, 1, 0, 1, 0, 1])

  def actor(obs, slot_cell, key):  # cell 0 goes to 1, cell 1 stays put
    a = np.where(slot_cell[:, None] == 0, np.sign(1.0 - obs["proprio"]) * 0.5, 0.0)
    return {"action": jnp.asarray(a), "feat": jnp.asarray(obs["state"])}

  r = run_episodes([PointEnv(4)], actor, seeds, job_cell=cells, record=True, horizon=5)
  x0 = (seeds % 7) / 10
  want_final = np.where(cells == 0, None, x0)
  traj = r.trajectories
  assert traj["feat"].shape == (6, 5, 2) and traj["reward"].shape == (6, 5)
  np.testing.assert_allclose(
    traj["proprio"][cells == 1, :, 0], np.repeat(x0[cells == 1, None], 5, 1), rtol=1e-6
  )
  assert (r.lengths == 5).all()
  del want_final


def test_embed_frames_and_feature_cache(tmp_path):
  root = str(tmp_path / "demos")
  rng = np.random.default_rng(0)
  for k in range(3):
    demo_io.write_episode(
      os.path.join(root, "metaworld", "drawer-open", f"episode_{k}.npz"),
      {"pixels_top_cap2": rng.integers(0, 255, (7, 8, 8, 3), dtype=np.uint8)},
    )
  calls = []

  def embed(x):
    calls.append(x.shape[0])
    return jnp.mean(jnp.asarray(x, jnp.float32), axis=(1, 2))

  frames = np.load(os.path.join(root, "metaworld", "drawer-open", "episode_0.npz"))[
    "pixels_top_cap2"
  ]
  f = embed_frames(embed, frames, batch_size=4)
  np.testing.assert_allclose(f, frames.mean((1, 2)), rtol=1e-5)
  assert calls == [4, 4]  # fixed-size batches (last padded): one compilation
  with pytest.raises(ValueError, match="uint8"):
    embed_frames(embed, frames.astype(np.float32))
  cache = FeatureCache(str(tmp_path / "cache"))
  eps = [{"file": f"episode_{k}.npz"} for k in range(3)]
  a = cache.demo_features(
    embed, "fp1", root, "metaworld", "drawer-open", "top_cap2", eps[:2], batch_size=4
  )
  assert a.shape == (2, 7, 3) and cache.misses == 2
  b = cache.demo_features(
    embed, "fp1", root, "metaworld", "drawer-open", "top_cap2", eps, batch_size=4
  )
  assert (
    cache.hits == 2 and cache.misses == 3
  )  # the 2-demo set's episodes are reused by the 3-demo set
  np.testing.assert_array_equal(a, b[:2])
  cache.demo_features(
    embed, "fp2", root, "metaworld", "drawer-open", "top_cap2", eps[:1], batch_size=4
  )
  assert cache.misses == 4  # another encoder never reuses features
  with pytest.raises(ValueError, match="pixels_left_cap2"):
    cache.demo_features(embed, "fp1", root, "metaworld", "drawer-open", "left_cap2", eps[:1])
  v1 = {"params": {"w": np.ones(3)}}
  assert encoder_fingerprint("s", v1) == encoder_fingerprint("s", {"params": {"w": np.ones(3)}})
  assert encoder_fingerprint("s", v1) != encoder_fingerprint("s", {"params": {"w": np.zeros(3)}})


def _fake_demos(root, n=6, horizon=12):
  """Expert demos of PointEnv (the 'towards one' policy), in the on-disk demo format."""
  man = demo_io.new_manifest("metaworld", "drawer-open", 0, n, ["top_cap2"], 8, True, horizon)
  for k in range(n):
    env = PointEnv(1, horizon)
    o = env.reset([k])
    rec = {
      n_: [] for n_ in ("pixels_top_cap2", "proprio", "state", "actions", "rewards", "success")
    }
    for _ in range(horizon):
      a = np.asarray(towards_one(o, None, None)["action"], np.float32)
      rec["pixels_top_cap2"].append(o["pixels"]["top_cap2"][0])
      rec["proprio"].append(o["proprio"][0])
      rec["state"].append(o["state"][0])
      rec["actions"].append(a[0])
      o, r, d, info = env.step(a)
      rec["rewards"].append(r[0])
      rec["success"].append(info["success"][0])
    demo_io.write_episode(
      os.path.join(demo_io.task_dir(root, "metaworld", "drawer-open"), f"episode_{k}.npz"),
      {k_: np.stack(v) for k_, v in rec.items()},
    )
    man["episodes"].append(
      {"file": f"episode_{k}.npz", "seed": k, "length": horizon, "success": True}
    )
  demo_io.write_manifest(
    os.path.join(demo_io.task_dir(root, "metaworld", "drawer-open"), "manifest.json"), man
  )


def _fake_env_config(tmp_path, envs_made):
  c = eval_bc.get_config("tiny")
  c.demo_dir = str(tmp_path / "demos")
  c.image_size = 8
  c.bc.update(hidden=[16, 16], num_steps=600, eval_every=300)
  c.eval.update(num_episodes=6, num_envs=8, max_steps=0)

  def make(suite, task, num_envs, **kw):
    env = PointEnv(num_envs, camera=kw["cameras"][0], image_size=kw["image_size"])
    envs_made.append(env)
    return env

  c.env_factory_override = make
  return c


@pytest.mark.parametrize("use_pixels", [False, True])
def test_bc_group_end_to_end_on_fake_env(tmp_path, use_pixels):
  _fake_demos(str(tmp_path / "demos"))
  made = []
  c = _fake_env_config(tmp_path, made)
  cells = [
    protocol.Cell("bc", "x", "metaworld", "drawer-open", "top_cap2", 5, s) for s in (100, 125)
  ]
  if use_pixels:
    # A frozen "encoder": mean pixel intensity (the env writes 100 * x into the image).
    bundle = cells_lib.EncoderBundle(
      "x", "fake", lambda im: jnp.mean(jnp.asarray(im, jnp.float32), (1, 2))[:, :1] / 100, "fakefp"
    )
  else:
    bundle = cells_lib.EncoderBundle("x", "state", None, "state")
  cache = FeatureCache(str(tmp_path / "cache"))
  out = cells_lib.run_bc_group(cells, bundle, c, cache)
  assert [r["cell_id"] for r in out] == [x.cell_id for x in cells]
  for r in out:
    assert r["num_train_samples"] == 5 * 12
    assert len(r["success_curve"]) == 2 and r["best_success"] == max(r["success_curve"])
    assert r["best_success"] >= 0.8, r
    # the counts behind the curve (what the tables' intervals read)
    assert r["eval_episodes"] == [6, 6] and r["num_eval_episodes"] == 6
    np.testing.assert_allclose(np.divide(r["eval_successes"], 6), r["success_curve"], atol=1e-6)
  assert len(made) == 2 and all(e.closed for e in made)  # pipelined: two env groups, closed
  assert sum(e.num_envs for e in made) == 8
  if use_pixels:
    assert cache.misses == 5


def test_ppo_cell_plumbing_on_fake_env(tmp_path):
  from experiments.configs import eval_ppo

  made = []
  c = eval_ppo.get_config("tiny")
  c.demo_dir = str(tmp_path / "none")
  c.image_size = 8
  c.ppo.update(
    num_iterations=2, num_epochs=1, num_minibatches=1, hidden=[8], episodes_per_iteration=4
  )
  c.eval.update(num_episodes=3, num_envs=4, max_steps=0)
  c.env_factory_override = _fake_env_config(tmp_path, made).env_factory_override
  cell = protocol.Cell("ppo", "state", "metaworld", "drawer-open", "top_cap2", 0, 100)
  r = cells_lib.run_ppo_cell(cell, cells_lib.EncoderBundle("state", "state", None, "state"), c)
  assert r["cell_id"] == cell.cell_id and len(r["success_curve"]) == 2
  assert r["best_success"] == max(r["success_curve"])
  assert r["eval_episodes"] == [3, 3]
  np.testing.assert_allclose(np.divide(r["eval_successes"], 3), r["success_curve"], atol=1e-6)
  assert all(np.isfinite(m["loss"]) and abs(m["approx_kl"]) < 1.0 for m in r["metrics"])
  assert all(e.closed for e in made)
