"""Deploying a policy the protocol trained: `Policy.load(path).act(images, proprio)` (one jitted
function from raw frames to a clipped action) and `control_loop` (fixed rate, latency and missed
deadlines). Nothing here imports a simulator.
"""

from vipro_jax.deploy.loop import LoopReport, control_loop, replay
from vipro_jax.deploy.policy import CPU_KERNELS, Policy
from vipro_jax.deploy.policy_file import read_policy, write_policy

__all__ = [
  "CPU_KERNELS",
  "LoopReport",
  "Policy",
  "control_loop",
  "read_policy",
  "replay",
  "write_policy",
]
