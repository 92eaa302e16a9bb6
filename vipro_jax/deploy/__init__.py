"""Deploying a policy the protocol trained: `Policy.load(path).act(images, proprio)` (one jitted
function from raw frames to a clipped action), `control_loop` (fixed rate, latency and missed
deadlines) and the frozen forward both share with the protocol (`frozen_embed_fn`). Nothing here
imports a simulator.
"""

from vipro_jax.deploy.forward import ForwardChoice, choose_forward, frozen_embed_fn
from vipro_jax.deploy.loop import LoopReport, control_loop, replay
from vipro_jax.deploy.policy import CPU_KERNELS, Policy
from vipro_jax.deploy.policy_file import read_policy, write_policy

__all__ = [
  "CPU_KERNELS",
  "ForwardChoice",
  "LoopReport",
  "Policy",
  "choose_forward",
  "control_loop",
  "frozen_embed_fn",
  "read_policy",
  "replay",
  "write_policy",
]
