r"""Environment throughput: native steps/s (with / without rendering, per camera), render fps, MJX.

  python -m experiments.benchmarks.env_throughput --suite=metaworld --task=drawer-open \
      [--num_envs=1,2,8] [--threads=1,2] [--image_size=256] [--steps=200] \
      [--mjx_batches=1,64] [--mjx_steps=3] [--mjx_reps=3] [--solver_iterations=0] [--no_mjx]
      [--no_native] [--gpu] [--out=results.json]

Measures, each after a warm-up:
* native env steps/s without and with rendering (first camera) for each (num_envs, threads or
  processes) combination (task logic included), and raw `mj_step` physics steps/s of one env
  (frame_skip substeps = one env step);
* native env steps/s with rendering of ONE camera, for each camera, and render fps (frames/s of
  `BatchRenderer.render` alone) at --image_size;
* MJX: env steps/s of the pure-JAX env (`jax_env.batched_rollout`: physics AND task logic, one
  jitted `lax.scan` of --mjx_steps vmapped steps, median of --mjx_reps) at each batch in
  --mjx_batches, compile time separately, and the ratio to the native backend's one-env,
  one-thread env steps/s (`native_env_steps_per_s_n1_thr1_norender`, task logic included); plus
  with --mjx_api, `MjxBatchedEnv.step` (host actions in, host obs out) at the first batch.
`--gpu` uses the defaults for a lent accelerator (MJX batches 1, 64, 1024, 4096; 20 steps).
"""

from __future__ import annotations

import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

FLAGS = flags.FLAGS
flags.DEFINE_string("suite", "metaworld", "suite")
flags.DEFINE_string("task", "drawer-open", "task")
flags.DEFINE_list("num_envs", ["1", "4"], "native batch sizes")
flags.DEFINE_list("threads", ["1", "2"], "native thread / process counts")
flags.DEFINE_list("workers", ["threads", "processes"], "native parallelism kinds")
flags.DEFINE_bool("batched_render", True, "also time batched steps with rendering (1 camera)")
flags.DEFINE_integer("image_size", 256, "render size")
flags.DEFINE_integer("steps", 200, "native env steps per measurement")
flags.DEFINE_list("mjx_batches", ["1", "64"], "MJX batch sizes")
flags.DEFINE_integer("mjx_steps", 3, "MJX env steps per scan (one measurement)")
flags.DEFINE_integer("mjx_reps", 3, "MJX measurements per batch (median)")
flags.DEFINE_integer("solver_iterations", 0, "MJX solver + line-search iterations (0 = model's)")
flags.DEFINE_bool(
  "mjx_api", False, "also time MjxBatchedEnv.step (host round trip; one more compile)"
)
flags.DEFINE_bool("no_mjx", False, "skip MJX")
flags.DEFINE_bool("no_native", False, "skip native")
flags.DEFINE_bool("gpu", False, "accelerator defaults (MJX batches up to 4096)")
flags.DEFINE_string("out", "", "write the results as JSON here")


def _rand_actions(rng, n, a):
  return rng.uniform(-1, 1, (n, a)).astype(np.float32)


