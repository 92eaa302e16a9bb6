"""A BC cell on the real MetaWorld env and real expert demos, at a tiny image size.

Covers the seams with vipro_jax.envs / data_prep.make_demos / load_demos: pixels of the demo
camera, proprio layout, the success flag, closing renderers. The "encoder" is a fixed random
projection of 8x8-pooled pixels so the test does not compile a ResNet.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("metaworld")

from experiments.configs import eval_bc  # noqa: E402
from vipro_jax import protocol  # noqa: E402
from vipro_jax.evaluation import cells as cells_lib  # noqa: E402
from vipro_jax.evaluation.features import FeatureCache  # noqa: E402


def _pooled_projection(dim=16):
  w = jax.random.normal(jax.random.key(0), (8 * 8 * 3, dim)) / 14.0

  @jax.jit
  def embed(images):
    x = jnp.asarray(images, jnp.float32) / 255.0
    b, h, wd, c = x.shape
    x = x.reshape(b, 8, h // 8, 8, wd // 8, c).mean((2, 4)).reshape(b, -1)
    return x @ w

  return embed


@pytest.mark.slow  # a real MetaWorld BC cell: about 35 s on 2 cores (make demo runs one too)
def test_bc_cell_real_metaworld_env(tmp_path):
  from data_prep.make_demos import make_task_demos

  demo_dir = str(tmp_path / "demos")
  man = make_task_demos(
    "metaworld",
    "drawer-open",
    demo_dir,
    num_demos=2,
    seed=0,
    cameras=["top_cap2"],
    image_size=32,
    num_envs=2,
    progress=False,
  )
  assert len(man["episodes"]) == 2
  c = eval_bc.get_config("tiny")
  c.demo_dir = demo_dir
  c.image_size = 32
  c.bc.update(hidden=[16, 16], num_steps=100, eval_every=50)
  c.eval.update(num_episodes=2, num_envs=4, max_steps=15)  # 2 groups of 2 envs (pipelined)
  cells = [
    protocol.Cell("bc", "proj", "metaworld", "drawer-open", "top_cap2", 2, s) for s in (100, 125)
  ]
  bundle = cells_lib.EncoderBundle("proj", "fake", _pooled_projection(), "projfp")
  cache = FeatureCache(str(tmp_path / "cache"))
  pool = cells_lib.EnvPool()
  out = cells_lib.run_bc_group(cells, bundle, c, cache, env_pool=pool)
  assert cache.misses == 2
  for r in out:
    assert r["num_train_samples"] == 2 * 500 and r["eval_horizon"] == 15
    assert len(r["success_curve"]) == 2 and 0.0 <= r["best_success"] <= 1.0
    assert np.isfinite(r["loss_curve"]).all() and r["loss_curve"][-1] < 1.0
  # Same cells again: features come from the cache, results are reproducible.
  envs_before = pool._envs
  again = cells_lib.run_bc_group(cells, bundle, c, cache, env_pool=pool)
  assert pool._envs is envs_before  # the envs were reused, not rebuilt
  assert cache.hits == 2
  assert [r["success_curve"] for r in again] == [r["success_curve"] for r in out]
  np.testing.assert_allclose(
    [r["loss_curve"] for r in again], [r["loss_curve"] for r in out], rtol=1e-5
  )
  with pytest.raises(ValueError, match="camera 'left_cap2' not in the demos"):
    cells_lib.run_bc_group(
      [protocol.Cell("bc", "proj", "metaworld", "drawer-open", "left_cap2", 2, 100)],
      bundle,
      c,
      cache,
      env_pool=pool,
    )
  pool.close()
