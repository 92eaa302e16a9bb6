"""Kill and resume, end to end: a SIGKILL inside a checkpoint write (the checkpointer's fault hook)
and inside a sweep's cell (killed from outside), then a restart that ends where an uninterrupted run
does.

- Default suite: the checkpointer alone (a small pytree, one subprocess).
- slow: ``python -m experiments.pretrain`` (tiny MoCo-v3) killed while writing its second
  checkpoint, restarted: it resumes from the first and its final state equals an uninterrupted
  run's bit for bit; ``python -m experiments.evaluate`` (state BC on MetaWorld) killed inside its
  second cell group, restarted: finished cells skipped, the killed ones redone, results equal.
"""

import glob
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from tests.checkpoint_reading import raw_checkpoint
from vipro_jax.train.checkpoint import FAULT_ENV, Checkpointer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(**extra):
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
  env.pop(FAULT_ENV, None)
  env.update(extra)
  return env


def _tree(k):
  return {"w": np.arange(12, dtype=np.float32).reshape(3, 4) * k, "step": np.int32(k)}


def test_checkpoint_killed_mid_write_keeps_the_last_complete_step(tmp_path):
  d = str(tmp_path / "ckpt")
  script = textwrap.dedent(f"""
    import numpy as np
    from vipro_jax.train.checkpoint import Checkpointer
    from tests.test_resume_kill import _tree
    c = Checkpointer({d!r}, keep=3)
    for k in (1, 2, 3):
      c.save(k, _tree(k))
    c.close()
  """)
  r = subprocess.run(
    [sys.executable, "-c", script],
    cwd=ROOT,
    env=_env(**{FAULT_ENV: "2"}),
    capture_output=True,
    timeout=300,
  )
  assert r.returncode == -signal.SIGKILL, r.stderr.decode()[-2000:]
  # Killed inside the write of step 2: its arrays are in a temporary directory, never committed.
  (tmp,) = glob.glob(os.path.join(d, "2.orbax-checkpoint-tmp*"))
  assert any(files for _, _, files in os.walk(tmp))
  assert not os.path.exists(os.path.join(d, "2"))
  c = Checkpointer(d)
  assert c.all_steps() == [1]
  got = c.restore(1, like=_tree(0))
  np.testing.assert_array_equal(got["w"], _tree(1)["w"])
  c.save(2, _tree(2))  # the interrupted step can be written again
  assert c.all_steps() == [1, 2] and not glob.glob(os.path.join(d, "*tmp*"))
  c.close()


# ------------------------------------------------------------------------------------ pretrain
def _pretrain(workdir, cache, **env):
  cmd = [
    sys.executable,
    "-m",
    "experiments.pretrain",
    "--config=experiments/configs/mocov3.py:tiny",
    "--config.num_steps=8",
    "--config.checkpoint_every=3",
    "--config.keep_checkpoints=3",
    "--config.log_every=1",
    f"--workdir={workdir}",
    "--no_progress",
  ]
  # One compile for the three runs: the persistent cache gives the same executable.
  env = _env(
    JAX_ENABLE_COMPILATION_CACHE="true",
    JAX_COMPILATION_CACHE_DIR=cache,
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    **env,
  )
  return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=3000)


def _leaves(tree):
  import jax

  return jax.tree_util.tree_flatten_with_path(tree)[0]


