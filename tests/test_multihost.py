"""Multi-host for real: two processes on this machine form one JAX job (jax.distributed over
localhost, CPU collectives through gloo, one CPU device each).

- Default suite: each process feeds its half of a batch through ``sharding.shard_batch``; jitted
  reductions over the global array see both halves.
- slow: ``python -m experiments.pretrain`` (tiny MoCo-v3 over a small EgoNet build) as two
  processes, each reading a disjoint half of the records, against one process with two devices fed
  the same global batches: the parameters after 3 steps agree within float tolerance.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.checkpoint_reading import raw_checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _env(devices: int):
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
  return env


def _run_all(cmds, env, timeout):
  """Start every command, wait for all with one deadline; kill them all on any failure."""
  procs = [
    subprocess.Popen(
      c, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    for c in cmds
  ]
  outs = []
  try:
    for p in procs:
      out, err = p.communicate(timeout=timeout)
      outs.append((p.returncode, out, err))
      if p.returncode != 0:
        break
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
        p.wait()
  for rc, _out, err in outs:
    assert rc == 0, f"rc {rc}\n{err[-4000:]}"
  assert len(outs) == len(procs)
  return outs


_SUM = textwrap.dedent("""
  import json, sys
  import numpy as np
  from vipro_jax.train import sharding
  pid, port = int(sys.argv[1]), sys.argv[2]
  sharding.initialize_distributed(f"127.0.0.1:{port}", 2, pid)
  import jax, jax.numpy as jnp
  mesh = sharding.make_mesh()
  local = {"x": np.arange(6, dtype=np.float32).reshape(2, 3) + 100 * pid}
  g = sharding.shard_batch(local, mesh)
  total = jax.jit(lambda b: jnp.sum(b["x"], 0), out_shardings=sharding.replicated(mesh))(g)
  print(json.dumps({"devices": jax.device_count(), "local": jax.local_device_count(),
                    "procs": jax.process_count(), "shape": list(g["x"].shape),
                    "sum": np.asarray(total).tolist()}))
""")


def test_two_processes_one_job_global_batch():
  port = _free_port()
  outs = _run_all(
    [[sys.executable, "-c", _SUM, str(i), str(port)] for i in range(2)], _env(1), timeout=600
  )
  want = (np.arange(6).reshape(2, 3) + np.arange(6).reshape(2, 3) + 100).sum(0)
  for _, out, _ in outs:
    r = json.loads(out.strip().splitlines()[-1])
    assert r["devices"] == 2 and r["local"] == 1 and r["procs"] == 2 and r["shape"] == [4, 3]
    np.testing.assert_allclose(r["sum"], want)


# ----------------------------------------------------------------------------------- pretrain
STEPS = 3


def _overrides(data_dir):
  return [
    "--config.data.source=records",
    f"--config.data.data_dir={data_dir}",
    f"--config.num_steps={STEPS}",
    "--config.optim.warmup_steps=1",
    f"--config.checkpoint_every={STEPS}",
    "--config.log_every=1",
  ]


# One process, two devices, fed the global batches of the two-process job: process i's half
# (the loader with process_index=i, process_count=2) on device i.
_REFERENCE = textwrap.dedent("""
  import sys
  import numpy as np
  from absl import flags
  from experiments import pretrain
  from vipro_jax import methods
  from vipro_jax.train import loop
  from vipro_jax.data import loaders

  flags.FLAGS(sys.argv)  # pretrain's own flags: --config, --config.*, --workdir
  config, workdir = pretrain._CONFIG.value, pretrain._WORKDIR.value
  base = methods.get(config.method)

  def halves_ids(pi):
    it = loaders.frame_loader(config.data.data_dir, config.batch_size // 2, config.data.image_size,
                              config.seed, process_index=pi, process_count=2, with_ids=True)
    return {(r, int(f)) for _ in range(3) for b in [next(it)]
            for r, f in zip(b["record_id"], b["frame_index"])}
  a, b = halves_ids(0), halves_ids(1)
  assert a and b and not (a & b), "the two processes' records overlap"

  class TwoHostReference(base):
    def make_data(self, *, start_step=0, process_index=0, process_count=1):
      its = [base.make_data(self, start_step=start_step, process_index=i, process_count=2)
             for i in range(2)]
      while True:
        parts = [next(it) for it in its]
        yield {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

  loop.train(TwoHostReference, config, workdir, progress=False)
""")


@pytest.mark.slow
@pytest.mark.timeout(4000)
def test_pretrain_two_processes_equal_one_process_two_devices(tmp_path):
  import jax

  from data_prep import build_egonet, egonet_lib
  from vipro_jax.data import fake_ego4d

  raw, data = str(tmp_path / "ego4d"), str(tmp_path / "egonet")
  fake_ego4d.write_fake_ego4d(raw, num_videos=4, seconds=4.0, bad_cases=False)
  cfg = egonet_lib.BuildConfig(short_side=48, jpeg_quality=95, shard_size=5)
  build_egonet.build(raw, data, cfg, workers=1, progress=False, log=lambda *_: None)

  config = "--config=experiments/configs/mocov3.py:tiny"
  ref, multi = str(tmp_path / "ref"), str(tmp_path / "multi")
  _run_all(
    [[sys.executable, "-c", _REFERENCE, config, *_overrides(data), f"--workdir={ref}"]],
    _env(2),
    timeout=3000,
  )
  port = _free_port()
  cmds = [
    [
      sys.executable,
      "-m",
      "experiments.pretrain",
      config,
      *_overrides(data),
      f"--workdir={multi}",
      f"--coordinator_address=127.0.0.1:{port}",
      "--num_processes=2",
      f"--process_id={i}",
      "--no_progress",
    ]
    for i in range(2)
  ]
  outs = _run_all(cmds, _env(1), timeout=3000)
  assert "2 devices over 2 processes" in outs[0][2]
  a = jax.tree_util.tree_flatten_with_path(raw_checkpoint(os.path.join(ref, "checkpoints"), STEPS))
  b = jax.tree_util.tree_flatten_with_path(
    raw_checkpoint(os.path.join(multi, "checkpoints"), STEPS)
  )
  assert [p for p, _ in a[0]] == [p for p, _ in b[0]] and len(a[0]) > 10
  for (path, x), (_, y) in zip(a[0], b[0]):
    x, y = np.asarray(x), np.asarray(y)
    np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5, err_msg=jax.tree_util.keystr(path))
  la = [json.loads(s) for s in open(os.path.join(ref, "metrics.jsonl"))]
  lb = [json.loads(s) for s in open(os.path.join(multi, "metrics.jsonl"))]
  assert [r["step"] for r in la] == [r["step"] for r in lb] == list(range(1, STEPS + 1))
  np.testing.assert_allclose([r["loss"] for r in la], [r["loss"] for r in lb], rtol=1e-4)
  assert la[0]["loss"] != la[-1]["loss"]  # it trained
