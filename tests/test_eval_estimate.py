"""``--dry_run``'s estimate (`vipro_jax.evaluation.estimate`): counts that follow from the config,
and an estimated wall time within 2x of the same tiny sweep measured in a fresh process.
"""

import json
import os
import subprocess
import sys

import pytest

from tests.test_deploy import ROOT, _config, _demos, _export_encoder
from vipro_jax.evaluation import estimate

_DRIVER = """
import json, sys, time
from tests.test_deploy import _config
from vipro_jax.evaluation import estimate, sweep
mode, demo_dir, spec, work = sys.argv[1:]
c = _config(demo_dir)
if mode == "estimate":
  est = estimate.estimate_sweep(c, [("tiny", spec)], work, budget_s=10.0)
  print(json.dumps({"s": est["estimated_s"], "text": estimate.format_estimate(est)}))
else:
  t = time.perf_counter()
  sweep.run_sweep(c, [("tiny", spec)], work, progress=False)
  print(json.dumps({"s": time.perf_counter() - t}))
"""


def _fake_calibration(**kw):
  cal = dict(
    forward="plain/default",
    seconds=1.0,
    load_s=1.0,
    embed_compile_s=2.0,
    embed_fps=10.0,
    bc_compile_s=3.0,
    bc_steps_per_s=100.0,
    loop_compile_s=4.0,
    loop_steps_per_s=2.0,
    slots=4,
    horizon=12,
  )
  cal.update(kw)
  return cal


def test_counts_and_arithmetic(tmp_path):
  demo_dir = str(tmp_path / "demos")
  _demos(demo_dir)  # 3 episodes of 12 steps
  c = _config(demo_dir)  # 2 seeds x 1 demo count: one group; 200 BC steps, 2 points x 4 episodes
  cals = {("tiny", "metaworld"): _fake_calibration()}
  est = estimate.estimate_sweep(c, [("tiny", "scratch:x")], str(tmp_path / "w"), calibrations=cals)
  assert (est["cells"], est["done"], est["groups"]) == (2, 0, 1)
  assert est["demo_frames"] == 3 * 12
  assert est["eval_frames"] == 2 * 2 * 4 * 12
  # once: 1 + 2 + 3 + 4; demo 36 / 10; BC 200 / 100; eval 2 points x 2 rounds x 12 steps / 2.
  assert est["estimated_s"] == pytest.approx(10 + 3.6 + 2 + 24)
  assert "estimated wall time: 40 s with 1 worker(s)" in estimate.format_estimate(est)
  c.method = "ppo"
  with pytest.raises(ValueError, match="estimates BC sweeps"):
    estimate.estimate_sweep(c, [("tiny", "scratch:x")], str(tmp_path / "w"), calibrations=cals)


# A timing check across two processes run one after the other: it held at load 8.7 (estimate 8.4 s,
# measured 11.9 s) and failed at load 28 (14 s vs 68 s, the load rising between them), so it runs
# with `make test-slow` on a quiet machine, not in the default suite.
@pytest.mark.slow
def test_estimate_within_2x_of_a_measured_tiny_cell(tmp_path):
  demo_dir = str(tmp_path / "demos")
  _demos(demo_dir)
  spec = _export_encoder(str(tmp_path / "encoder"))
  env = dict(os.environ, PYTHONPATH=ROOT)
  out = {}
  for mode in ("run", "estimate"):  # each in a fresh process: its own compiles
    p = subprocess.run(
      [sys.executable, "-c", _DRIVER, mode, demo_dir, spec, str(tmp_path / mode)],
      cwd=ROOT,
      env=env,
      capture_output=True,
      text=True,
      timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out[mode] = json.loads(p.stdout.strip().splitlines()[-1])
  ratio = out["estimate"]["s"] / out["run"]["s"]
  assert 0.5 <= ratio <= 2.0, f"measured {out['run']['s']:.1f} s; {out['estimate']['text']}"
  assert not os.path.exists(str(tmp_path / "estimate" / "results"))  # a dry run writes nothing


def test_eval_slots_cap_and_all_in_flight(tmp_path):
  from vipro_jax.evaluation import cells as cells_lib

  c = _config(str(tmp_path))
  c.eval.num_envs = 4
  assert cells_lib.eval_slots(c, 150) == 4 and cells_lib.eval_slots(c, 3) == 3
  c.eval.num_envs = 0  # every episode of the evaluation in flight at once
  assert cells_lib.eval_slots(c, 150) == 150 and cells_lib.eval_slots(c, 0) == 1
