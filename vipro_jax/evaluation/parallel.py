"""A sweep's cells spread over N worker processes on one host (`run_parallel`): each worker pinned
to its own T cores (its own XLA, render and BLAS threads), pulling groups of cells from one queue;
results written as `sweep.run_sweep` writes them, so a run resumes and shards the same way.
"""

from __future__ import annotations

import os
import pickle
import queue as queue_lib
import time
import traceback
from typing import Sequence

from vipro_jax import verbosity

# Thread-count variables a worker sets to its T cores before anything starts threads: OpenMP
# (PyTorch when it reads a checkpoint), MKL / OpenBLAS (numpy), llvmpipe (MuJoCo's software GL).
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS")


def available_cores() -> list[int]:
  """Returns: the CPUs this process may run on (a SLURM or cgroup allocation's, when set)."""
  try:
    return sorted(os.sched_getaffinity(0))
  except AttributeError:  # not Linux
    return list(range(os.cpu_count() or 1))


def core_sets(
  workers: int, threads_per_worker: int = 0, cores: Sequence[int] | None = None
) -> list[list[int]]:
  """Disjoint core sets, one per worker.

  Args:
    workers: N >= 1.
    threads_per_worker: T cores each; 0: ``len(cores) // N``.
    cores: the CPUs to split (default `available_cores`).

  Returns:
    N lists of T core ids. ValueError when N x T exceeds the cores (naming both).
  """
  cores = list(available_cores() if cores is None else cores)
  workers = int(workers)
  if workers < 1:
    raise ValueError(f"--workers must be >= 1, got {workers}")
  t = int(threads_per_worker) or len(cores) // workers
  if t < 1 or workers * t > len(cores):
    raise ValueError(
      f"--workers={workers} x --threads_per_worker={max(t, 1)} needs "
      f"{workers * max(t, 1)} cores; this process may use {len(cores)} ({cores[:8]}"
      f"{'...' if len(cores) > 8 else ''})"
    )
  return [cores[i * t : (i + 1) * t] for i in range(workers)]


def pin_worker(cores: Sequence[int]) -> None:
  """Pins this process to ``cores`` and sets the thread-count variables to their number.

  Call it first in a fresh process: XLA sizes its CPU thread pool from the affinity mask when
  JAX starts, and child processes (the envs' render workers) inherit the mask.

  Args:
    cores: core ids.
  """
  if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, set(int(c) for c in cores))
  for k in THREAD_ENV:
    os.environ[k] = str(len(cores))


class _NoBar:
  def update(self, n=1):
    pass


def _worker_main(index: int, cores: list[int], payload: bytes, tasks, events) -> None:
  """A worker process: pin, then import JAX in this (main) thread, then run groups until None."""
  pin_worker(cores)
  try:
    import jax  # noqa: F401  (first import here, in the main thread, after pinning)

    from vipro_jax.evaluation import sweep
    from vipro_jax.evaluation.features import FeatureCache

    verbosity.quiet()
    # Unpickled only now: a config may name functions whose modules import JAX.
    config, spec_of, settings, workdir, save_policy = pickle.loads(payload)
    runner = sweep.DefaultGroupRunner(progress=False, save_policy=save_policy)
    cache = FeatureCache(config.get("feature_cache_dir") or os.path.join(workdir, "features"))
    bundles: dict = {}
  except BaseException:  # noqa: BLE001  (reported to the parent, which stops the sweep)
    events.put(("error", index, None, traceback.format_exc()))
    return
  try:
    while True:
      item = tasks.get()
      if item is None:
        break
      gi, group = item
      ran = [0]
      try:
        sweep._run_groups(
          [group], runner, bundles, spec_of, config, cache, workdir, None, False, _NoBar(), ran,
          settings,
        )  # fmt: skip
      except BaseException:  # noqa: BLE001
        events.put(("error", index, group[0].cell_id, traceback.format_exc()))
        return
      events.put(("done", index, gi, ran[0]))
  finally:
    runner.close()
    events.put(("exit", index, None, None))


