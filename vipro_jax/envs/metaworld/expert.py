"""MetaWorld's expert (`MetaWorldExpert`, a `vipro_jax.envs.experts.Expert`): metaworld's own
scripted policies on the goal-observable state."""

from __future__ import annotations

from typing import Any

import numpy as np

from vipro_jax.envs import suites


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
