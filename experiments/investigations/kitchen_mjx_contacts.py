"""Kitchen contacts along the scripted expert's native episodes, and the expert's success on the
stock model vs its MJX scene: the survey the kitchen's `MJX_CONTACTS` were read from.

Run: ``python -m experiments.investigations.kitchen_mjx_contacts --mode=survey|success
[--task=all|T1,T2] [--seeds=3] [--scene] [--condim=3]``. survey: per task, every geom pair in
contact after any physics substep (counted in substeps, labelled BODY/geom); success: the
expert's episode success over ``--seeds`` seeds (0..N-1) on the stock model and on the MJX scene
(``--condim``: the scene with that condim on every collider).
"""

from __future__ import annotations

import collections
import time
from typing import Sequence

import mujoco
import numpy as np
from absl import app, flags

from vipro_jax.envs.kitchen import core as K
from vipro_jax.envs.kitchen import expert as kitchen_expert

FLAGS = flags.FLAGS
flags.DEFINE_enum("mode", "survey", ["survey", "success"], "what to measure")
flags.DEFINE_string("task", "all", "kitchen task, comma list, or 'all'")
flags.DEFINE_integer("seeds", 3, "seeds 0..N-1 per task")
flags.DEFINE_bool("scene", False, "survey: run on the MJX scene instead of the stock model")
flags.DEFINE_integer("condim", 0, "success: set every colliding geom of the scene to this condim")


def _label(model, g: int) -> str:
  body = model.body(model.geom_bodyid[g]).name or f"body{model.geom_bodyid[g]}"
  name = model.geom(g).name
  kind = mujoco.mjtGeom(model.geom_type[g]).name[len("mjGEOM_") :].lower()
  return f"{body}/{name or kind}#{g}"


def survey(task: str, seeds: int, scene: bool) -> collections.Counter:
  """Counts the geom pairs in contact after each physics substep of the expert's episodes.

  Args:
    task: a kitchen task.
    seeds: episodes from seeds 0..seeds-1.
    scene: use the MJX scene (``KitchenTask(task, for_mjx=True)``).

  Returns:
    Counter {(label1, label2): substeps in contact}, plus per-seed success printed.
  """
  core = K.KitchenTask(task, for_mjx=scene)
  model = core.build_spec().compile()
  data = mujoco.MjData(model)
  expert = kitchen_expert.make_kitchen_expert(task)
  counts = collections.Counter()
  for seed in range(seeds):
    core.reset(model, data, seed)
    expert.reset(model, data, seed)
    solved = []
    for _ in range(core.horizon):
      core.set_action(model, data, expert.act(model, data))
      for _ in range(core.frame_skip):
        mujoco.mj_step(model, data)
        for c in data.contact[: data.ncon]:
          pair = tuple(sorted((_label(model, int(c.geom1)), _label(model, int(c.geom2)))))
          counts[pair] += 1
      solved.append(core.solved(model, data))
    print(f"  {task} seed {seed}: success {core.episode_success(solved)}", flush=True)
  return counts


def success_rates(task: str, seeds: int, condim: int = 0) -> dict[str, float]:
  """The expert's episode success on the stock model and the MJX scene.

  Args:
    task: a kitchen task.
    seeds: episodes from seeds 0..seeds-1.
    condim: > 0: the scene's colliding geoms get this condim (a candidate scene edit).

  Returns:
    {"stock": rate, "scene": rate, "stock_failed": [...], "scene_failed": [...]}.
  """
  out = {}
  for name, for_mjx in (("stock", False), ("scene", True)):
    core = K.KitchenTask(task, for_mjx=for_mjx)
    spec = core.build_spec()
    for g in spec.geoms:
      if for_mjx and condim and (g.contype or g.conaffinity):
        g.condim = condim
    model = spec.compile()
    data = mujoco.MjData(model)
    expert = kitchen_expert.make_kitchen_expert(task)
    ok = [kitchen_expert.run_episode(task, s, core, model, data, expert)[0] for s in range(seeds)]
    out[name] = float(np.mean(ok))
    out[f"{name}_failed"] = [s for s, o in enumerate(ok) if not o]
  return out


def main(argv: Sequence[str]) -> None:
  """Prints the survey or the success rates per task.

  Args:
    argv: absl's leftover arguments (unused).
  """
  del argv
  tasks = K.TASKS if FLAGS.task == "all" else tuple(FLAGS.task.split(","))
  for task in tasks:
    t0 = time.time()
    if FLAGS.mode == "survey":
      counts = survey(task, FLAGS.seeds, FLAGS.scene)
      print(f"{task}: {len(counts)} geom pairs in contact ({time.time() - t0:.0f} s)")
      for (a, b), n in counts.most_common():
        print(f"  {n:7d}  {a}  x  {b}")
    else:
      res = success_rates(task, FLAGS.seeds, FLAGS.condim)
      print(f"{task}: {res} ({time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
  app.run(main)
