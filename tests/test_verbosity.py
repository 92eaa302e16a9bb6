"""Entry points print their own lines: library chatter and known-harmless warnings are quiet by
default and come back with absl's ``--verbosity``."""

import logging
import os
import re
import subprocess
import sys
import textwrap

from tests.test_tables import R
from vipro_jax import protocol, verbosity

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_LOG_LINE = re.compile(r"^[IWEF]\d{4} \d\d:\d\d:\d\d", re.M)

TPU = (
  "Unable to initialize backend 'tpu': INTERNAL: Failed to open libtpu.so: libtpu.so: "
  "cannot open shared object file: No such file or directory"
)
ORBAX = (
  "[process=%d][thread=%s][operation_id=%s] _SignalingThread.join() waiting for signals (%r) "
  "blocking the main thread will slow down blocking save times."
)


def _record(msg, args=(), name="jax._src.xla_bridge", level=logging.INFO):
  return logging.LogRecord(name, level, __file__, 1, msg, args, None)


def test_filter_drops_the_known_harmless_records_only():
  assert verbosity.is_harmless(_record(TPU))
  assert verbosity.is_harmless(_record(ORBAX, (0, "MainThread", "1", ["a"]), name="absl"))
  gpu = "An NVIDIA GPU may be present on this machine, but a CUDA-enabled jaxlib is not installed."
  assert verbosity.is_harmless(_record(gpu, level=logging.WARNING))
  for msg, args in [
    ("Unable to read manifest %s", ("x.json",)),
    ("backend 'tpu' initialised", ()),
    ("checkpoint %d saved", (3,)),
  ]:
    assert not verbosity.is_harmless(_record(msg, args))
  bad = _record("%d frames", ("not a number",))  # a malformed record is passed on, not hidden
  assert not verbosity.is_harmless(bad)
  f = verbosity.HarmlessFilter()
  assert not f.filter(_record(TPU)) and f.filter(_record("epoch 1 done"))


# A stand-in entry point that makes each kind of noise the real ones make (jax's platform probe,
# orbax's INFO through absl, MetaWorld's expert warning, also in a spawned worker) besides a
# warning of its own, which must always be shown.
_SCRIPT = textwrap.dedent(
  f"""
  import logging, multiprocessing as mp
  import numpy as np
  from absl import app
  from absl import logging as absl_logging

  def work(_):
    from metaworld.policies.policy import move
    move(np.zeros(3), np.full(3, 10.0), 10.0)
    return 0

  def main(argv):
    from vipro_jax import verbosity
    verbosity.quiet()
    logging.getLogger("jax._src.xla_bridge").info({TPU!r})
    absl_logging.info({ORBAX!r}, 0, "MainThread", "7", ["commit"])
    absl_logging.info("library progress line")
    work(0)
    with mp.get_context("spawn").Pool(1) as pool:
      pool.map(work, [0])
    absl_logging.warning("a warning of the entry point itself")
    print("result line")

  if __name__ == "__main__":
    app.run(main)
  """
)


def _run(args, **kw):
  env = dict(os.environ, PYTHONPATH=ROOT)
  env.pop("PYTHONWARNINGS", None)
  env.pop("TF_CPP_MIN_LOG_LEVEL", None)
  return subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, **kw)


def test_noise_is_quiet_by_default_and_comes_back_with_verbosity(tmp_path):
  script = tmp_path / "entry.py"
  script.write_text(_SCRIPT)
  p = _run([sys.executable, str(script)])
  assert p.returncode == 0, p.stderr[-2000:]
  assert "result line" in p.stdout
  assert "a warning of the entry point itself" in p.stderr
  for noise in ("Unable to initialize backend", "_SignalingThread", "library progress line"):
    assert noise not in p.stderr, p.stderr
  assert "Constant(s) may be too high" not in p.stderr, p.stderr  # parent and spawned worker

  p = _run([sys.executable, str(script), "--verbosity=1"])
  assert p.returncode == 0, p.stderr[-2000:]
  for noise in ("Unable to initialize backend", "_SignalingThread", "library progress line"):
    assert noise in p.stderr, p.stderr
  assert p.stderr.count("Constant(s) may be too high") == 2, p.stderr


def test_a_real_entry_point_prints_no_log_lines_by_default(tmp_path):
  d = tmp_path / "run"
  for r in [R("vipro", "metaworld", "drawer-open", "top_cap2", s, 0.5) for s in (100, 125)]:
    protocol.atomic_write_json(protocol.result_path(str(d), protocol.Cell(**r["cell"])), r)
  cmd = [sys.executable, "-m", "experiments.tables", f"--results={d}", f"--out={tmp_path}/o"]
  p = _run(cmd)  # the figure too: matplotlib logs while it loads
  assert p.returncode == 0, p.stderr[-2000:]
  assert "### Table IV" in p.stdout and not _LOG_LINE.search(p.stderr), p.stderr[-2000:]
  p = _run([*cmd, "--verbosity=2"])  # matplotlib's lines are DEBUG: absl's level 2
  assert p.returncode == 0 and _LOG_LINE.search(p.stderr), p.stderr[-2000:]


def test_a_bc_sweep_imports_neither_brax_nor_mjx():
  # brax imports mujoco.mjx, whose import prints "Failed to import warp" on machines without
  # NVIDIA's warp: a BC sweep needs neither, so its output stays clean.
  code = textwrap.dedent(
    """
    import sys
    from experiments.configs import eval_bc
    from vipro_jax.evaluation import sweep
    from vipro_jax.envs import native
    sweep.config_reads(eval_bc.get_config("tiny"), [("s", "scratch:resnet18:width=8,image_size=32")])
    print(sorted(m for m in ("brax", "mujoco.mjx") if m in sys.modules))
    """
  )
  p = _run([sys.executable, "-c", code])
  assert p.returncode == 0, p.stderr[-2000:]
  assert p.stdout.strip().splitlines()[-1] == "[]", p.stdout
  assert "warp" not in p.stdout + p.stderr