def bench_native(suite, task, results):
  """Native timings: raw physics, env steps/s per (num_envs, threads, workers, render), and
  steps/s and render fps per camera (sizes from the flags).

  Args:
    suite: the suite.
    task: the task.
    results: dict filled in place, ``{measurement name: per second}``.

  Returns:
    None (the numbers are in `results`).
  """
  import mujoco  # pylint: disable=import-outside-toplevel

  from vipro_jax import envs  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(0)
  steps = FLAGS.steps
  # Raw physics of one env.
  env = envs.make(suite, task, num_envs=1, render=False)
  env.reset([0])
  m, d, fs = env.models[0], env.datas[0], env.cores[0].frame_skip
  t = time.perf_counter()
  for _ in range(steps * 5):
    mujoco.mj_step(m, d, nstep=fs)
  results["native_physics_env_steps_per_s_1env"] = steps * 5 / (time.perf_counter() - t)
  env.close()
  for n in [int(x) for x in FLAGS.num_envs]:
    for th in [int(x) for x in FLAGS.threads]:
      for workers in FLAGS.workers:
        if th > n or (workers == "processes" and th == 1):
          continue
        for render, tag in ((False, "norender"), (True, f"render1cam_{FLAGS.image_size}px")):
          if render and not FLAGS.batched_render:
            continue
          env = envs.make(
            suite,
            task,
            num_envs=n,
            render=render,
            num_threads=th,
            workers=workers,
            cameras=envs.list_cameras(suite)[:1],
            image_size=FLAGS.image_size,
          )
          env.reset(list(range(n)))
          for _ in range(3):
            env.step(_rand_actions(rng, n, env.action_dim))
          t = time.perf_counter()
          k = max(2, (steps if not render else steps // 8) // n)
          for _ in range(k):
            env.step(_rand_actions(rng, n, env.action_dim))
          dt = time.perf_counter() - t
          w = "proc" if workers == "processes" else "thr"
          results[f"native_env_steps_per_s_n{n}_{w}{th}_{tag}"] = n * k / dt
          env.close()
  size = FLAGS.image_size
  for cam in envs.list_cameras(suite):
    env = envs.make(suite, task, num_envs=1, cameras=(cam,), image_size=size)
    env.reset([0])
    for _ in range(3):
      env.step(_rand_actions(rng, 1, env.action_dim))
    k = max(10, steps // 4)
    t = time.perf_counter()
    for _ in range(k):
      env.step(_rand_actions(rng, 1, env.action_dim))
    results[f"native_env_steps_per_s_render_{cam}_{size}px"] = k / (time.perf_counter() - t)
    t = time.perf_counter()
    for _ in range(k):
      env.render()
    results[f"render_fps_{cam}_{size}px"] = k / (time.perf_counter() - t)
    env.close()


def bench_mjx(suite, task, results, batches, steps):
  """Pure-JAX env (physics + task logic) steps/s: one jitted scan of `steps` vmapped env steps.

  Args:
    suite: the suite.
    task: the task.
    results: dict filled in place: per batch compile seconds and env steps/s, the JAX backend
      and devices (and the `MjxBatchedEnv` API's steps/s with ``--mjx_api``).
    batches: the batch sizes timed.
    steps: env steps per scan.

  Returns:
    None (the numbers are in `results`).
  """
  import jax  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs import (  # pylint: disable=import-outside-toplevel
    jax_env,
    jax_task,
    mjx_backend,  # pylint: disable=import-outside-toplevel
  )

  results["jax_backend"] = jax.default_backend()
  results["jax_devices"] = [str(dv) for dv in jax.devices()]
  jt = jax_task.make_jax_task(suite, task)
  env = jax_env.JaxEnv(
    jt,
    solver_iterations=FLAGS.solver_iterations or None,
    ls_iterations=FLAGS.solver_iterations or None,
  )
  results["mjx_solver_iterations"] = int(env.mj_model.opt.iterations)
  bank = jt.start_bank(list(range(min(max(batches), 64))))
  rollout = jax_env.batched_rollout(env)
  reset = jax.jit(jax.vmap(env.reset))
  rng = np.random.default_rng(0)
  for b in batches:
    idx = np.arange(b) % len(bank["qpos"])
    states = reset({k: v[idx] for k, v in bank.items()})
    acts = rng.uniform(-1, 1, (steps, b, jt.action_dim)).astype(np.float32)
    t = time.perf_counter()
    run = rollout.lower(states, acts).compile()
    results[f"mjx_compile_s_b{b}"] = time.perf_counter() - t
    jax.block_until_ready(run(states, acts))
    ts = []
    for _ in range(FLAGS.mjx_reps):
      t = time.perf_counter()
      jax.block_until_ready(run(states, acts))
      ts.append(time.perf_counter() - t)
    results[f"mjx_env_steps_per_s_b{b}"] = b * steps / float(np.median(ts))
    print({k: v for k, v in results.items() if k.endswith(f"_b{b}")}, flush=True)
  if FLAGS.mjx_api and not FLAGS.solver_iterations:
    # The BatchedEnv API (host actions in, host obs out) at the first batch size.
    b = batches[0]
    envb = mjx_backend.MjxBatchedEnv(suite, task, num_envs=b, cameras=(), render=False)
    envb.reset(list(range(b)))
    envb.step(_rand_actions(rng, b, envb.action_dim))
    t = time.perf_counter()
    for _ in range(steps):
      envb.step(_rand_actions(rng, b, envb.action_dim))
    results[f"mjx_batchedenv_steps_per_s_b{b}"] = b * steps / (time.perf_counter() - t)
    envb.close()


def main(argv):
  """Runs the selected timings, prints one line per result and writes ``--out`` (JSON) if set.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  results = {
    "suite": FLAGS.suite,
    "task": FLAGS.task,
    "image_size": FLAGS.image_size,
    "cpus": len(os.sched_getaffinity(0)),
  }
  if not FLAGS.no_native:
    bench_native(FLAGS.suite, FLAGS.task, results)
    print({k: round(v, 1) if isinstance(v, float) else v for k, v in results.items()}, flush=True)
  if not FLAGS.no_mjx:
    batches = [1, 64, 1024, 4096] if FLAGS.gpu else [int(x) for x in FLAGS.mjx_batches]
    steps = max(FLAGS.mjx_steps, 20) if FLAGS.gpu else FLAGS.mjx_steps
    bench_mjx(FLAGS.suite, FLAGS.task, results, batches, steps)
    ref = results.get("native_env_steps_per_s_n1_thr1_norender")
    for b in batches:
      k = f"mjx_env_steps_per_s_b{b}"
      if ref and k in results:
        results[f"mjx_vs_native_1core_b{b}"] = results[k] / ref
  for k, v in results.items():
    print(f"{k}: {round(v, 2) if isinstance(v, float) else v}")
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(results, f, indent=1)


if __name__ == "__main__":
  app.run(main)  # "spawn" worker processes re-import this module: keep work under main()
