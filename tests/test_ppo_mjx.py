"""brax PPO on real MJX physics (the tiny config's CPU smoke run): it completes and its
deterministic evaluation return improves. Slow: it compiles `mjx.step` twice (training and
evaluation), minutes each on this CPU; run with
`pytest tests/test_ppo_mjx.py -m slow -q -p no:cacheprovider`.
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
@pytest.mark.timeout(3 * 3600)
def test_tiny_ppo_mjx_completes_and_improves_return(tmp_path):
  env = dict(os.environ, PYTHONPATH=ROOT)
  # One CPU device: brax splits envs over local devices (the suite's conftest forces 8).
  env["XLA_FLAGS"] = ""
  cmd = [
    sys.executable,
    "-m",
    "experiments.train_ppo_mjx",
    "--config=experiments/configs/ppo_mjx.py:tiny",
    "--config.suite=metaworld",
    "--config.task=drawer-open",
    f"--workdir={tmp_path}",
  ]
  out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr[-4000:]
  (result_file,) = list((tmp_path / "results").rglob("*.json"))
  res = json.loads(result_file.read_text())
  assert res["backend"] == "mjx" and res["cell"]["method"] == "ppo_mjx"
  returns = [p["return"] for p in res["curve"]]
  assert len(returns) == 3, res["curve"]
  assert returns[-1] > returns[0], returns
  assert (tmp_path / "checkpoints").is_dir()
