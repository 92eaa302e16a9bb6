"""Cells spread over worker processes (`vipro_jax.evaluation.parallel`): a tiny sweep with two
workers writes the same result files (except timing) as one, resumes, and pins each worker.
"""

import json
import multiprocessing as mp
import os

import pytest

from tests.test_deploy import _config, _demos, _export_encoder
from vipro_jax import protocol
from vipro_jax.evaluation import parallel


def test_core_sets_split_and_refuse():
  assert parallel.core_sets(2, 1, cores=[4, 5, 6]) == [[4], [5]]
  assert parallel.core_sets(2, 0, cores=[0, 1, 2, 3, 4]) == [[0, 1], [2, 3]]
  assert parallel.core_sets(1, 0, cores=[3]) == [[3]]
  with pytest.raises(ValueError, match="--workers=3 x --threads_per_worker=1 needs 3 cores"):
    parallel.core_sets(3, 0, cores=[0, 1])
  with pytest.raises(ValueError, match="needs 4 cores; this process may use 2"):
    parallel.core_sets(2, 2, cores=[0, 1])
  with pytest.raises(ValueError, match="--workers must be >= 1"):
    parallel.core_sets(0)


def _pinned_report(cores, q):
  parallel.pin_worker(cores)
  q.put((sorted(os.sched_getaffinity(0)), os.environ["LP_NUM_THREADS"]))


def test_pin_worker_sets_affinity_and_threads():
  core = parallel.available_cores()[-1]
  ctx = mp.get_context("spawn")
  q = ctx.Queue()
  p = ctx.Process(target=_pinned_report, args=([core], q))
  p.start()
  got = q.get(timeout=60)
  p.join(timeout=60)
  assert got == ([core], "1")


def _results(work):
  """``{relative path: result without its timing}`` of every result JSON under ``work``."""
  out = {}
  root = os.path.join(work, "results")
  for d, _, files in os.walk(root):
    for name in files:
      path = os.path.join(d, name)
      with open(path) as f:
        r = json.load(f)
      r.pop("timing")
      out[os.path.relpath(path, root)] = r
  return out


def test_two_workers_write_what_one_writes_and_resume(tmp_path):
  if len(parallel.available_cores()) < 2:
    pytest.skip("needs 2 cores")
  demo_dir = str(tmp_path / "demos")
  _demos(demo_dir)
  spec = _export_encoder(str(tmp_path / "encoder"))
  c = _config(demo_dir)
  c.demos = (2, 3)  # two groups of two seeds: one per worker
  enc = [("tiny", spec)]
  one = parallel.run_parallel(c, enc, str(tmp_path / "w1"), 1, 1, progress=False)
  two = parallel.run_parallel(c, enc, str(tmp_path / "w2"), 2, 1, progress=False)
  assert one["ran"] == two["ran"] == 4 and two["workers"] == 2 and one["workers"] == 1
  r1, r2 = _results(str(tmp_path / "w1")), _results(str(tmp_path / "w2"))
  assert len(r1) == 4 and r1 == r2
  assert {r["encoder_forward"] for r in r1.values()} == {"folded+winograd/xla"}
  # Resumable as the sweep: the lost results of one group (both seeds train in one vmap) are the
  # only cells that run again.
  for r in r2.values():
    if r["cell"]["num_demos"] == 3:
      os.remove(protocol.result_path(str(tmp_path / "w2"), protocol.Cell(**r["cell"])))
  again = parallel.run_parallel(c, enc, str(tmp_path / "w2"), 2, 1, progress=False)
  assert again == {"total": 4, "skipped": 2, "ran": 2, "workers": 2, "threads_per_worker": 1}
  assert _results(str(tmp_path / "w2")) == r1
  # A worker's failure stops the sweep with its cell and traceback.
  c.demo_dir = str(tmp_path / "nowhere")
  with pytest.raises(ValueError, match="no demos"):  # validated in the parent, before any start
    parallel.run_parallel(c, enc, str(tmp_path / "w3"), 2, 1, progress=False)
