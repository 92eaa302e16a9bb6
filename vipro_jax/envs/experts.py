"""Scripted experts for demonstrations: `make_expert(suite, task, env=None) -> Expert`, mapping a
batched observation dict to actions f32[N, A] in the suite's action range (deterministic).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from vipro_jax import deprecation
from vipro_jax.envs import suites
from vipro_jax.registry import Registry


class Expert(Protocol):
  """``expert.reset(obs)`` at the start of every episode, then ``actions = expert(obs)`` every
  step; a deterministic function of the observation and its own per-episode memory."""

  def reset(self, obs: dict[str, Any]) -> None:
    """Starts an episode.

    Args:
      obs: the batched observation `BatchedEnv.reset` returned.
    """
    ...

  def __call__(self, obs: dict[str, Any]) -> np.ndarray: ...


# suite -> the expert class, `cls(task, env)`.
EXPERTS = Registry(
  "expert suite",
  {
    "metaworld": "vipro_jax.envs.metaworld.expert:MetaWorldExpert",
    "kitchen": "vipro_jax.envs.kitchen.expert:KitchenBatchExpert",
  },
)


def make_expert(suite: str, task: str, env: Any = None) -> Expert:
  """The scripted expert of (suite, task).

  Args:
    suite: a suite with an entry in ``EXPERTS``.
    task: one of the suite's tasks.
    env: the BatchedEnv the expert will drive (required by the kitchen expert).

  Returns:
    The expert. ValueError for an unknown suite or task.
  """
  suites.check_task(suite, task)
  return EXPERTS.get(suite)(task, env)


def rollout(env, expert: Expert, seeds, record_pixels: bool = True) -> dict[str, np.ndarray]:
  """Runs one full episode (horizon steps) in every env of `env` from `seeds` with `expert`.

  Args:
    env: a BatchedEnv.
    expert: an `Expert` for its task.
    seeds: one reset seed per env.
    record_pixels: record the cameras' frames.

  Returns:
    Per-env trajectories, time-major inside each env: pixels_<camera> uint8[N, T, H, W, 3]
    (observation before action t), proprio f32[N, T, P], state f32[N, T, S], actions
    f32[N, T, A], rewards f32[N, T] and success bool[N, T] (flags after action t),
    episode_success bool[N].
  """
  obs = env.reset(seeds)
  expert.reset(obs)
  n, horizon = env.num_envs, env.horizon
  keys = ("proprio", "state", "actions", "rewards", "success")
  buf: dict[str, list] = {k: [] for k in keys}
  pix: dict[str, list] = {c: [] for c in env.cameras} if record_pixels else {}
  ep = np.zeros(n, bool)
  for _ in range(horizon):
    act = np.asarray(expert(obs), np.float32)
    buf["proprio"].append(obs["proprio"])
    buf["state"].append(obs["state"])
    for c in pix:
      pix[c].append(obs["pixels"][c])
    obs, rew, done, info = env.step(act)
    buf["actions"].append(act)
    buf["rewards"].append(rew)
    buf["success"].append(info["success"])
    ep = info["episode_success"]
    if np.all(done):
      break
  out = {k: np.stack(v, axis=1) for k, v in buf.items()}
  for c, v in pix.items():
    out[f"pixels_{c}"] = np.stack(v, axis=1)
  out["episode_success"] = np.asarray(ep, bool)
  return out


# The suites' experts live in their folders; their old path here goes in the next release.
__getattr__ = deprecation.moved_each(
  __name__,
  {
    "MetaWorldExpert": "vipro_jax.envs.metaworld.expert",
    "KitchenBatchExpert": "vipro_jax.envs.kitchen.expert",
  },
)
