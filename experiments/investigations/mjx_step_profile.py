r"""Where one `mjx.step` of a task's MJX scene spends its time: tracing, XLA compile and run time
of each stage of the pipeline, as cumulative prefixes of `mjx.step` (each its own program).

  python -m experiments.investigations.mjx_step_profile [--suite=metaworld] [--task=drawer-open] \
      [--batches=1,64] [--reps=5] [--compile_mode=fast_compile] [--variant=scene] [--out=FILE]

Stages, in `mujoco.mjx._src.forward`'s order: "smooth" (kinematics, com, camlight, tendons, crb,
factor_m), "+collision", "+constraint" (make_constraint, transmission: the end of
fwd_position), "+velocity" (sensors, fwd_velocity, fwd_actuation, fwd_acceleration), "+solver"
(solver.solve: the end of forward) and "+integrate" (euler: a whole `mjx.step`). A stage's cost
is its prefix's figure minus the previous prefix's. States: the task's resets, vmapped; MJX does
the same dense work whatever the state (no early exit), so any state is representative.
``--variant`` (MetaWorld) profiles one of `mjx_variants.VARIANTS` instead of the scene, e.g.
"stock" (the stock model MJX-adapted: every collider, the stock solver and cone).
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
flags.DEFINE_list("batches", ["1", "64"], "batch sizes")
flags.DEFINE_integer("reps", 5, "timed calls per program (median)")
flags.DEFINE_string("compile_mode", "fast_compile", "mjx_compile mode")
flags.DEFINE_string("variant", "scene", "MetaWorld: a mjx_variants variant of the scene")
flags.DEFINE_string("out", "", "write the results as JSON here")


def stages():
  """Returns: ``[(name, fn(m, d) -> d)]``, the cumulative prefixes of `mjx.step`."""
  # pylint: disable=import-outside-toplevel
  from mujoco.mjx._src import collision_driver, constraint, sensor, smooth, solver
  from mujoco.mjx._src import forward as fwd

  def smooth_pos(m, d):
    for f in (
      smooth.kinematics,
      smooth.com_pos,
      smooth.camlight,
      smooth.tendon,
      smooth.crb,
      smooth.tendon_armature,
      smooth.factor_m,
    ):
      d = f(m, d)
    return d

  def collision(m, d):
    return collision_driver.collision(m, smooth_pos(m, d))

  def constrained(m, d):
    return smooth.transmission(m, constraint.make_constraint(m, collision(m, d)))

  def velocity(m, d):
    d = sensor.sensor_pos(m, constrained(m, d))
    d = sensor.sensor_vel(m, fwd.fwd_velocity(m, d))
    return fwd.fwd_acceleration(m, fwd.fwd_actuation(m, d))

  def solved(m, d):
    return sensor.sensor_acc(m, solver.solve(m, velocity(m, d)))

  def integrated(m, d):
    return fwd.euler(m, solved(m, d))

  return [
    ("smooth", smooth_pos),
    ("+collision", collision),
    ("+constraint", constrained),
    ("+velocity", velocity),
    ("+solver", solved),
    ("+integrate", integrated),
  ]


def load(suite: str, task: str, variant: str):
  """The mj_model of a task's scene (or of a `mjx_variants` variant of it).

  Args:
    suite, task: the task.
    variant: "scene" or (MetaWorld) one of `mjx_variants.VARIANTS`.

  Returns:
    The `mujoco.MjModel`.
  """
  # pylint: disable=import-outside-toplevel
  from experiments.investigations import mjx_variants
  from vipro_jax.envs import jax_task

  if variant != "scene":
    if suite != "metaworld":
      raise ValueError("--variant: MetaWorld only (the kitchen's stock model does not compile)")
    mjx_variants.patch_variant(task, variant)
  return jax_task.make_jax_task(suite, task).mj_model()


def main(argv):
  """Profiles every stage at every batch; prints a table; writes --out.

  Args:
    argv: unused.
  """
  del argv
  import jax  # pylint: disable=import-outside-toplevel
  from mujoco import mjx  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs.mjx import compile as mjx_compile  # pylint: disable=import-outside-toplevel

  mj, what = load(FLAGS.suite, FLAGS.task, FLAGS.variant), FLAGS.variant
  m = mjx.put_model(mj)
  d0 = mjx.make_data(mj)
  res = {
    "suite": FLAGS.suite,
    "task": FLAGS.task,
    "model": what,
    "ngeom": int(mj.ngeom),
    "nv": int(mj.nv),
    "iterations": int(mj.opt.iterations),
    "ls_iterations": int(mj.opt.ls_iterations),
    "compile_mode": FLAGS.compile_mode,
    "load_avg_start": os.getloadavg(),
    "rows": [],
  }
  for b in [int(x) for x in FLAGS.batches]:
    ds = jax.tree.map(lambda x, b=b: np.broadcast_to(np.asarray(x), (b,) + np.shape(x)).copy(), d0)
    for name, fn in stages():
      # The model closed over, as MjxEnv does (passed as an argument, its hundreds of buffers
      # dominate a small program's call).
      prog = mjx_compile.jit(jax.vmap(lambda d, fn=fn: fn(m, d)), mode=FLAGS.compile_mode)
      t0 = time.perf_counter()
      lowered = prog.lower(ds)
      t1 = time.perf_counter()
      compiled = lowered.compile()
      t2 = time.perf_counter()
      jax.block_until_ready(compiled(ds))
      ts = []
      for _ in range(FLAGS.reps):
        t = time.perf_counter()
        jax.block_until_ready(compiled(ds))
        ts.append(time.perf_counter() - t)
      row = {
        "batch": b,
        "stage": name,
        "trace_lower_s": t1 - t0,
        "xla_s": t2 - t1,
        "ms": 1000 * float(np.median(ts)),
      }
      res["rows"].append(row)
      print(json.dumps(row), flush=True)
  res["load_avg_end"] = os.getloadavg()
  print(
    f"\n{what}, {FLAGS.suite}/{FLAGS.task}, {res['ngeom']} geoms, solver "
    f"{res['iterations']} / {res['ls_iterations']}, {FLAGS.compile_mode}"
  )
  print("| batch | stage | trace+lower s (own) | XLA s (own) | ms per call (own) |")
  print("|---|---|---|---|---|")
  prev = {}
  for r in res["rows"]:
    p = prev.get(r["batch"], {"trace_lower_s": 0.0, "xla_s": 0.0, "ms": 0.0})
    print(
      f"| {r['batch']} | {r['stage']} | {r['trace_lower_s']:.1f} ({r['trace_lower_s'] - p['trace_lower_s']:+.1f}) "
      f"| {r['xla_s']:.1f} ({r['xla_s'] - p['xla_s']:+.1f}) | {r['ms']:.2f} ({r['ms'] - p['ms']:+.2f}) |"
    )
    prev[r["batch"]] = r
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(res, f, indent=1)


if __name__ == "__main__":
  app.run(main)
