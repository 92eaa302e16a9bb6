r"""Writes expert demonstrations (format: vipro_jax/data/demos.py).

  python -m data_prep.make_demos --suite=metaworld --tasks=drawer-open,hammer \
      --cameras=top_cap2,left_cap2,right_cap2 --num_demos=25 --seed=0 --output_dir=DIR \
      [--image_size=256] [--no_pixels] [--num_envs=4] [--max_attempts=0] [--workers=processes]
      [--action_noise=0.0] [--render_mesh_cell=0.0]

Per task: attempts a = 0, 1, ... start from `episode_seed(seed, suite, task, a)` and run the suite's
scripted expert (`vipro_jax.envs.experts.make_expert`) for the whole horizon; successful episodes
(the suite's episode rule) become `episode_<k>.npz`, failures are counted in `manifest.json`.
Attempts run `num_envs` at a time but are accounted in attempt order, so the demos depend only on
the seed. Re-running resumes (attempts already in the manifest are skipped); a manifest written
with other settings is an error.

`--action_noise=SIGMA` (default 0: off): DART-style noise injection. The env executes
clip(a + N(0, SIGMA^2), -1, 1) on the arm's action dims (`NOISE_DIMS`, never the gripper) while the
demo records the expert's clean action; the noise is seeded by each attempt's start seed, so the
demos still depend only on (seed, action_noise), and SIGMA is stored in the manifest.
"""

from __future__ import annotations

import os
import time
from typing import Sequence

import numpy as np
import tqdm
from absl import app, flags, logging

from vipro_jax.data import demos as demo_io

FLAGS = flags.FLAGS
flags.DEFINE_enum("suite", "metaworld", ["metaworld", "kitchen"], "task suite")
flags.DEFINE_list("tasks", None, "tasks (default: all of the suite)")
flags.DEFINE_list("cameras", None, "cameras (default: all of the suite)")
flags.DEFINE_integer("num_demos", 25, "successful episodes to keep per task", lower_bound=1)
flags.DEFINE_integer("seed", 0, "base seed of the attempt start states")
flags.DEFINE_string("output_dir", None, "root directory (DIR/<suite>/<task>/...)")
flags.DEFINE_integer("image_size", 256, "square render size", lower_bound=1)
flags.DEFINE_bool("no_pixels", False, "skip rendering (state-only demos)")
flags.DEFINE_integer("num_envs", 4, "attempts run in parallel (batched env)", lower_bound=1)
flags.DEFINE_integer(
  "max_attempts",
  0,
  "give up a task after this many attempts (0: 4 x num_demos + 8)",
  lower_bound=0,
)
flags.DEFINE_enum("backend", "native", ["native", "mjx"], "physics backend")
flags.DEFINE_enum(
  "workers",
  "threads",
  ["threads", "processes"],
  "native parallelism (processes: render in parallel; metaworld only, the "
  "kitchen expert reads the true state in-process)",
)
flags.DEFINE_float(
  "action_noise",
  0.0,
  lower_bound=0.0,
  help="DART noise: std of N(0, s^2) added to the EXECUTED arm actions while the clean "
  "expert action is recorded (0: off; see the module docstring)",
)
flags.DEFINE_float(
  "render_mesh_cell",
  0.0,
  lower_bound=0.0,
  help="> 0: render visual-only meshes simplified at this cell size in metres (faster small renders); "
  "the evaluation config's render_mesh_cell must match",
)

# Action dims that get the noise of --action_noise (the arm; the gripper dims after them do not).
NOISE_DIMS = {"metaworld": 3, "kitchen": 7}
_NOISE_TAG = 0xDA27


