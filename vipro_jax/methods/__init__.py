"""Pre-training methods and ``METHODS``, their registry.

``METHODS`` names the methods the training loop runs (``config.method``): each entry is a module of
this package with the method interface (``vipro_jax.train.loop``), imported on first use.
"""

from vipro_jax.registry import Registry

METHODS = Registry(
  "method",
  {name: f"vipro_jax.methods.{name}" for name in ("mae", "mocov3", "r3m", "supervised", "vipro")},
)
