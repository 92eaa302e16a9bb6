"""Pre-training methods: ``get(name)(config) -> Method`` and ``METHODS``, their registry.

``METHODS`` names the methods the training loop runs (``config.method``): each entry is a
`vipro_jax.methods.common.Method` subclass of a module of this package, imported on first use.
``get(config.method)`` is the one place a method's name is looked up.
"""

from vipro_jax.registry import Registry

METHODS = Registry(
  "method",
  {
    "mae": "vipro_jax.methods.mae:MAEMethod",
    "mocov3": "vipro_jax.methods.mocov3:MoCoV3Method",
    "r3m": "vipro_jax.methods.r3m:R3MMethod",
    "supervised": "vipro_jax.methods.supervised:SupervisedMethod",
    "vipro": "vipro_jax.methods.vipro:ViProMethod",
  },
)


def get(name: str):
  """The method class of ``name``: ``get(name)(config)`` builds the method with its settings bound.

  Args:
    name: a method name (``config.method``).

  Returns:
    The `vipro_jax.methods.common.Method` subclass (also its ``resolve_config``, run on the
    config before building); ValueError listing the valid names when ``name`` is not one.
  """
  return METHODS.get(name)