def run_parallel(
  config,
  encoders: Sequence[tuple[str, str]],
  workdir: str,
  workers: int,
  threads_per_worker: int = 0,
  shard: tuple[int, int] = (0, 1),
  progress: bool = True,
  validate: bool = True,
  recompute_changed: bool = False,
  save_policy: bool = False,
  recompute_unreadable: bool = False,
) -> dict:
  """Runs this shard's unfinished cells in ``workers`` pinned processes on this host.

  The parent plans, checks settings and validates exactly as `sweep.run_sweep` (nothing is
  started when that fails), then queues the groups in plan order; each worker loads an encoder
  once and keeps its envs across consecutive groups of one task. A cell's result does not depend
  on which worker ran it (the same files as one process with the same ``threads_per_worker``;
  across thread counts XLA's sums may round differently, as across ``embed_batch_size``). A
  failing worker stops the sweep with its traceback; finished cells stay, so a rerun resumes.

  Args:
    config: the sweep config (pickled to the workers; functions in it must be importable).
    encoders: ``[(label, spec)]``.
    workdir: result directory.
    workers: N processes.
    threads_per_worker: T cores each (0: this process's cores // N).
    shard: ``(i, n)`` of the whole sweep (a SLURM array task's); the workers split that shard.
    progress: a progress bar over cells.
    validate, recompute_changed, save_policy, recompute_unreadable: as in `sweep.run_sweep`.

  Returns:
    Counts ``{"total", "skipped", "ran", "workers", "threads_per_worker"}``.
  """
  import multiprocessing as mp

  from tqdm.auto import tqdm

  from vipro_jax.evaluation import sweep

  sets = core_sets(workers, threads_per_worker)
  total, todo, settings, spec_of = sweep.prepare_sweep(
    config, encoders, workdir, shard, validate, recompute_changed, save_policy, recompute_unreadable
  )
  remaining = sum(len(g) for g in todo)
  counts = {
    "total": total,
    "skipped": total - remaining,
    "ran": 0,
    "workers": len(sets),
    "threads_per_worker": len(sets[0]),
  }
  if not todo:
    return counts
  payload = pickle.dumps((config, spec_of, settings, workdir, save_policy))
  ctx = mp.get_context("spawn")  # never fork a process that may hold JAX's threads
  tasks, events = ctx.Queue(), ctx.Queue()
  for gi, g in enumerate(todo):
    tasks.put((gi, list(g)))
  n = min(len(sets), len(todo))
  for _ in range(n):
    tasks.put(None)
  procs = [
    ctx.Process(target=_worker_main, args=(i, sets[i], payload, tasks, events), daemon=True)
    for i in range(n)
  ]
  bar = tqdm(total=remaining, desc=f"cells ({n} workers)", disable=not progress)
  exited: set[int] = set()
  try:
    for p in procs:
      p.start()
    while len(exited) < n:
      try:
        kind, i, what, info = events.get(timeout=1.0)
      except queue_lib.Empty:
        dead = [k for k, p in enumerate(procs) if not p.is_alive() and k not in exited]
        if dead:
          time.sleep(1.0)  # let a dying worker's last message arrive
          if events.empty():
            k = dead[0]
            raise RuntimeError(
              f"evaluation worker {k} (cores {sets[k]}) died with exit code "
              f"{procs[k].exitcode} (killed for memory?); finished cells are kept: rerun to resume"
            ) from None
        continue
      if kind == "done":
        counts["ran"] += info
        bar.update(info)
      elif kind == "exit":
        exited.add(i)
      else:
        where = f" in cell {what}" if what else " at start-up"
        raise RuntimeError(f"evaluation worker {i} (cores {sets[i]}) failed{where}:\n{info}")
  finally:
    bar.close()
    for p in procs:
      if p.is_alive() and len(exited) < n:
        p.terminate()
      p.join(timeout=30)
  return counts
