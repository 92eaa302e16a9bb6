"""brax's PPO (`brax.training.agents.ppo.train`) on a pure-JAX MJX env with state observation:
`train_and_evaluate(config, workdir)` trains, evaluates and writes one protocol cell result.
"""

from __future__ import annotations

import functools
import json
import os
import time
from typing import Any

import ml_collections
import numpy as np

from vipro_jax import protocol

METHOD = "ppo_mjx"
ENCODER = "state"
CAMERA = "none"
EVAL_SUCCESS_KEY = "eval/episode_episode_success"
EVAL_RETURN_KEY = "eval/episode_reward"


class TimeLimitReached(Exception):
  """Raised from brax's progress callback to end a run at config.time_limit_s."""


def start_seeds(config: ml_collections.ConfigDict) -> tuple[list[int], list[int]]:
  """Disjoint start-seed ranges derived from ``config.seed``.

  Args:
    config: the ppo_mjx config.

  Returns:
    ``(training start seeds, evaluation start seeds)``.
  """
  base = int(config.seed) * 10**6
  n_train, n_eval = int(config.num_train_starts), int(config.num_eval_starts)
  if not 0 < n_train <= 500_000 or not 0 < n_eval <= 500_000:
    raise ValueError(
      f"num_train_starts / num_eval_starts must be in 1..500000: {n_train}, {n_eval}"
    )
  return list(range(base, base + n_train)), list(range(base + 500_000, base + 500_000 + n_eval))


def cell(config: ml_collections.ConfigDict) -> protocol.Cell:
  """The protocol cell of a brax PPO run.

  Args:
    config: the ppo_mjx config.

  Returns:
    `protocol.Cell` with method "ppo_mjx", encoder "state", camera "none".
  """
  return protocol.Cell(
    method=METHOD,
    encoder=ENCODER,
    suite=str(config.suite),
    task=str(config.task),
    camera=CAMERA,
    num_demos=0,
    seed=int(config.seed),
  )


