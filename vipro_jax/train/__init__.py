"""Pre-training: the loop, state, checkpoints, sharding and export, and ``METHODS``.

``METHODS`` names the pre-training methods the loop runs (``config.method``): each entry is a
module of ``vipro_jax.methods`` with the method interface, imported on first use.
"""

from vipro_jax.registry import Registry

METHODS = Registry(
  "method",
  {name: f"vipro_jax.methods.{name}" for name in ("mae", "mocov3", "r3m", "supervised", "vipro")},
)
