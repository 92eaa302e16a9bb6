"""Does the native MetaWorld/kitchen backend behave the same on another MuJoCo? (run with each venv)

For each MetaWorld task, metaworld's own scripted expert (`vipro_jax.envs.experts`) runs one
episode per seed on the native backend; `--record` saves its actions, rewards and flags to an .npz,
and `--replay` steps a recorded .npz's actions from the same seeds and reports max |reward
difference| and whether the per-step and episode success flags are equal. `--kitchen_tests` runs
the kitchen's test files with this interpreter. Typical use, from the repo root:

  OLD/bin/python -m experiments.investigations.mujoco42_parity --record=acts.npz --out=old.json
  NEW/bin/python -m experiments.investigations.mujoco42_parity --replay=acts.npz --out=new.json
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import numpy as np
from absl import app, flags

_TASKS = flags.DEFINE_list(
  "tasks",
  ["assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer"],
  "MetaWorld tasks",
)
_SEEDS = flags.DEFINE_integer("seeds", 20, "episodes per task (seeds first_seed ..)")
_FIRST_SEED = flags.DEFINE_integer("first_seed", 0, "first reset seed")
_EXPERT = flags.DEFINE_bool("expert", True, "run the scripted expert on this stack")
_RECORD = flags.DEFINE_string("record", "", "write the expert's episodes to this .npz")
_REPLAY = flags.DEFINE_string("replay", "", "replay the actions of this .npz (another stack's)")
_KITCHEN = flags.DEFINE_bool("kitchen_tests", False, "run the kitchen test files too")
_KITCHEN_FILES = flags.DEFINE_list(
  "kitchen_files",
  ["tests/test_envs_kitchen.py", "tests/test_envs_kitchen_expert.py"],
  "kitchen test files (pytest, default markers)",
)
_OUT = flags.DEFINE_string("out", "mujoco_parity.json", "result JSON")

KEYS = ("actions", "rewards", "success", "state", "episode_success")


def _make_env(task: str, n: int):
  from vipro_jax import envs

  return envs.make("metaworld", task, num_envs=n, render=False)


def expert_episodes(task: str, seeds: list[int]) -> dict[str, np.ndarray]:
  """metaworld's expert for one episode per seed on the native backend.

  Args:
    task: a MetaWorld task.
    seeds: reset seeds.

  Returns:
    `experts.rollout`'s arrays (actions f32[N, T, 4], rewards, success, state, episode_success).
  """
  from vipro_jax.envs import experts

  env = _make_env(task, len(seeds))
  try:
    out = experts.rollout(env, experts.make_expert("metaworld", task), seeds, record_pixels=False)
  finally:
    env.close()
  return {k: out[k] for k in KEYS}


def replay(task: str, seeds: list[int], actions: np.ndarray) -> dict[str, np.ndarray]:
  """Steps recorded actions from the same seeds on this stack's native backend.

  Args:
    task: a MetaWorld task.
    seeds: the recording's reset seeds.
    actions: f32[N, T, 4].

  Returns:
    rewards f32[N, T], success bool[N, T], state f32[N, T, 39] (before each action),
    episode_success bool[N].
  """
  env = _make_env(task, len(seeds))
  try:
    obs = env.reset(seeds)
    rew, suc, state = [], [], []
    ep = np.zeros(len(seeds), bool)
    for t in range(actions.shape[1]):
      state.append(obs["state"])
      obs, r, done, info = env.step(actions[:, t])
      rew.append(r)
      suc.append(info["success"])
      ep = info["episode_success"]
      if np.all(done):
        break
  finally:
    env.close()
  return {
    "rewards": np.stack(rew, 1),
    "success": np.stack(suc, 1),
    "state": np.stack(state, 1),
    "episode_success": np.asarray(ep, bool),
  }


def compare(ref: dict[str, np.ndarray], new: dict[str, np.ndarray]) -> dict:
  """Differences of a replay from its recording.

  Args:
    ref: the recording's arrays.
    new: `replay`'s arrays.

  Returns:
    A JSON-able dict.
  """
  t = min(ref["rewards"].shape[1], new["rewards"].shape[1])
  dr = np.abs(ref["rewards"][:, :t].astype(np.float64) - new["rewards"][:, :t])
  ds = np.abs(ref["state"][:, :t].astype(np.float64) - new["state"][:, :t])
  first = [int(np.argmax(row > 0)) if np.any(row > 0) else None for row in dr]
  return {
    "steps": t,
    "max_abs_reward_diff": float(dr.max()),
    "max_abs_state_diff": float(ds.max()),
    "first_step_reward_differs_per_seed": first,
    "step_success_equal": bool(np.array_equal(ref["success"][:, :t], new["success"][:, :t])),
    "episode_success_equal": bool(np.array_equal(ref["episode_success"], new["episode_success"])),
    "episode_success_recorded": int(ref["episode_success"].sum()),
    "episode_success_replayed": int(new["episode_success"].sum()),
  }


def kitchen_tests(files: list[str]) -> dict:
  """Runs the kitchen's tests with this interpreter.

  Args:
    files: test files.

  Returns:
    ``{"rc", "summary", "failed": [test ids], "wall_s"}``.
  """
  cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", *files]
  t = time.perf_counter()
  p = subprocess.run(cmd, capture_output=True, text=True)
  lines = p.stdout.strip().splitlines()
  failed = [ln.split(" ", 1)[1] for ln in lines if ln.startswith(("FAILED ", "ERROR "))]
  summary = next((ln for ln in reversed(lines) if re.search(r"\d+ (passed|failed|error)", ln)), "")
  return {
    "cmd": " ".join(cmd),
    "rc": p.returncode,
    "summary": summary.strip("= "),
    "failed": failed,
    "wall_s": round(time.perf_counter() - t, 1),
  }


def _uptime() -> str:
  return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main(argv):
  del argv
  import mujoco

  seeds = list(range(_FIRST_SEED.value, _FIRST_SEED.value + _SEEDS.value))
  result = {
    "mujoco": mujoco.__version__,
    "python": sys.executable,
    "seeds": seeds,
    "uptime_start": _uptime(),
    "tasks": {},
  }
  try:
    import metaworld

    result["metaworld"] = getattr(metaworld, "__version__", "?")
  except ImportError:
    pass
  recorded = np.load(_REPLAY.value) if _REPLAY.value else None
  to_save = {}
  for task in _TASKS.value:
    row: dict = {}
    if _EXPERT.value:
      t = time.perf_counter()
      ep = expert_episodes(task, seeds)
      row["expert"] = {
        "episode_success": int(ep["episode_success"].sum()),
        "episodes": len(seeds),
        "success_rate": float(ep["episode_success"].mean()),
        "return_mean": float(ep["rewards"].sum(1).mean()),
        "wall_s": round(time.perf_counter() - t, 1),
        "uptime": _uptime(),
      }
      for k, v in ep.items():
        to_save[f"{task}/{k}"] = v
    if recorded is not None:
      if f"{task}/actions" not in recorded:
        row["replay"] = {"error": f"{_REPLAY.value} has no {task}"}
      else:
        rec_seeds = [int(s) for s in recorded["seeds"]]
        ref = {k: recorded[f"{task}/{k}"] for k in KEYS}
        t = time.perf_counter()
        new = replay(task, rec_seeds, ref["actions"])
        row["replay"] = compare(ref, new)
        row["replay"]["recorded_on_mujoco"] = str(recorded["mujoco"])
        row["replay"]["wall_s"] = round(time.perf_counter() - t, 1)
    result["tasks"][task] = row
    print(task, json.dumps(row), flush=True)
  if _RECORD.value:
    np.savez_compressed(
      _RECORD.value, seeds=np.asarray(seeds), mujoco=np.asarray(mujoco.__version__), **to_save
    )
  if _KITCHEN.value:
    result["kitchen_tests"] = kitchen_tests(_KITCHEN_FILES.value)
    print("kitchen", json.dumps(result["kitchen_tests"]), flush=True)
  result["uptime_end"] = _uptime()
  os.makedirs(os.path.dirname(os.path.abspath(_OUT.value)), exist_ok=True)
  with open(_OUT.value, "w") as f:
    json.dump(result, f, indent=1)
  print(f"wrote {_OUT.value}")


if __name__ == "__main__":
  app.run(main)