def env_settings(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The MJX env settings a ppo_mjx config changes (0 / "" keep the task's default).

  Args:
    config: the ppo_mjx config.

  Returns:
    Keyword overrides of `vipro_jax.envs.mjx.env.default_config`.
  """
  out = {}
  if int(config.horizon):
    out["episode_length"] = int(config.horizon)
  if int(config.solver_iterations):
    out["iterations"] = int(config.solver_iterations)
  if int(config.ls_iterations):
    out["ls_iterations"] = int(config.ls_iterations)
  for k in ("impl", "compile_mode"):
    if config.get(k):
      out[k] = str(config[k])
  return out


def _jsonable(metrics: dict) -> dict:
  out = {}
  for k, v in metrics.items():
    a = np.asarray(v)
    if a.size == 1 and np.issubdtype(a.dtype, np.number):
      out[k] = float(a.reshape(()))
  return out


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Trains brax PPO on config.suite/config.task (MJX) and writes its outputs.

  Writes ``WORKDIR/config.json`` (the resolved config, seeds of both start banks included),
  ``WORKDIR/progress.jsonl`` (one line per evaluation point: step, wall time, eval return and
  success, brax's training metrics), ``WORKDIR/checkpoints/<step>/`` (brax's orbax checkpoints;
  ``ppo.checkpoint.load_policy``), ``WORKDIR/curve.png`` (`plot_curve`) and
  ``WORKDIR/results/<cell_id>.json``: an
  `vipro_jax.protocol` cell with method "ppo_mjx", encoder "state", camera "none", num_demos 0
  (its own column in the tables), ``best_success`` = max over evaluation points of the
  deterministic policy's success rate, and its curve. Training starts are disjoint from the
  evaluation starts (`start_seeds`). ``config.time_limit_s`` > 0 ends the run at the first
  evaluation point past it (``"stopped_at_time_limit"`` in the result).

  Args:
    config: an experiments/configs/ppo_mjx.py config.
    workdir: output directory (created).

  Returns:
    The result dict written to WORKDIR/results/<cell_id>.json.
  """
  from vipro_jax.envs.mjx import env as mjx_env  # pylint: disable=import-outside-toplevel

  os.makedirs(workdir, exist_ok=True)
  train_seeds, eval_seeds = start_seeds(config)
  env_kw = env_settings(config)
  env = mjx_env.make_brax_env(config.suite, config.task, seeds=train_seeds, **env_kw)
  eval_env = mjx_env.make_brax_env(config.suite, config.task, seeds=eval_seeds, **env_kw)
  resolved = config.to_dict()
  resolved["resolved"] = dict(
    horizon=env.horizon,
    train_seeds=[train_seeds[0], train_seeds[-1] + 1],
    eval_seeds=[eval_seeds[0], eval_seeds[-1] + 1],
    solver_iterations=int(env.mj_model.opt.iterations),
    ls_iterations=int(env.mj_model.opt.ls_iterations),
    env=env.config.to_dict(),
  )
  with open(os.path.join(workdir, "config.json"), "w") as f:
    json.dump(resolved, f, indent=1, sort_keys=True, default=list)

  progress_path = os.path.join(workdir, "progress.jsonl")
  open(progress_path, "w").close()
  points: list[dict] = []
  t0 = time.time()

  def progress(step: int, metrics: dict) -> None:
    m = _jsonable(metrics)
    point = {"step": int(step), "wall_s": time.time() - t0, **m}
    if EVAL_SUCCESS_KEY in m:
      points.append(
        {
          "step": int(step),
          "success": m[EVAL_SUCCESS_KEY],
          "return": m.get(EVAL_RETURN_KEY),
          "wall_s": point["wall_s"],
        }
      )
    with open(progress_path, "a") as f:
      f.write(json.dumps(point, sort_keys=True) + "\n")
    print(
      f"[ppo_mjx] step {step} ({point['wall_s']:.0f} s): eval return "
      f"{m.get(EVAL_RETURN_KEY, float('nan')):.3f} success {m.get(EVAL_SUCCESS_KEY, float('nan')):.3f}",
      flush=True,
    )
    if limit and point["wall_s"] > limit:
      raise TimeLimitReached(f"stopped at step {step}: {point['wall_s']:.0f} s > {limit:.0f} s")

  limit = float(config.get("time_limit_s", 0.0) or 0.0)
  stopped = None
  try:
    _train(
      env, eval_env, config.ppo, int(config.seed), progress, os.path.join(workdir, "checkpoints")
    )
  except TimeLimitReached as e:
    stopped = str(e)
  if not points:
    raise RuntimeError("brax PPO reported no evaluation (num_evals must be >= 2)")
  c = cell(config)
  result = {
    "cell": {f: getattr(c, f) for f in c.__dataclass_fields__},
    "best_success": max(pt["success"] for pt in points),
    "final_success": points[-1]["success"],
    # brax evaluates num_eval_envs episodes per point: the counts behind the tables' intervals.
    "num_eval_episodes": int(config.ppo.num_eval_envs),
    "success_curve": [pt["success"] for pt in points],
    "curve": points,
    "backend": "mjx",
    "trainer": "brax.training.agents.ppo.train",
    "observation": "state",
    "episode_length": env.horizon,
    "stopped_at_time_limit": stopped,
    "wall_s": time.time() - t0,
    "config": resolved,
  }
  protocol.write_result(protocol.result_path(workdir, c), result)
  plot_curve(points, os.path.join(workdir, "curve.png"), f"{c.suite}/{c.task} (MJX, brax PPO)")
  return result


def plot_curve(points: list[dict], path: str, title: str) -> str:
  """The learning curve: evaluation success and return against env steps and wall time.

  Args:
    points: the result's ``curve`` (``step``, ``success``, ``return``, ``wall_s``).
    path: the PNG to write.
    title: the figure's title.

  Returns:
    `path`.
  """
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  steps = [p["step"] for p in points]
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.2))
  ax1.plot(steps, [p["success"] for p in points], marker="o")
  ax1.set(xlabel="env steps", ylabel="eval success", ylim=(-0.05, 1.05), title=title)
  ax2.plot([p.get("wall_s", 0.0) / 60 for p in points], [p["return"] for p in points], marker="o")
  ax2.set(xlabel="wall minutes", ylabel="eval return")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
  return path


def _train(env, eval_env, p, seed: int, progress, checkpoint_dir: str) -> None:
  """One `brax.training.agents.ppo.train` call with the config's hyper-parameters."""
  from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import train as ppo_train  # pylint: disable=import-outside-toplevel

  # (installs the shim)
  from vipro_jax.envs.mjx import env as mjx_env  # pylint: disable=import-outside-toplevel

  network_factory = functools.partial(
    ppo_networks.make_ppo_networks,
    policy_hidden_layer_sizes=tuple(p.policy_hidden_layer_sizes),
    value_hidden_layer_sizes=tuple(p.value_hidden_layer_sizes),
  )
  ppo_train.train(
    environment=env,
    eval_env=eval_env,
    wrap_env_fn=mjx_env.wrap_for_training,
    num_timesteps=int(p.num_timesteps),
    max_devices_per_host=int(p.max_devices_per_host) or None,
    num_envs=int(p.num_envs),
    num_eval_envs=int(p.num_eval_envs),
    num_evals=int(p.num_evals),
    episode_length=env.horizon,
    unroll_length=int(p.unroll_length),
    batch_size=int(p.batch_size),
    num_minibatches=int(p.num_minibatches),
    num_updates_per_batch=int(p.num_updates_per_batch),
    learning_rate=float(p.learning_rate),
    entropy_cost=float(p.entropy_cost),
    discounting=float(p.discounting),
    gae_lambda=float(p.gae_lambda),
    reward_scaling=float(p.reward_scaling),
    clipping_epsilon=float(p.clipping_epsilon),
    max_grad_norm=float(p.max_grad_norm) if p.max_grad_norm else None,
    normalize_observations=bool(p.normalize_observations),
    deterministic_eval=bool(p.deterministic_eval),
    network_factory=network_factory,
    seed=seed,
    progress_fn=progress,
    save_checkpoint_path=os.path.abspath(checkpoint_dir),
  )
