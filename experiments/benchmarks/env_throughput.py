r"""Environment throughput: native steps/s (with / without rendering, per camera), render fps, MJX.

  python -m experiments.benchmarks.env_throughput --suite=metaworld --task=drawer-open \
      [--num_envs=1,4] [--threads=1,2] [--image_size=256] [--steps=200] \
      [--mjx_batches=64,256] [--mjx_steps=10] [--mjx_reps=3] [--impls=jax,warp] \
      [--compile_modes=fast_compile,xla_default] [--cache_dir=DIR] [--solver_iterations=0] \
      [--no_mjx] [--no_native] [--gpu] [--out=results.json]

Measures, each after a warm-up:
* native env steps/s without and with rendering (first camera) for each (num_envs, threads or
  processes) combination (task logic included), and raw `mj_step` physics steps/s of one env
  (frame_skip substeps = one env step);
* native env steps/s with rendering of ONE camera, for each camera, and render fps (frames/s of
  `BatchRenderer.render` alone) at --image_size;
* MJX, on the task's MJX scene: env steps/s of `MjxEnv.step` (physics, frame skip AND task
  logic, one jitted `lax.scan` of --mjx_steps vmapped steps, median of --mjx_reps) for each
  --impls x --compile_modes x --mjx_batches, compile seconds separately, and the ratio to the
  native backend's env steps/s on one core (`native_env_steps_per_s_n1_thr1_norender`) and on
  both cores (the best of two threads and two processes), measured in the same run.
  `--cache_dir` turns on jax's persistent compilation cache and stores the traced program beside
  it (`mjx_compile.StoredProgram`): a second run neither traces nor compiles
  (`--no_stored_program`: it still traces).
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
flags.DEFINE_list("mjx_batches", ["64", "256"], "MJX batch sizes")
flags.DEFINE_integer("mjx_steps", 10, "MJX env steps per scan (one measurement)")
flags.DEFINE_integer("mjx_reps", 3, "MJX measurements per batch (median)")
flags.DEFINE_integer("solver_iterations", 0, "MJX solver + line-search iterations (0 = scene's)")
flags.DEFINE_list("impls", ["jax", "warp"], "MJX implementations (warp: skipped if not installed)")
flags.DEFINE_list("compile_modes", ["fast_compile"], "mjx_compile modes timed")
flags.DEFINE_string("cache_dir", "", "persistent compilation cache directory (default: off)")
flags.DEFINE_bool(
  "no_stored_program", False, "trace MJX every run (no traced program stored beside --cache_dir)"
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
  """MJX env steps/s (physics + task logic + frame skip, one jitted scan of `steps` vmapped env
  steps), per impl x compile mode x batch: compile seconds and the median of --mjx_reps runs.

  Args:
    suite: the suite.
    task: the task.
    results: dict filled in place (keys ``mjx_{impl}_{mode}_compile_s_b{B}`` and
      ``mjx_{impl}_{mode}_env_steps_per_s_b{B}``; ``mjx_{impl}_skipped`` with the reason).
    batches: the batch sizes timed.
    steps: env steps per scan.

  Returns:
    None (the numbers are in `results`).
  """
  import jax  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs.mjx import compile as mjx_compile  # pylint: disable=import-outside-toplevel
  from vipro_jax.envs.mjx import env as mjx_env

  results["jax_backend"] = jax.default_backend()
  results["jax_devices"] = [str(dv) for dv in jax.devices()]
  if FLAGS.cache_dir:
    results["compilation_cache"] = mjx_compile.enable_cache(FLAGS.cache_dir)
  rng = np.random.default_rng(0)
  for impl in FLAGS.impls:
    try:
      mjx_env.check_impl(impl, "env_throughput")
    except ImportError as e:
      results[f"mjx_{impl}_skipped"] = str(e)
      print(f"mjx impl={impl}: skipped ({e})", flush=True)
      continue
    overrides = {"impl": impl}
    if FLAGS.solver_iterations:
      overrides.update(iterations=FLAGS.solver_iterations, ls_iterations=FLAGS.solver_iterations)
    env = mjx_env.make_brax_env(suite, task, seeds=list(range(64)), **overrides)
    results["mjx_solver_iterations"] = int(env.mj_model.opt.iterations)
    results["mjx_ls_iterations"] = int(env.mj_model.opt.ls_iterations)
    for mode in FLAGS.compile_modes:
      run_fn = mjx_env.scan_rollout(env, mode, stored=not FLAGS.no_stored_program)
      for b in batches:
        tag = f"mjx_{impl}_{mode}"
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        states = jax.jit(jax.vmap(env.reset))(keys)
        acts = rng.uniform(-1, 1, (steps, b, env.action_size)).astype(np.float32)
        t = time.perf_counter()
        # Tracing (jax's persistent cache cannot hold it; the stored program can), then XLA's
        # compile (a persistent-cache hit when a process compiled it before).
        lowered = run_fn.lower(states, acts)
        t_lower = time.perf_counter()
        run = lowered.compile()
        results[f"{tag}_trace_s_b{b}"] = t_lower - t
        results[f"{tag}_xla_compile_s_b{b}"] = time.perf_counter() - t_lower
        results[f"{tag}_compile_s_b{b}"] = time.perf_counter() - t
        results[f"{tag}_trace_read_from_disk_b{b}"] = bool(getattr(run, "stats", {}).get("stored"))
        jax.block_until_ready(run(states, acts))
        ts = []
        for _ in range(FLAGS.mjx_reps):
          t = time.perf_counter()
          jax.block_until_ready(run(states, acts))
          ts.append(time.perf_counter() - t)
        results[f"{tag}_env_steps_per_s_b{b}"] = b * steps / float(np.median(ts))
        results[f"{tag}_ms_per_step_b{b}"] = 1000 * float(np.median(ts)) / steps
        print({k: round(v, 2) for k, v in results.items() if k.startswith(tag)}, flush=True)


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
    refs = {
      "1core": results.get("native_env_steps_per_s_n1_thr1_norender"),
      # Both cores: the best of two threads or two processes (the native env scales either way).
      "2cores": max(
        [
          v
          for k, v in results.items()
          if k.startswith("native_env_steps_per_s_n")
          and (k.endswith("_proc2_norender") or k.endswith("_thr2_norender"))
        ]
        or [0.0]
      ),
    }
    for k in [k for k in results if "_env_steps_per_s_b" in k and k.startswith("mjx_")]:
      for name, ref in refs.items():
        if ref:
          results[k.replace("_env_steps_per_s_", f"_vs_native_{name}_")] = results[k] / ref
  for k, v in results.items():
    print(f"{k}: {round(v, 2) if isinstance(v, float) else v}")
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(results, f, indent=1)


if __name__ == "__main__":
  app.run(main)  # "spawn" worker processes re-import this module: keep work under main()
