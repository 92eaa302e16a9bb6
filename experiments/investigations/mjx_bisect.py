r"""What an MJX step of a MetaWorld task costs, factor by factor: compile seconds and ms per env step
(frame skip x `mjx.step` + task logic, one jitted `lax.scan`) for the task's MJX scene and for
variants that put back one stock setting each.

  python -m experiments.investigations.mjx_bisect [--task=drawer-open] \
      [--variants=scene,stock,iters50,elliptic,condim3,arm_meshes,all_colliders] \
      [--modes=fast_compile,xla_default] [--batches=1,64] [--steps=10] [--reps=3] [--out=F.json]

Each (variant, mode) runs in its own process (fresh compile, no cache). Variants: ``scene`` (the
task's recipe), ``stock`` (the stock model's colliders, solver and cone, cylinders as prisms: what
MJX ran before the scenes), ``iters50`` (scene with the stock 50 / 50 solver iterations),
``elliptic`` (scene with elliptic cones), ``condim3`` (scene with condim 3 on every kept geom;
the fingers' are 4), ``arm_meshes`` (scene plus the arm's two collision meshes against the table),
``all_colliders`` (every stock collider kept, scene solver and cone).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from absl import app, flags  # noqa: E402

from experiments.investigations.mjx_variants import VARIANTS, patch_variant  # noqa: E402, F401

FLAGS = flags.FLAGS
flags.DEFINE_string("task", "drawer-open", "MetaWorld task")
flags.DEFINE_list(
  "variants",
  ["scene", "stock", "iters50", "elliptic", "condim3", "arm_meshes", "all_colliders"],
  "variants",
)
flags.DEFINE_list("modes", ["fast_compile", "xla_default"], "mjx_compile modes")
flags.DEFINE_list("batches", ["1", "64"], "batch sizes")
flags.DEFINE_integer("steps", 10, "env steps per scan")
flags.DEFINE_integer("reps", 3, "timed runs (median)")
flags.DEFINE_integer("timeout_s", 1800, "per (variant, mode) process")
flags.DEFINE_string("out", "", "write the results as JSON here")
flags.DEFINE_string("worker", "", "internal: VARIANT:MODE, run one measurement in this process")
flags.DEFINE_bool("list", False, "only print each variant's candidate pairs, solver and cone")


def describe_variant(task: str, variant: str) -> dict:
  """A variant's size for MJX: candidate geom pairs, solver caps, cone, colliding geoms.

  Args:
    task: the MetaWorld task.
    variant: one of `VARIANTS`.

  Returns:
    The figures.
  """
  from mujoco.mjx._src import collision_driver  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs.metaworld import core as mw  # pylint: disable=import-outside-toplevel

  patch_variant(task, variant)
  m = mw.build_spec(task, for_mjx=True).compile()
  pairs = list(collision_driver.geom_pairs(m))
  return {
    "variant": variant,
    "candidate_pairs": len(pairs),
    "colliding_geoms": len({g for p in pairs for g in p[:2]}),
    "iterations": int(m.opt.iterations),
    "ls_iterations": int(m.opt.ls_iterations),
    "cone": "elliptic" if int(m.opt.cone) else "pyramidal",
  }


def measure(task: str, variant: str, mode: str, batches: list[int], steps: int, reps: int):
  """One (variant, mode): compile seconds and ms per env step at each batch.

  Args:
    task: the MetaWorld task.
    variant: one of `VARIANTS`.
    mode: a `mjx_compile` mode.
    batches: batch sizes.
    steps: env steps per scan.
    reps: timed runs (median).

  Returns:
    The figures.
  """
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mujoco.mjx._src import collision_driver  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs.mjx import env as mjx_env  # pylint: disable=import-outside-toplevel

  patch_variant(task, variant)
  env = mjx_env.make_brax_env("metaworld", task, seeds=list(range(max(batches))))
  m = env.mj_model
  out = {
    "variant": variant,
    "mode": mode,
    "candidate_pairs": len(list(collision_driver.geom_pairs(m))),
    "iterations": int(m.opt.iterations),
    "ls_iterations": int(m.opt.ls_iterations),
    "cone": int(m.opt.cone),
  }
  run_fn = mjx_env.scan_rollout(env, mode)
  rng = np.random.default_rng(0)
  for b in batches:
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), b))
    acts = rng.uniform(-1, 1, (steps, b, env.action_size)).astype(np.float32)
    t = time.perf_counter()
    run = run_fn.lower(states, acts).compile()
    out[f"compile_s_b{b}"] = time.perf_counter() - t
    jax.block_until_ready(run(states, acts))
    ts = []
    for _ in range(reps):
      t = time.perf_counter()
      jax.block_until_ready(run(states, acts))
      ts.append(time.perf_counter() - t)
    out[f"ms_per_step_b{b}"] = 1000 * float(np.median(ts)) / steps
    out[f"env_steps_per_s_b{b}"] = b * steps / float(np.median(ts))
  return out


def main(argv):
  """Runs every (variant, mode) in a subprocess (or one, with --worker) and prints JSON lines.

  Args:
    argv: absl's leftover arguments (unused).
  """
  del argv
  batches = [int(b) for b in FLAGS.batches]
  if FLAGS.worker:
    variant, mode = FLAGS.worker.split(":")
    if mode == "list":
      res = describe_variant(FLAGS.task, variant)
    else:
      res = measure(FLAGS.task, variant, mode, batches, FLAGS.steps, FLAGS.reps)
    print("RESULT " + json.dumps(res), flush=True)
    return
  bad = [v for v in FLAGS.variants if v not in VARIANTS]
  if bad:
    raise app.UsageError(f"unknown variants {bad}; valid: {list(VARIANTS)}")
  if FLAGS.list:
    for variant in FLAGS.variants:
      cmd = [sys.executable, "-m", "experiments.investigations.mjx_bisect", f"--task={FLAGS.task}"]
      cmd += [f"--worker={variant}:list"]
      proc = subprocess.run(cmd, capture_output=True, text=True)
      lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
      print(lines[-1][7:] if lines else proc.stderr[-500:], flush=True)
    return
  results = []
  for variant in FLAGS.variants:
    for mode in FLAGS.modes:
      cmd = [sys.executable, "-m", "experiments.investigations.mjx_bisect", f"--task={FLAGS.task}"]
      cmd += [f"--worker={variant}:{mode}", f"--batches={','.join(FLAGS.batches)}"]
      cmd += [f"--steps={FLAGS.steps}", f"--reps={FLAGS.reps}"]
      load = os.getloadavg()[0]
      try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=FLAGS.timeout_s)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        res = json.loads(lines[-1][7:]) if lines else {"error": proc.stderr[-800:]}
      except subprocess.TimeoutExpired:
        res = {"error": f"timed out after {FLAGS.timeout_s} s"}
      res.update(variant=variant, mode=mode, load_at_start=round(load, 2))
      print(json.dumps(res), flush=True)
      results.append(res)
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(results, f, indent=1)


if __name__ == "__main__":
  app.run(main)
