"""An offline egocentric corpus in the Ego4D layout, rendered from MetaWorld's scripted experts.

    python -m data_prep.make_sim_videos --output_dir=DIR --num_videos=N [--seconds=10 --size=128]

For runs without Ego4D. Each video shows one MetaWorld v3 task that is *not* one
of the five evaluation tasks (assembly, bin-picking, button-press-topdown, drawer-open, hammer),
solved repeatedly by its scripted expert (``metaworld.policies``, actions clipped to [-1, 1]),
with object positions re-randomised at every reset. The camera is a free MuJoCo camera that moves
like a head: it follows the midpoint of hand and object with a lag, and sways in azimuth,
elevation and distance. Writes, exactly as an Ego4D download is laid out (docs/pretraining.md):

    DIR/v1/full_scale/<video_uid>.mp4        30 fps, mp4v, size x size
    DIR/v1/annotations/narration.json        {uid: {"narration_pass_1": {"narrations": [...], "summaries": [...]}}}
    DIR/v1/sim_meta/<video_uid>.json         per-video record (task, seed, episodes, successes)

One narration per sub-action ("#C C reaches for the door handle", "#C C grasps ...", "#C C opens
the door"), time-stamped at the middle of the sub-action, so ``data_prep.build_egonet`` runs on it
unchanged. Finished videos are kept on a re-run (mp4 and meta written to temporary names first).
Rendering uses the fast settings of docs/protocol.md (no shadows/reflections, offsamples = 0).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
from typing import Any

import numpy as np

from vipro_jax import atomic_io
from vipro_jax.envs import suites

# The corpus must not show the evaluation tasks (the tasks of MetaWorld's numpy core).
EVAL_TASKS = suites.list_tasks("metaworld")

# task -> (what the hand reaches for, what the manipulation sub-action is called)
TASK_TEXT = {
  "door-open": ("the door handle", "opens the door"),
  "door-close": ("the door", "closes the door"),
  "drawer-close": ("the drawer", "closes the drawer"),
  "window-open": ("the window handle", "slides the window open"),
  "window-close": ("the window handle", "slides the window closed"),
  "button-press": ("the button", "presses the button"),
  "coffee-button": ("the coffee machine button", "presses the coffee machine button"),
  "coffee-push": ("the mug", "pushes the mug under the coffee machine"),
  "faucet-open": ("the faucet handle", "turns the faucet on"),
  "faucet-close": ("the faucet handle", "turns the faucet off"),
  "handle-press": ("the handle", "presses the handle down"),
  "handle-pull": ("the handle", "pulls the handle up"),
  "lever-pull": ("the lever", "pulls the lever up"),
  "plate-slide": ("the plate", "slides the plate into the goal"),
  "plate-slide-back": ("the plate", "slides the plate back"),
  "push": ("the puck", "pushes the puck to the goal"),
  "pick-place": ("the puck", "puts the puck on the goal"),
  "reach": ("the goal", "touches the goal"),
  "dial-turn": ("the dial", "turns the dial"),
  "sweep-into": ("the block", "sweeps the block into the hole"),
  "basketball": ("the ball", "drops the ball into the hoop"),
  "box-close": ("the box lid", "puts the lid on the box"),
  "peg-unplug-side": ("the peg", "unplugs the peg"),
  "soccer": ("the ball", "kicks the ball into the goal"),
  "door-lock": ("the door lock", "locks the door"),
  "door-unlock": ("the door lock", "unlocks the door"),
  "shelf-place": ("the block", "puts the block on the shelf"),
}
DEFAULT_TASKS = (
  "door-open",
  "window-open",
  "button-press",
  "faucet-open",
  "drawer-close",
  "lever-pull",
  "pick-place",
  "handle-press",
  "coffee-button",
  "plate-slide",
  "door-close",
  "window-close",
  "faucet-close",
  "push",
  "dial-turn",
  "reach",
)


def policy_for(task: str):
  """metaworld's scripted v3 policy of a task.

  Args:
    task: a MetaWorld v3 task name, e.g. "door-open".

  Returns:
    A new policy object (``get_action(obs)``); ValueError when metaworld has none for `task`.
  """
  import metaworld.policies as P

  name = "Sawyer" + "".join(w.capitalize() for w in task.split("-")) + "V3Policy"
  if task == "peg-insert-side":
    name = "SawyerPegInsertionSideV3Policy"
  if not hasattr(P, name):
    raise ValueError(f"no scripted policy {name} in metaworld.policies for task {task!r}")
  return getattr(P, name)()


def _narr(t: float, text: str, fps: float) -> dict[str, Any]:
  return {
    "timestamp_sec": round(float(t), 4),
    "timestamp_frame": int(round(t * fps)),
    "narration_text": text,
    "annotation_uid": "sim-pass-1",
  }


def render_video(
  task: str,
  seed: int,
  path: str,
  seconds: float = 10.0,
  size: int = 128,
  fps: float = 30.0,
  steps_per_frame: int = 2,
  linger_steps: int = 16,
  max_episode_steps: int = 400,
) -> dict[str, Any]:
  """Render one video of ``task`` (episodes of its scripted policy, a moving free camera).

  Args:
    task: a MetaWorld v3 task that is not an evaluation task (else ValueError).
    seed: seeds the env's object/goal draws and the camera path.
    path: the ``.mp4`` to write (atomically).
    seconds: video length.
    size: square frame side in pixels.
    fps: video frame rate.
    steps_per_frame: env steps per video frame.
    linger_steps: env steps kept after an episode's success before the next reset.
    max_episode_steps: env steps before an unsuccessful episode is reset.

  Returns:
    ``{task, seed, frames, fps, size, episodes, successes, narrations}``; narrations are
    Ego4D-style dicts (timestamp_sec, timestamp_frame, narration_text, annotation_uid).
  """
  import warnings

  import cv2
  import metaworld
  import mujoco

  if task in EVAL_TASKS:
    raise ValueError(f"task {task!r} is a MetaWorld evaluation task; the corpus must not show it")
  key = f"{task}-v3-goal-observable"
  if key not in metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
    raise ValueError(f"unknown MetaWorld v3 task {task!r}")
  warnings.filterwarnings("ignore", message="Constant")
  env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=seed)
  # New object/goal positions at every reset, drawn from the env's own generator (seeded by the
  # constructor): with seeded_rand_vec False metaworld draws them from numpy's global RNG.
  env._freeze_rand_vec = False
  env.seeded_rand_vec = True
  policy = policy_for(task)
  reach_obj, manip = TASK_TEXT.get(
    task, (f"the {task.split('-')[0]}", f"does {task.replace('-', ' ')}")
  )
  rng = np.random.default_rng(seed)
  model = env.model
  model.vis.quality.offsamples = 0  # fast offscreen settings, before the renderer exists
  renderer = mujoco.Renderer(model, size, size)
  renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
  renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  # over one shoulder of the robot (azimuth 90 = looking along +y from behind its base), looking down
  az0 = 90 + rng.choice([-1, 1]) * rng.uniform(15, 45)
  el0, d0 = rng.uniform(-55, -35), rng.uniform(0.7, 0.9)
  ph = rng.uniform(0, 2 * np.pi, size=4)
  with atomic_io.atomic_path(path) as tmp:
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (size, size))
    if not writer.isOpened():
      renderer.close()
      raise RuntimeError(f"cv2.VideoWriter cannot write {tmp}")
    n_frames = int(round(seconds * fps))
    narrations, episodes, successes = [], 0, 0
    frame, lookat = 0, None
    try:
      while frame < n_frames:
        obs, _ = env.reset()
        episodes += 1
        ep_start, reached_at, grasp_at, success_at = frame, None, None, None
        prev_grab, step, after = None, 0, 0
        while frame < n_frames and step < max_episode_steps and after < linger_steps:
          action = np.clip(policy.get_action(obs), -1.0, 1.0)
          grab = float(action[3])
          if (
            reached_at is not None
            and grasp_at is None
            and prev_grab is not None
            and prev_grab < 0 <= grab
          ):
            grasp_at = frame
          prev_grab = grab
          obs, _, _, _, info = env.step(action)
          step += 1
          hand, obj = obs[:3], obs[4:7]
          if reached_at is None and np.linalg.norm(hand - obj) < 0.08:
            reached_at = frame
          if success_at is None and info.get("success", 0) > 0:
            success_at = frame
          if success_at is not None:
            after += 1
          if step % steps_per_frame:
            continue
          t = frame / fps
          target = 0.5 * (hand + obj)
          lookat = (
            target if lookat is None else lookat + 0.15 * (target - lookat)
          )  # head lags the hands
          cam.lookat[:] = lookat
          cam.azimuth = (
            az0
            + 12 * np.sin(2 * np.pi * 0.23 * t + ph[0])
            + 3 * np.sin(2 * np.pi * 0.9 * t + ph[1])
          )
          cam.elevation = el0 + 4 * np.sin(2 * np.pi * 0.31 * t + ph[2])
          cam.distance = d0 + 0.05 * np.sin(2 * np.pi * 0.17 * t + ph[3])
          renderer.update_scene(env.data, camera=cam)
          writer.write(np.ascontiguousarray(renderer.render()[..., ::-1]))
          frame += 1
        end = frame
        if reached_at is not None and reached_at > ep_start:
          narrations.append(
            _narr((ep_start + reached_at) / 2 / fps, f"#C C reaches for {reach_obj}", fps)
          )
        if grasp_at is not None:
          narrations.append(_narr(grasp_at / fps, f"#C C grasps {reach_obj}", fps))
        if success_at is not None:
          successes += 1
          m0 = reached_at if reached_at is not None else ep_start
          narrations.append(_narr((m0 + success_at) / 2 / fps, f"#C C {manip}", fps))
          if end - success_at > 4:
            narrations.append(
              _narr((success_at + end) / 2 / fps, f"#C C moves the hand away from {reach_obj}", fps)
            )
    finally:
      writer.release()
      renderer.close()
      env.close()
  narrations = [n for n in narrations if n["timestamp_sec"] <= n_frames / fps]
  return dict(
    task=task,
    seed=seed,
    frames=n_frames,
    fps=fps,
    size=size,
    episodes=episodes,
    successes=successes,
    narrations=narrations,
  )


def _job(args) -> tuple[str, dict]:
  uid, task, seed, out_dir, kw = args
  os.environ.setdefault("MUJOCO_GL", "egl")
  meta_path = os.path.join(out_dir, "v1", "sim_meta", uid + ".json")
  video = os.path.join(out_dir, "v1", "full_scale", uid + ".mp4")
  if os.path.isfile(meta_path) and os.path.isfile(video):
    with open(meta_path) as f:
      return uid, json.load(f)
  meta = render_video(task, seed, video, **kw)
  atomic_io.write_json(meta_path, meta)
  return uid, meta


def make_corpus(
  output_dir: str,
  num_videos: int,
  *,
  tasks=DEFAULT_TASKS,
  seconds: float = 10.0,
  size: int = 128,
  seed: int = 0,
  workers: int = 0,
  steps_per_frame: int = 2,
  progress: bool = True,
  log=print,
) -> dict[str, Any]:
  """Writes a small Ego4D-shaped corpus of simulated videos (``v1/full_scale``, ``annotations``).

  Videos already rendered (video and meta file present) are kept.

  Args:
    output_dir: the corpus root (use it as `build_egonet`'s ``--ego4d_dir``).
    num_videos: videos to render (>= 1, else ValueError).
    tasks: MetaWorld tasks, used round-robin; evaluation tasks raise ValueError.
    seconds: length of each video.
    size: square frame side in pixels.
    seed: video i uses seed + i.
    workers: worker processes (0 = one per CPU, at most num_videos).
    steps_per_frame: env steps per video frame.
    progress: show a tqdm bar.
    log: called with the summary line.

  Returns:
    ``{"videos": {uid: render_video's dict}, "narration_file": path, "num_narrations": n}``.
  """
  from tqdm import tqdm

  bad = [t for t in tasks if t in EVAL_TASKS]
  if bad:
    raise ValueError(
      f"--tasks contains evaluation tasks {bad}; the corpus must exclude {EVAL_TASKS}"
    )
  if num_videos < 1:
    raise ValueError(f"--num_videos={num_videos}: need at least 1")
  import metaworld  # every task name checked before the output directory is made

  unknown = [
    t
    for t in tasks
    if f"{t}-v3-goal-observable" not in metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
  ]
  if unknown:
    raise ValueError(f"--tasks: unknown MetaWorld v3 task(s) {unknown}")
  for sub in ("full_scale", "annotations", "sim_meta"):
    os.makedirs(os.path.join(output_dir, "v1", sub), exist_ok=True)
  kw = dict(seconds=seconds, size=size, steps_per_frame=steps_per_frame)
  jobs = [
    (f"sim_{i:04d}_{tasks[i % len(tasks)]}", tasks[i % len(tasks)], seed + i, output_dir, kw)
    for i in range(num_videos)
  ]
  workers = min(workers or os.cpu_count() or 1, num_videos)
  results = {}
  bar = tqdm(total=num_videos, desc="sim videos", unit="video", disable=not progress)
  if workers > 1:
    from vipro_jax import cli

    with mp.get_context("spawn").Pool(workers, initializer=cli.ignore_sigint) as pool:
      for uid, meta in pool.imap_unordered(_job, jobs):
        results[uid] = meta
        bar.update(1)
  else:
    for j in jobs:
      uid, meta = _job(j)
      results[uid] = meta
      bar.update(1)
  bar.close()
  narration = {}
  for uid in sorted(results):
    m = results[uid]
    narration[uid] = {
      "narration_pass_1": {
        "narrations": m["narrations"],
        "summaries": [
          {
            "summary_text": f"#Summary C {TASK_TEXT.get(m['task'], ('', m['task']))[1]} again and again",
            "start_sec": 0.0,
            "end_sec": m["frames"] / m["fps"],
          }
        ],
      }
    }
  path = os.path.join(output_dir, "v1", "annotations", "narration.json")
  atomic_io.write_json(path, narration, indent=1)
  n = sum(len(m["narrations"]) for m in results.values())
  eps = sum(m["episodes"] for m in results.values())
  succ = sum(m["successes"] for m in results.values())
  log(
    f"[make_sim_videos] {num_videos} videos ({seconds:g} s, {size} px, 30 fps), {n} narrations, "
    f"{succ}/{eps} expert episodes succeeded -> {output_dir} (build with "
    f"`python -m data_prep.build_egonet --ego4d_dir={output_dir} --output_dir=...`)"
  )
  return dict(videos=results, narration_file=path, num_narrations=n)


def main(argv):
  """Writes the simulated-video corpus from the flags.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  from absl import flags

  F = flags.FLAGS
  try:
    make_corpus(
      F.output_dir,
      F.num_videos,
      tasks=tuple(F.tasks),
      seconds=F.seconds,
      size=F.size,
      seed=F.seed,
      workers=F.workers,
      steps_per_frame=F.steps_per_frame,
    )
  except ValueError as e:
    print(f"make_sim_videos: error: {e}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
  from absl import flags

  os.environ.setdefault("MUJOCO_GL", "egl")
  flags.DEFINE_string("output_dir", None, "Where the Ego4D-style corpus goes.", required=True)
  flags.DEFINE_integer("num_videos", 6, "Number of videos.", lower_bound=1)
  flags.DEFINE_list(
    "tasks", list(DEFAULT_TASKS), "MetaWorld v3 tasks (not evaluation tasks), cycled."
  )
  flags.DEFINE_float("seconds", 10.0, "Length of each video.", lower_bound=0.1)
  flags.DEFINE_integer("size", 128, "Frame size in pixels (square).", lower_bound=8)
  flags.DEFINE_integer("seed", 0, "Base seed (video i uses seed + i).")
  flags.DEFINE_integer("workers", 0, "Render processes (0: all cores).", lower_bound=0)
  flags.DEFINE_integer("steps_per_frame", 2, "Environment steps per video frame.", lower_bound=1)
  from vipro_jax import cli

  cli.run(main)
