"""Deprecated alias: this module moved to `vipro_jax.envs.metaworld.mujoco_compat`; this path goes in the next
release."""

from vipro_jax import deprecation

__getattr__ = deprecation.moved(__name__, "vipro_jax.envs.metaworld.mujoco_compat")
