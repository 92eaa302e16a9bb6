r"""MJX scenes against the stock models: the scripted expert's success natively on both, and its
actions replayed on MJX (success flags kept, rewards tracked).

  python -m experiments.investigations.mjx_scene_parity --suite=metaworld \
      [--tasks=drawer-open,hammer] [--seeds=20] [--no_replay] [--out=runs/parity.json]

Per task, over seeds 0..N-1: the expert's episode success rate natively on the stock model and on
the MJX scene (`core_kwargs={"for_mjx": True}`), then the scene's native actions replayed open loop
through `envs.make(..., backend="mjx")` (all seeds in one batch): the fraction of episodes whose
final success flag equals native's, the fraction of per-step flags that agree, and the Pearson r
of MJX's per-step rewards against native's (pooled over seeds, and the lowest per seed).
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
flags.DEFINE_list("tasks", [], "tasks (default: all of the suite's)")
flags.DEFINE_integer("seeds", 20, "episodes per task (seeds 0..N-1)")
flags.DEFINE_bool("no_replay", False, "skip the MJX replay")
flags.DEFINE_string("out", "", "write the results as JSON here")
flags.DEFINE_list(
  "recipe", [], "try a recipe change on every task: cone=elliptic, iterations=10, ls_iterations=8"
)
flags.DEFINE_string(
  "variant", "scene", "MetaWorld: run a `mjx_variants` variant as the scene (e.g. noeulerdamp)"
)


def expert_episodes(suite: str, task: str, seeds: list[int], for_mjx: bool) -> dict:
  """The expert natively, one batch of envs.

  Args:
    suite, task: the task.
    seeds: reset seeds.
    for_mjx: run the MJX scene (else the stock model).

  Returns:
    `experts.rollout`'s arrays.
  """
  from vipro_jax import envs  # pylint: disable=import-outside-toplevel
  from vipro_jax.envs import experts  # pylint: disable=import-outside-toplevel

  kw = {"core_kwargs": {"for_mjx": True}} if for_mjx else {}
  env = envs.make(suite, task, num_envs=len(seeds), render=False, **kw)
  try:
    return experts.rollout(env, experts.make_expert(suite, task, env), seeds, record_pixels=False)
  finally:
    env.close()


def replay_on_mjx(suite: str, task: str, seeds: list[int], actions: np.ndarray) -> dict:
  """Native actions replayed on the MJX backend.

  Args:
    suite, task: the task.
    seeds: reset seeds (one env each).
    actions: f32[N, T, A].

  Returns:
    ``{"rewards": f32[N, T], "success": bool[N, T], "compile_and_run_s": float}``.
  """
  from vipro_jax import envs  # pylint: disable=import-outside-toplevel

  t0 = time.perf_counter()
  env = envs.make(suite, task, num_envs=len(seeds), render=False, backend="mjx")
  env.reset(seeds)
  rewards, success = [], []
  for t in range(actions.shape[1]):
    _, r, _, info = env.step(actions[:, t])
    rewards.append(r)
    success.append(info["success"])
  env.close()
  return {
    "rewards": np.stack(rewards, 1),
    "success": np.stack(success, 1),
    "compile_and_run_s": time.perf_counter() - t0,
  }


def pearson(a: np.ndarray, b: np.ndarray) -> float:
  """Pearson r of two flat arrays (1.0 when both are constant and equal).

  Args:
    a, b: arrays of one shape.

  Returns:
    r.
  """
  a, b = np.ravel(a).astype(np.float64), np.ravel(b).astype(np.float64)
  if a.std() == 0 or b.std() == 0:
    return 1.0 if np.allclose(a, b) else 0.0
  return float(np.corrcoef(a, b)[0, 1])


def task_parity(suite: str, task: str, n: int, replay: bool = True) -> dict:
  """All figures of one task (see the module docstring).

  Args:
    suite, task: the task.
    n: seeds 0..n-1.
    replay: also replay on MJX.

  Returns:
    The figures.
  """
  seeds = list(range(n))
  out = {"task": task, "seeds": n}
  t = time.perf_counter()
  stock = expert_episodes(suite, task, seeds, False)
  scene = expert_episodes(suite, task, seeds, True)
  out["native_s"] = time.perf_counter() - t
  out["stock_success"] = float(stock["episode_success"].mean())
  out["scene_success"] = float(scene["episode_success"].mean())
  out["scene_over_stock"] = out["scene_success"] / max(out["stock_success"], 1e-9)
  if replay:
    got = replay_on_mjx(suite, task, seeds, scene["actions"])
    out["mjx_compile_and_run_s"] = got["compile_and_run_s"]
    out["final_flags_equal"] = float((got["success"][:, -1] == scene["success"][:, -1]).mean())
    out["step_flags_equal"] = float((got["success"] == scene["success"]).mean())
    out["mjx_success"] = float(got["success"][:, -1].mean())
    out["reward_r_pooled"] = pearson(got["rewards"], scene["rewards"])
    out["reward_r_min_seed"] = min(pearson(g, s) for g, s in zip(got["rewards"], scene["rewards"]))
    out["return_native"] = float(scene["rewards"].sum(1).mean())
    out["return_mjx"] = float(got["rewards"].sum(1).mean())
  return out


def change_recipes(suite: str, changes: list[str]) -> dict:
  """Replaces fields of every recipe of `suite` in this process (``FIELD=VALUE`` strings).

  Args:
    suite: "metaworld" or "kitchen".
    changes: e.g. ``["cone=elliptic", "iterations=10"]``.

  Returns:
    The changes applied, ``{field: value}``.
  """
  import dataclasses  # pylint: disable=import-outside-toplevel
  import importlib  # pylint: disable=import-outside-toplevel

  mod = importlib.import_module(f"vipro_jax.envs.{suite}.scene")
  fields = {}
  for c in changes:
    k, _, v = c.partition("=")
    if k not in ("cone", "iterations", "ls_iterations"):
      raise app.UsageError(f"--recipe: {k!r} cannot be changed; valid: cone, iterations, ...")
    fields[k] = v if k == "cone" else int(v)
  for task, r in list(mod.MJX_RECIPES.items()):
    mod.MJX_RECIPES[task] = dataclasses.replace(r, **fields)
  return fields


def main(argv):
  """Runs every task, prints one JSON line each, writes ``--out``.

  Args:
    argv: absl's leftover arguments (unused).
  """
  del argv
  from vipro_jax import envs, verbosity  # pylint: disable=import-outside-toplevel

  verbosity.quiet()
  if FLAGS.recipe:
    print(json.dumps({"recipe_changes": change_recipes(FLAGS.suite, FLAGS.recipe)}))
  tasks = FLAGS.tasks or list(envs.list_tasks(FLAGS.suite))
  if FLAGS.seeds < 1:
    raise app.UsageError(f"--seeds must be >= 1, got {FLAGS.seeds}")
  results = []
  for task in tasks:
    if FLAGS.variant != "scene":
      from experiments.investigations import mjx_variants  # pylint: disable=import-outside-toplevel

      if FLAGS.suite != "metaworld":
        raise app.UsageError("--variant: MetaWorld only")
      mjx_variants.patch_variant(task, FLAGS.variant)
    res = task_parity(FLAGS.suite, task, FLAGS.seeds, replay=not FLAGS.no_replay)
    res["variant"] = FLAGS.variant
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in res.items()}))
    results.append(res)
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(results, f, indent=1)


if __name__ == "__main__":
  app.run(main)
