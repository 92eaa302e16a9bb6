"""Deprecated alias: the config guards moved to `vipro_jax.config_guard` (evaluation uses them too);
this path goes in the next release."""

from vipro_jax import config_guard as _config_guard
from vipro_jax import deprecation

__getattr__ = deprecation.moved(__name__, _config_guard)