class NoisyActionEnv:
  """A BatchedEnv whose `step` executes clip(a + N(0, sigma^2), -1, 1) on the first `dims` action
  dims; everything else (reset, spec, the native env's models/datas the kitchen expert reads) is
  the wrapped env's. Per env, the noise generator is seeded by that env's reset seed."""

  def __init__(self, env, sigma: float, dims: int):
    if sigma < 0:
      raise ValueError(f"action_noise must be >= 0, got {sigma}")
    self._env, self._sigma, self._dims = env, float(sigma), int(dims)
    self._rngs = None

  def __getattr__(self, name):
    return getattr(self._env, name)

  def reset(self, seeds):
    """Resets the wrapped env and re-seeds each env's noise from its reset seed.

    Args:
      seeds: one integer seed per env.

    Returns:
      The wrapped env's first observation.
    """
    self._rngs = [np.random.default_rng([int(s), _NOISE_TAG]) for s in seeds]
    return self._env.reset(seeds)

  def step(self, actions):
    """Steps the wrapped env with noisy actions.

    Args:
      actions: f32[N, A], the expert's actions.

    Returns:
      The wrapped env's ``(obs, reward, done, info)`` for clip(a + noise, -1, 1); RuntimeError
      before `reset`.
    """
    if self._rngs is None:
      raise RuntimeError("NoisyActionEnv: call reset(seeds) before step")
    a = np.array(actions, np.float32, copy=True)
    for i, rng in enumerate(self._rngs):
      a[i, : self._dims] += self._sigma * rng.standard_normal(self._dims).astype(np.float32)
    return self._env.step(np.clip(a, -1.0, 1.0))


def make_task_demos(
  suite: str,
  task: str,
  output_dir: str,
  num_demos: int = 25,
  seed: int = 0,
  cameras: Sequence[str] | None = None,
  image_size: int = 256,
  pixels: bool = True,
  num_envs: int = 4,
  max_attempts: int = 0,
  backend: str = "native",
  workers: str = "threads",
  progress: bool = True,
  action_noise: float = 0.0,
  render_mesh_cell: float = 0.0,
) -> dict:
  """Makes (or resumes) the demos of one task: expert rollouts, successful episodes kept.

  Args:
    suite: "metaworld" or "kitchen".
    task: one of the suite's tasks.
    output_dir: the demo root; the task's directory is `demo_io.task_dir` under it.
    num_demos: successful episodes wanted (>= 1, else ValueError).
    seed: base seed of the episode seeds (`demo_io.episode_seed`).
    cameras: cameras recorded (None or empty: all of the suite's).
    image_size: square image side in pixels.
    pixels: record images (False: proprio, state and actions only).
    num_envs: envs stepped together.
    max_attempts: give up after this many episodes (0: 4 x num_demos + 8).
    backend: the env backend ("native" or "mjx").
    workers: native parallelism, "threads" or "processes".
    progress: show a tqdm bar.
    action_noise: sigma of the Gaussian noise added to the arm's action dims (0: none).
    render_mesh_cell: > 0 renders with visual-only meshes simplified at this cell size (metres;
      `rendering.simplify_visual_meshes`); recorded in the manifest, 0 = off.

  Returns:
    The task's manifest dict; ``"complete"`` is False when `max_attempts` ran out first. A resume
    with other settings raises ValueError (`demo_io.check_resume`).
  """
  from vipro_jax import envs  # pylint: disable=import-outside-toplevel
  from vipro_jax.envs import experts  # pylint: disable=import-outside-toplevel

  envs.check_task(suite, task)
  cams = envs.check_cameras(suite, envs.list_cameras(suite) if not cameras else cameras)
  if num_demos < 1:
    raise ValueError(f"num_demos must be >= 1, got {num_demos}")
  max_attempts = int(max_attempts) or 4 * int(num_demos) + 8
  tdir = demo_io.task_dir(output_dir, suite, task)
  man_path = os.path.join(tdir, demo_io.MANIFEST)
  settings = dict(
    suite=suite,
    task=task,
    seed=int(seed),
    cameras=list(cams),
    image_size=int(image_size),
    pixels=bool(pixels),
    action_noise=float(action_noise),
    render_mesh_cell=float(render_mesh_cell),
  )
  man = demo_io.read_manifest(tdir)
  if man is not None:
    man.setdefault("action_noise", 0.0)  # manifests written before the option existed
    man.setdefault("render_mesh_cell", 0.0)
    demo_io.check_resume(man, **settings)
    man["num_demos"] = max(int(man["num_demos"]), int(num_demos))
  have = 0 if man is None else len(man["episodes"])
  if have >= num_demos:
    logging.info("%s/%s: %d demos already there, nothing to do", suite, task, have)
    return man

  batch = max(1, min(int(num_envs), max_attempts))
  env = envs.make(
    suite,
    task,
    cameras=cams,
    image_size=image_size,
    num_envs=batch,
    backend=backend,
    render=pixels and bool(cams),
    workers=workers,
    **({"mesh_cell": float(render_mesh_cell)} if render_mesh_cell else {}),
  )
  try:
    if man is None:
      man = demo_io.new_manifest(
        suite, task, seed, num_demos, cams, image_size, pixels, env.horizon
      )
      man["action_noise"] = float(action_noise)
      man["render_mesh_cell"] = float(render_mesh_cell)
    expert = experts.make_expert(suite, task, env=env)
    run_env = NoisyActionEnv(env, action_noise, NOISE_DIMS[suite]) if action_noise > 0 else env
    bar = tqdm.tqdm(
      total=num_demos,
      initial=len(man["episodes"]),
      desc=f"{suite}/{task}",
      disable=not progress,
      unit="demo",
    )
    t0 = time.time()
    while len(man["episodes"]) < num_demos and man["attempts"] < max_attempts:
      first = int(man["attempts"])
      seeds = [demo_io.episode_seed(seed, suite, task, first + j) for j in range(batch)]
      traj = experts.rollout(run_env, expert, seeds, record_pixels=pixels and bool(cams))
      for j in range(batch):
        if len(man["episodes"]) >= num_demos or man["attempts"] >= max_attempts:
          break  # results past the last needed attempt are dropped (batch-size independent)
        attempt = first + j
        man["attempts"] = attempt + 1
        if bool(traj["episode_success"][j]):
          k = len(man["episodes"])
          ep = {key: traj[key][j] for key in demo_io.ARRAY_KEYS}
          for c in cams if pixels else ():
            ep[f"pixels_{c}"] = traj[f"pixels_{c}"][j]
          demo_io.write_episode(os.path.join(tdir, demo_io.episode_file(k)), ep)
          man["episodes"].append(
            {
              "file": demo_io.episode_file(k),
              "seed": seeds[j],
              "attempt": attempt,
              "length": int(len(ep["actions"])),
              "success": True,
            }
          )
          bar.update(1)
        else:
          man["failures"] += 1
          man["failed_seeds"].append(seeds[j])
        man["complete"] = len(man["episodes"]) >= num_demos
        demo_io.write_manifest(man_path, man)
      bar.set_postfix(attempts=man["attempts"], failures=man["failures"])
    bar.close()
    man["seconds"] = round(float(man.get("seconds", 0.0)) + time.time() - t0, 2)
    demo_io.write_manifest(man_path, man)
    if not man["complete"]:
      logging.warning(
        "%s/%s: only %d of %d demos after %d attempts",
        suite,
        task,
        len(man["episodes"]),
        num_demos,
        man["attempts"],
      )
    return man
  finally:
    env.close()


