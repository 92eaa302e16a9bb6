"""PPO through the protocol's cell runner on the real native MetaWorld env (drawer-open), true-state
input (no rendering): the pipeline runs end to end and the dense return rises.

Calibrated at load ~4 on 2 cores (37 s): deterministic-evaluation return 121 at iteration 0,
306 at iteration 7 (max of the last three 307); collected return 121 -> 204. The thresholds below
(1.5x and 1.25x) leave room for run-to-run float differences while a broken update, a wrong
reward / done wiring, or inputs that do not reach the policy would fail them.
"""

import numpy as np
import pytest

pytest.importorskip("metaworld")

from experiments.configs import eval_ppo  # noqa: E402
from vipro_jax import protocol  # noqa: E402
from vipro_jax.evaluation import cells as cells_lib  # noqa: E402


@pytest.mark.slow  # about 60-70 s on 2 cores; `make test-slow`
def test_ppo_state_cell_real_metaworld_learns():
  c = eval_ppo.get_config("state_tiny")
  cell = protocol.Cell("ppo", "state", "metaworld", "drawer-open", "top_cap2", 0, 100)
  bundle = cells_lib.load_encoder_bundle("state", "state")
  r = cells_lib.run_ppo_cell(cell, bundle, c)
  n = c.ppo.num_iterations
  assert r["eval_horizon"] == 100 and r["num_eval_episodes"] == 8
  assert len(r["success_curve"]) == n and all(0.0 <= s <= 1.0 for s in r["success_curve"])
  for m in r["metrics"]:
    assert all(np.isfinite(v) for v in m.values()), m
    assert m["kl"] >= 0.0 and 0.0 <= m["clip_frac"] <= 1.0
  assert r["lr_curve"] == pytest.approx([3e-3] * n)
  ev, tr = np.asarray(r["eval_return_curve"]), np.asarray(r["train_return_curve"])
  # MetaWorld v3 drawer-open rewards lie in [0, 10] per step.
  assert np.all(tr > 0) and np.all(tr <= 10 * 100) and np.all(ev > 0) and np.all(ev <= 10 * 100)
  assert ev[-3:].max() > 1.5 * ev[0], ev
  assert tr[-2:].mean() > 1.25 * tr[:2].mean(), tr
