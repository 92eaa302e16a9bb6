"""Deprecated alias: the protocol's cells and result files moved to `vipro_jax.protocol` (the
policy learners write cell results too, below evaluation); this path goes in the next release."""

from vipro_jax import deprecation
from vipro_jax import protocol as _protocol

__getattr__ = deprecation.moved(__name__, _protocol)