def main(argv):
  """Makes the demos of the flags' tasks.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  from vipro_jax import envs  # pylint: disable=import-outside-toplevel

  if not FLAGS.output_dir:
    raise app.UsageError("--output_dir is required")
  tasks = FLAGS.tasks or list(envs.list_tasks(FLAGS.suite))
  for t in tasks:  # every name checked before the first task's demos are made
    envs.check_task(FLAGS.suite, t)
  if FLAGS.cameras:
    envs.check_cameras(FLAGS.suite, FLAGS.cameras)
  summary = {}
  for task in tasks:
    man = make_task_demos(
      FLAGS.suite,
      task,
      FLAGS.output_dir,
      num_demos=FLAGS.num_demos,
      seed=FLAGS.seed,
      cameras=FLAGS.cameras,
      image_size=FLAGS.image_size,
      pixels=not FLAGS.no_pixels,
      num_envs=FLAGS.num_envs,
      max_attempts=FLAGS.max_attempts,
      backend=FLAGS.backend,
      workers=FLAGS.workers,
      action_noise=FLAGS.action_noise,
      render_mesh_cell=FLAGS.render_mesh_cell,
    )
    n = len(man["episodes"])
    summary[task] = (n, man["attempts"], man["failures"], man.get("seconds"))
    print(
      f"{FLAGS.suite}/{task}: {n} demos, {man['attempts']} attempts, "
      f"{man['failures']} failures, expert success {n / max(man['attempts'], 1):.2%}, "
      f"{man.get('seconds')} s"
    )
  # absl's app.run exits with main's return value: return nothing (0), the summary is printed.
  del summary


if __name__ == "__main__":
  flags.mark_flag_as_required("output_dir")
  from vipro_jax import cli

  cli.run(main)