@pytest.mark.slow
@pytest.mark.timeout(4000)
def test_pretrain_killed_mid_checkpoint_resumes_bit_exact(tmp_path):
  cache = str(tmp_path / "jax_cache")
  straight, killed = str(tmp_path / "straight"), str(tmp_path / "killed")
  r = _pretrain(straight, cache)
  assert r.returncode == 0, r.stderr[-3000:]
  r = _pretrain(killed, cache, **{FAULT_ENV: "6"})
  assert r.returncode == -signal.SIGKILL, r.stderr[-3000:]
  ck = os.path.join(killed, "checkpoints")
  assert glob.glob(os.path.join(ck, "6.orbax-checkpoint-tmp*")) and not os.path.exists(
    os.path.join(ck, "6")
  )
  assert not os.path.exists(os.path.join(killed, "encoder"))
  r = _pretrain(killed, cache)
  assert r.returncode == 0, r.stderr[-3000:]
  assert "resumed from step 3" in r.stderr
  a, b = raw_checkpoint(os.path.join(straight, "checkpoints"), 8), raw_checkpoint(ck, 8)
  la, lb = _leaves(a), _leaves(b)
  assert [p for p, _ in la] == [p for p, _ in lb] and len(la) > 10
  for (path, x), (_, y) in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=str(path))
  # The rows the killed run logged past step 3 were dropped and logged again by the resumed run.
  rows = [json.loads(s) for s in open(os.path.join(killed, "metrics.jsonl"))]
  assert [r["step"] for r in rows] == list(range(1, 9))
  fa = json.load(open(os.path.join(straight, "final_metrics.json")))
  fb = json.load(open(os.path.join(killed, "final_metrics.json")))
  assert fa["loss"] == fb["loss"] and fa["step"] == fb["step"] == 8


# ------------------------------------------------------------------------------------ evaluate
def _evaluate_cmd(workdir, demo_dir):
  return [
    sys.executable,
    "-m",
    "experiments.evaluate",
    "--config=experiments/configs/eval_bc.py:state_tiny",
    f"--config.demo_dir={demo_dir}",
    "--config.suites.metaworld.tasks=('drawer-open',)",
    "--config.only_suites=metaworld",
    "--config.demos=(2,)",
    "--config.seeds=(100,125)",
    "--config.vmap_seeds=False",
    "--config.bc.hidden=(16,16)",
    "--config.bc.num_steps=200",
    "--config.bc.eval_every=100",
    "--config.eval.num_episodes=2",
    "--config.eval.num_envs=2",
    "--config.eval.max_steps=20",
    f"--workdir={workdir}",
    "--no_progress",
  ]


def _results(workdir):
  from vipro_jax import protocol

  out = {}
  for r in protocol.load_results(workdir):
    r = dict(r)
    r.pop("timing")
    out[r["cell_id"]] = r
  return out


@pytest.mark.slow
@pytest.mark.timeout(4000)
def test_evaluate_killed_mid_cell_resumes_same_results(tmp_path):
  pytest.importorskip("metaworld")
  from data_prep.make_demos import make_task_demos

  demo_dir = str(tmp_path / "demos")
  make_task_demos(
    "metaworld",
    "drawer-open",
    demo_dir,
    num_demos=2,
    seed=0,
    cameras=["top_cap2"],
    pixels=False,
    num_envs=2,
    progress=False,
  )
  straight, killed = str(tmp_path / "straight"), str(tmp_path / "killed")
  env = _env(MUJOCO_GL="egl")
  r = subprocess.run(
    _evaluate_cmd(straight, demo_dir), cwd=ROOT, env=env, capture_output=True, text=True
  )
  assert r.returncode == 0, r.stderr[-3000:]
  want = _results(straight)
  assert len(want) == 2
  # Killed from outside (as a scheduler would) once the first cell's result is on disk: the kill
  # lands inside the second cell (BC training or its evaluation).
  p = subprocess.Popen(
    _evaluate_cmd(killed, demo_dir),
    cwd=ROOT,
    env=env,
    stdout=subprocess.DEVNULL,
    stderr=subprocess.PIPE,
    text=True,
  )
  try:
    deadline = time.time() + 3000
    while len(glob.glob(os.path.join(killed, "results", "**", "*.json"), recursive=True)) < 1:
      assert p.poll() is None, p.stderr.read()[-3000:]
      assert time.time() < deadline
      time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait(60)
  finally:
    if p.poll() is None:
      p.kill()
  first = _results(killed)
  assert len(first) == 1, "the kill was meant to land inside the second cell"
  r = subprocess.run(
    _evaluate_cmd(killed, demo_dir), cwd=ROOT, env=env, capture_output=True, text=True
  )
  assert r.returncode == 0, r.stderr[-3000:]
  assert "cells: 2 in shard, 1 already done, 1 run" in r.stdout
  got = _results(killed)
  assert got.keys() == want.keys()
  for k in want:
    assert got[k] == want[k], k
