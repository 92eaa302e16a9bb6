"""What a BC sweep will cost on this host before it runs (``experiments.evaluate --dry_run``):
`estimate_sweep` counts cells and frames and times a short calibration of the real pieces (encoder
load and compiles, demo embedding, BC steps, the rollout loop) per encoder and suite.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import time
from typing import Sequence

from vipro_jax import verbosity
from vipro_jax.evaluation import parallel


def _demo_length(config, cell, horizon: int) -> int:
  from vipro_jax.data import demos as demo_io

  man = demo_io.read_manifest(demo_io.task_dir(config.demo_dir, cell.suite, cell.task))
  lengths = [int(e.get("length", 0)) for e in (man or {}).get("episodes", [])]
  return max(lengths) if lengths and min(lengths) > 0 else horizon


def calibrate(config, cell, spec: str, num_cells: int, budget_s: float) -> dict:
  """Times the pieces of one BC group of ``num_cells`` seeds of ``cell``'s setting, in this process.

  Args:
    config: the sweep config.
    cell: a cell of the group (suite, task, camera).
    spec: its encoder spec.
    num_cells: K seeds trained and evaluated together.
    budget_s: about how long to spend (the rollout loop takes what is left).

  Returns:
    Seconds and rates: ``load_s``, ``embed_compile_s``, ``embed_fps`` (demo batches),
    ``bc_compile_s``, ``bc_steps_per_s``, ``loop_compile_s``, ``loop_steps_per_s`` (all slots
    stepping together), ``slots``, ``horizon``, ``seconds`` (the calibration's own wall time).
  """
  import jax
  import jax.numpy as jnp
  import numpy as np

  from vipro_jax.evaluation import cells as cells_lib
  from vipro_jax.evaluation.features import embed_frames
  from vipro_jax.evaluation.rollout import run_episodes
  from vipro_jax.policies import bc as bc_lib

  t_start = time.perf_counter()
  out: dict = {"suite": cell.suite, "encoder": spec}
  t0 = time.perf_counter()
  bundle = cells_lib.load_encoder_bundle(
    spec,
    cell.encoder,
    image_size=int(config.image_size),
    seed=int(config.encoder_seed),
    allow_torchscript=bool(config.allow_torchscript),
    forward=str(config.get("encoder_forward", "deployed")),
  )
  out["load_s"] = time.perf_counter() - t0
  out["forward"] = bundle.forward
  size = int(config.image_size)
  rng = np.random.default_rng(0)
  out["embed_compile_s"], out["embed_fps"] = 0.0, math.inf
  if bundle.uses_pixels:
    b = int(config.embed_batch_size)
    frames = rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8)
    t0 = time.perf_counter()
    feat = embed_frames(bundle.embed_fn, frames[:1], b)
    out["embed_compile_s"] = time.perf_counter() - t0
    reps, t0 = 0, time.perf_counter()
    while reps < 2 or (reps < 20 and time.perf_counter() - t0 < 0.15 * budget_s):
      feat = embed_frames(bundle.embed_fn, frames, b)
      reps += 1
    out["embed_fps"] = reps * b / (time.perf_counter() - t0)
    dim = int(feat.shape[-1])
  else:
    dim = None

  episodes = int(config.eval.num_episodes)
  slots = cells_lib.eval_slots(config, num_cells * episodes)
  envs = cells_lib.make_env_groups(cell, config, slots, render=bundle.uses_pixels)
  try:
    horizon = cells_lib._horizon(envs, config)
    o = envs[0].reset([0] * envs[0].num_envs)
    proprio_dim = int(o["proprio"].shape[-1])
    dim = dim if dim is not None else int(o["state"].shape[-1])
    action_dim = int(envs[0].action_dim)
    hyper = bc_lib.BCHyper.from_config(config.bc)
    steps = max(1, min(200, hyper.eval_every))
    short = dataclasses.replace(hyper, num_steps=steps, eval_every=steps)
    rows = 64
    x = rng.standard_normal((rows, dim + proprio_dim)).astype(np.float32)
    y = rng.uniform(-1, 1, (rows, action_dim)).astype(np.float32)
    keys = jnp.stack([jax.random.key(i) for i in range(num_cells)])
    t0 = time.perf_counter()
    res = bc_lib.train_bc(x, y, keys, short)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = bc_lib.train_bc(x, y, keys, short)
    again = time.perf_counter() - t0
    out["bc_compile_s"] = max(0.0, first - again)
    out["bc_steps_per_s"] = steps / max(again, 1e-9)

    # The rollout loop as run_bc_group runs it: embed + the K heads' actions per step.
    policy_actions = cells_lib._bc_policy_actions(action_dim, hyper)
    params, stats = res.state.params, res.state.batch_stats

    def actor(obs, slot_cell, key):
      f = cells_lib._features_of(bundle, obs, cell.camera)
      return {
        "action": policy_actions(
          params, stats, f, jnp.asarray(obs["proprio"], jnp.float32), slot_cell
        )
      }

    seeds = np.arange(slots)
    t0 = time.perf_counter()
    run_episodes(envs, actor, seeds, horizon=2)
    out["loop_compile_s"] = time.perf_counter() - t0
    left = budget_s - (time.perf_counter() - t_start)
    # Step time from 2 steps, then as many steps as the budget leaves (at least 3, within one
    # episode's horizon).
    per = out["loop_compile_s"] / 2
    n = int(max(3, min(horizon, left / max(per, 1e-3))))
    t0 = time.perf_counter()
    run_episodes(envs, actor, seeds, horizon=n)
    out["loop_steps_per_s"] = n / (time.perf_counter() - t0)
  finally:
    for e in envs:
      e.close()
  out.update(slots=slots, horizon=horizon, proprio_dim=proprio_dim)
  out["seconds"] = time.perf_counter() - t_start
  return out


def _calibrate_main(cores, payload: bytes, results) -> None:
  """Spawned calibration process: pinned to a worker's cores before JAX starts."""
  import traceback

  parallel.pin_worker(cores)
  try:
    import jax  # noqa: F401  (main thread, after pinning)

    verbosity.quiet()
    config, cell, spec, k, budget = pickle.loads(payload)
    results.put(("ok", calibrate(config, cell, spec, k, budget)))
  except BaseException:  # noqa: BLE001  (reported to the parent)
    results.put(("error", traceback.format_exc()))


def _calibrate_pinned(cores, config, cell, spec, k, budget_s) -> dict:
  import multiprocessing as mp

  ctx = mp.get_context("spawn")
  q = ctx.Queue()
  p = ctx.Process(
    target=_calibrate_main, args=(cores, pickle.dumps((config, cell, spec, k, budget_s)), q)
  )
  p.start()
  try:
    status, payload = q.get(timeout=max(600.0, 20 * budget_s))
  finally:
    p.join(timeout=60)
  if status != "ok":
    raise RuntimeError(f"--dry_run calibration failed:\n{payload}")
  return payload


def _group_cost(cal: dict, config, group, demo_frames_new: int) -> dict:
  """Seconds of one group after the process's one-time costs."""
  hyper_steps = int(config.bc.num_steps)
  points = hyper_steps // int(config.bc.eval_every)
  k = len(group)
  episodes = int(config.eval.num_episodes)
  rounds = math.ceil(k * episodes / cal["slots"])
  eval_s = points * rounds * cal["horizon"] / cal["loop_steps_per_s"]
  bc_s = hyper_steps / cal["bc_steps_per_s"]
  demo_s = demo_frames_new / cal["embed_fps"]
  return {"eval_s": eval_s, "bc_s": bc_s, "demo_s": demo_s, "total_s": eval_s + bc_s + demo_s}


def estimate_sweep(
  config,
  encoders: Sequence[tuple[str, str]],
  workdir: str,
  shard: tuple[int, int] = (0, 1),
  workers: int = 1,
  threads_per_worker: int = 0,
  budget_s: float = 30.0,
  calibrations: dict | None = None,
) -> dict:
  """Cells, frames and the estimated wall time of this shard's unfinished BC cells.

  One calibration (`calibrate`, about ``budget_s`` split over the (encoder, suite) pairs) per
  encoder and suite on the first group of that pair, in a process pinned to one worker's cores
  when ``workers`` or ``threads_per_worker`` is set. The estimate: per process once per encoder
  its load and compiles; per group demo frames not embedded before (cache hits on disk are not
  checked: an upper bound) at the embedding rate, ``bc.num_steps`` at the BC rate, and
  ``points x rounds x horizon`` loop steps at the loop rate (every episode to the horizon);
  groups taken from one queue by ``workers`` processes (contention between them is not
  modelled). Nothing is written.

  Args:
    config: the sweep config (``method`` bc).
    encoders: ``[(label, spec)]``.
    workdir: results directory (finished cells are left out).
    shard: ``(i, n)``.
    workers: N processes (`vipro_jax.evaluation.parallel`).
    threads_per_worker: T cores each (0: cores // N).
    budget_s: calibration budget in seconds.
    calibrations: ``{(label, suite): calibrate() dict}`` to use instead of measuring (tests).

  Returns:
    ``{"cells", "done", "groups", "demo_frames", "eval_frames", "calibrations", "estimated_s",
    "per_group", "workers", "threads_per_worker"}``.
  """
  from vipro_jax.evaluation import parallel, sweep

  if config.method != "bc":
    raise ValueError(f"--dry_run estimates BC sweeps; this one's method is {config.method!r}")
  groups = sweep.plan(config, encoders, shard)
  excluded = sweep.not_cell_settings(config, encoders)
  settings = {label: sweep.cell_settings(config, spec, excluded) for label, spec in encoders}
  todo = sweep._check_settings(workdir, groups, settings, recompute=False, excluded=excluded)
  total = sum(len(g) for g in groups)
  spec_of = dict(encoders)
  pinned = workers > 1 or threads_per_worker > 0
  sets = parallel.core_sets(workers, threads_per_worker) if pinned else None
  pairs = []
  for g in todo:
    key = (g[0].encoder, g[0].suite)
    if key not in pairs:
      pairs.append(key)
  cals = dict(calibrations or {})
  each = budget_s / max(1, len(pairs))
  for key in pairs:
    if key in cals:
      continue
    g = next(g for g in todo if (g[0].encoder, g[0].suite) == key)
    args = (config, g[0], spec_of[key[0]], len(g), each)
    cals[key] = _calibrate_pinned(sets[0], *args) if pinned else calibrate(*args)
  seen: set = set()
  per_group, demo_total, eval_total = [], 0, 0
  for g in todo:
    c0 = g[0]
    cal = cals[(c0.encoder, c0.suite)]
    new = 0
    if spec_of[c0.encoder] != "state":
      length = _demo_length(config, c0, cal["horizon"])
      for i in range(c0.num_demos):
        ep = (c0.encoder, c0.suite, c0.task, c0.camera, i)
        if ep not in seen:
          seen.add(ep)
          new += length
    cost = _group_cost(cal, config, g, new)
    points = int(config.bc.num_steps) // int(config.bc.eval_every)
    frames = points * len(g) * int(config.eval.num_episodes) * cal["horizon"]
    demo_total += new
    eval_total += frames
    per_group.append({"group": c0.cell_id.rsplit("/", 1)[0], "cells": len(g), **cost})
  # List scheduling over the workers in queue order; a worker's first group of an encoder also
  # pays that encoder's load and compiles.
  n = len(sets) if sets else 1
  free = [0.0] * n
  loaded: list[set] = [set() for _ in range(n)]
  for g, cost in zip(todo, per_group):
    w = min(range(n), key=free.__getitem__)
    cal = cals[(g[0].encoder, g[0].suite)]
    once = 0.0
    if g[0].encoder not in loaded[w]:
      loaded[w].add(g[0].encoder)
      once = cal["load_s"] + cal["embed_compile_s"] + cal["bc_compile_s"] + cal["loop_compile_s"]
    free[w] += once + cost["total_s"]
  return {
    "cells": total,
    "done": total - sum(len(g) for g in todo),
    "groups": len(todo),
    "demo_frames": demo_total,
    "eval_frames": eval_total,
    "calibrations": {f"{k[0]}/{k[1]}": v for k, v in cals.items()},
    "estimated_s": max(free) if todo else 0.0,
    "per_group": per_group,
    "workers": n,
    "threads_per_worker": len(sets[0]) if sets else len(parallel.available_cores()),
    "shard": list(shard),
    "host": os.uname().nodename if hasattr(os, "uname") else "",
    "load": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
  }


def _hms(s: float) -> str:
  if s < 90:
    return f"{s:.0f} s"
  if s < 5400:
    return f"{s / 60:.1f} min"
  return f"{s / 3600:.1f} h"


def format_estimate(est: dict) -> str:
  """The dry run's printout.

  Args:
    est: `estimate_sweep`'s dict.

  Returns:
    Lines of text.
  """
  lines = [
    f"dry run, shard {est['shard'][0]}/{est['shard'][1]}: {est['cells']} cells, {est['done']} "
    f"already done, {est['groups']} groups to run",
    f"frames: {est['demo_frames']:,} demo frames to embed (cache not checked), "
    f"{est['eval_frames']:,} evaluation frames (every episode to its horizon)",
  ]
  for name, c in est["calibrations"].items():
    lines.append(
      f"calibration {name} ({c['forward']}, {c['seconds']:.0f} s): load {c['load_s']:.1f} s, "
      f"embed {c['embed_fps']:.1f} frames/s (compile {c['embed_compile_s']:.1f} s), BC "
      f"{c['bc_steps_per_s']:.0f} steps/s (compile {c['bc_compile_s']:.1f} s), loop "
      f"{c['loop_steps_per_s'] * c['slots']:.1f} frames/s over {c['slots']} envs "
      f"(first steps {c['loop_compile_s']:.1f} s)"
    )
  if est["per_group"]:
    g = max(est["per_group"], key=lambda x: x["total_s"])
    lines.append(
      f"largest group {g['group']} ({g['cells']} cells): {_hms(g['total_s'])} (evaluation "
      f"{_hms(g['eval_s'])}, BC {_hms(g['bc_s'])}, demo features {_hms(g['demo_s'])})"
    )
  lines.append(
    f"estimated wall time: {_hms(est['estimated_s'])} with {est['workers']} worker(s) x "
    f"{est['threads_per_worker']} core(s) on this host (load {est['load']:.2f} now)"
  )
  return "\n".join(lines)
