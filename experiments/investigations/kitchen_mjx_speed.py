"""Kitchen MJX speed per task: compile seconds and ms per env step (frame_skip mjx.step calls +
task logic) of `MjxEnv(KitchenJaxTask(task)).step` under vmap in one jitted lax.scan, on the MJX
scene or the stock model, at the XLA CPU options MJX programs use (`mjx_compile.FAST_COMPILE`).

Run: ``python -m experiments.investigations.kitchen_mjx_speed --task=all|T1,T2
--variant=scene|stock|scene_novisual|scene_nokettle|scene_condim3 --batch=1,64 --steps=10
[--nowarmup]``.
Prints one line per (task, variant, batch). The bisection variants edit the scene: novisual
deletes every geom that does not collide in the scene (the 116 visual ones and the stock
colliders the recipe turned off), every texture and every unused mesh, bodies keeping their
inertia (does the kitchen's look cost compile time when it does not collide?); nokettle drops
the kettle-on-oven box-box contact; condim3 makes every colliding geom condim 3 (the finger pads
are condim 6).
"""

from __future__ import annotations

import os
import subprocess
import time
from typing import Sequence

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from vipro_jax.envs.kitchen import core as K  # noqa: E402
from vipro_jax.envs.kitchen import jax_core as kitchen_jax  # noqa: E402
from vipro_jax.envs.mjx import env as mjx_env

FLAGS = flags.FLAGS
flags.DEFINE_string("task", "all", "kitchen task, comma list, or 'all'")
flags.DEFINE_enum(
  "variant",
  "scene",
  ["scene", "stock", "scene_novisual", "scene_nokettle", "scene_condim3"],
  "model: the MJX scene, the stock model, or the scene edited (module docstring)",
)
flags.DEFINE_string("batch", "1,64", "comma list of batch sizes")
flags.DEFINE_integer("steps", 10, "env steps per lax.scan")
flags.DEFINE_bool("warmup", True, "run the compiled scan once before the timed run")

# The options MJX programs compile with on CPU (XLA's optimisation passes dominate the compile).


def _strip_visuals(spec: mujoco.MjSpec, task: str) -> None:
  # Visual geoms carry mass in this model: freeze every body's compiled inertia first (compiled
  # from a copy: textures deleted after compiling the spec itself stay referenced).
  m0 = K.KitchenTask(task, for_mjx=True).build_spec().compile()
  for b in spec.bodies:
    i = list(spec.bodies).index(b)
    if i > 0:
      b.explicitinertial = True
      b.mass = float(m0.body_mass[i])
      b.ipos = m0.body_ipos[i].tolist()
      b.iquat = m0.body_iquat[i].tolist()
      b.inertia = m0.body_inertia[i].tolist()
  for g in [g for g in spec.geoms if g.contype == 0 and g.conaffinity == 0]:
    spec.delete(g)
  for m in spec.materials:
    m.textures = [""] * len(m.textures)
  for t in list(spec.textures):
    spec.delete(t)
  used = {g.meshname for g in spec.geoms}
  for m in [m for m in spec.meshes if m.name not in used]:
    spec.delete(m)


def _nokettle(spec: mujoco.MjSpec, task: str) -> None:
  del task
  for g in spec.geoms:
    if g.parent.name in ("kettleroot", "ovenroot"):
      g.contype, g.conaffinity = 0, 0


def _condim3(spec: mujoco.MjSpec, task: str) -> None:
  del task
  for g in spec.geoms:
    if g.contype or g.conaffinity:
      g.condim = 3


# Edits of the MJX scene's spec (after the recipe): variant -> function(spec, task).
EDITS = {"scene_novisual": _strip_visuals, "scene_nokettle": _nokettle, "scene_condim3": _condim3}


def make_task(task: str, variant: str) -> kitchen_jax.KitchenJaxTask:
  """The JAX task of one kitchen task on the variant's model.

  Args:
    task: a kitchen task.
    variant: see the ``--variant`` flag.

  Returns:
    The `KitchenJaxTask` (bodies, sites and joints keep their ids in every variant).
  """
  jt = kitchen_jax.KitchenJaxTask(task, scene=variant != "stock")
  if variant in EDITS:
    spec = K.KitchenTask(task, for_mjx=True).build_spec()
    EDITS[variant](spec, task)
    model = spec.compile()
    jt._model, jt._data = model, mujoco.MjData(model)  # pylint: disable=protected-access
  return jt


def measure(task: str, variant: str, batch: int, steps: int) -> dict:
  """Compile seconds and ms per env step of ``steps`` vmapped env steps in one jitted scan.

  Args:
    task: a kitchen task.
    variant: see the ``--variant`` flag.
    batch: envs per step.
    steps: env steps in the scan.

  Returns:
    {"compile_s" (wall), "compile_cpu_s" (this process's CPU time: less load-dependent),
    "ms_per_step" (wall), "cpu_ms_per_step", "ngeom", "pairs"}.
  """
  from mujoco.mjx._src import collision_driver

  jt = make_task(task, variant)
  env = mjx_env.MjxEnv(jt, jt.start_bank(list(range(batch))))
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  states = jax.vmap(env.start)(env.bank, keys)
  actions = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (steps, batch, 9)), jnp.float32)
  f = mjx_env.scan_rollout(env, "fast_compile")
  t0, c0 = time.time(), time.process_time()
  compiled = f.lower(states, actions).compile()
  compile_s, compile_cpu_s = time.time() - t0, time.process_time() - c0
  if FLAGS.warmup:
    jax.block_until_ready(compiled(states, actions))
  t0, c0 = time.time(), time.process_time()
  out = jax.block_until_ready(compiled(states, actions))
  ms = (time.time() - t0) / steps * 1e3
  cpu_ms = (time.process_time() - c0) / steps * 1e3
  assert np.all(np.isfinite(np.asarray(out[1])))
  m = jt.mj_model()
  return {
    "compile_s": compile_s,
    "compile_cpu_s": compile_cpu_s,
    "ms_per_step": ms,
    "cpu_ms_per_step": cpu_ms,
    "ngeom": m.ngeom,
    "pairs": sum(1 for _ in collision_driver.geom_pairs(m)),
  }


def main(argv: Sequence[str]) -> None:
  """Prints compile seconds and ms per env step per (task, batch), with the machine's load.

  Args:
    argv: absl's leftover arguments (unused).
  """
  del argv
  tasks = K.TASKS if FLAGS.task == "all" else tuple(FLAGS.task.split(","))
  for task in tasks:
    for batch in [int(b) for b in FLAGS.batch.split(",")]:
      r = measure(task, FLAGS.variant, batch, FLAGS.steps)
      load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
      print(
        f"{task} {FLAGS.variant} batch {batch}: compile {r['compile_s']:.1f} s "
        f"({r['compile_cpu_s']:.1f} CPU s), "
        f"{r['ms_per_step']:.1f} ms per env step ({r['cpu_ms_per_step']:.1f} CPU ms; "
        f"{FLAGS.steps} steps), ngeom {r['ngeom']}, "
        f"candidate pairs {r['pairs']}; {load}",
        flush=True,
      )


if __name__ == "__main__":
  app.run(main)
