"""Scripted experts for demonstrations: `make_expert(suite, task, env=None) -> Expert`, mapping a
batched observation dict to actions f32[N, A] in the suite's action range (deterministic).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from vipro_jax.envs import suites
from vipro_jax.registry import Registry
from vipro_jax.registry import load as registry_load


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


class MetaWorldExpert:
  """metaworld's own scripted policy (``metaworld.policies.ENV_POLICY_MAP["<task>-v3"]``) applied
  per env to the goal-observable state ``obs["state"]`` f[N, 39]; actions clipped to [-1, 1]."""

  def __init__(self, task: str, env: Any = None):
    del env  # the expert reads only the observation
    suites.check_task("metaworld", task)
    from metaworld.policies import ENV_POLICY_MAP  # pylint: disable=import-outside-toplevel

    self.task = task
    self.policy = ENV_POLICY_MAP[f"{task}-v3"]()

  def reset(self, obs: dict[str, Any]) -> None:
    """See Expert.reset (nothing to reset: metaworld's policies are memoryless)."""
    del obs  # metaworld's policies are memoryless

  def __call__(self, obs: dict[str, Any]) -> np.ndarray:
    state = np.asarray(obs["state"], np.float64)
    if state.ndim != 2 or state.shape[1] != 39:
      raise ValueError(
        f"metaworld expert {self.task}: obs['state'] must be [N, 39], got {state.shape}"
      )
    acts = np.stack([np.asarray(self.policy.get_action(s), np.float64) for s in state])
    return np.clip(acts, -1.0, 1.0).astype(np.float32)


class KitchenBatchExpert:
  """Batches the per-env kitchen controller (`kitchen_expert.make_kitchen_expert`) over a native
  BatchedEnv: it reads each env's TRUE state from the env's (model, data) pairs."""

  def __init__(self, task: str, env: Any):
    try:
      make_kitchen_expert = registry_load("vipro_jax.envs.kitchen.expert:make_kitchen_expert")
    except ImportError as e:
      raise NotImplementedError(f"kitchen expert unavailable: {e}") from e
    if env is None or not hasattr(env, "datas"):
      raise ValueError(
        "the kitchen expert reads the true state: pass the native BatchedEnv it "
        "drives (make_expert('kitchen', task, env=env), backend='native')"
      )
    self.task = task
    self.env = env
    self.experts = [make_kitchen_expert(task) for _ in range(env.num_envs)]

  def reset(self, obs: dict[str, Any]) -> None:
    """See Expert.reset; resets each env's controller from the env's true state (`obs` unused)."""
    del obs
    seeds = getattr(self.env, "last_seeds", [0] * self.env.num_envs)
    for ex, m, d, s in zip(self.experts, self.env.models, self.env.datas, seeds):
      ex.reset(m, d, s)

  def __call__(self, obs: dict[str, Any]) -> np.ndarray:
    del obs
    acts = [ex.act(m, d) for ex, m, d in zip(self.experts, self.env.models, self.env.datas)]
    return np.clip(np.stack(acts).astype(np.float32), -1.0, 1.0)


# suite -> the expert class, `cls(task, env)`.
EXPERTS = Registry(
  "expert suite",
  {
    "metaworld": "vipro_jax.envs.experts:MetaWorldExpert",
    "kitchen": "vipro_jax.envs.experts:KitchenBatchExpert",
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
