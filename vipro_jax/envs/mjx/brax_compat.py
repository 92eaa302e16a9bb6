"""brax 0.14.2 on jax 0.10: `jax.device_put_replicated`, which brax's trainers call and jax 0.10
removed, supplied again (`install()`); `brax_needs_shim()` says whether brax still calls it.
"""

from __future__ import annotations

import inspect
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# brax's own name for its pmap axis (brax.training.agents.*.train: _PMAP_AXIS_NAME).
AXIS_NAME = "i"


def device_put_replicated(x: Any, devices: Sequence[Any]) -> Any:
  """jax<=0.7's `device_put_replicated`: every leaf stacked once per device, one row on each.

  Args:
    x: a pytree of arrays.
    devices: the devices to replicate over (non-empty).

  Returns:
    The pytree with leaves of shape (len(devices),) + leaf.shape, sharded along axis 0 of a
    one-axis mesh named 'i' (brax's pmap axis name; under another name brax recompiles its
    training epoch).
  """
  devices = list(devices)
  if not devices:
    raise ValueError("device_put_replicated needs at least one device")
  mesh = jax.sharding.Mesh(np.array(devices), (AXIS_NAME,))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS_NAME))

  def put(leaf):
    leaf = jnp.asarray(leaf)
    return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape), sharding)

  return jax.tree.map(put, x)


def brax_needs_shim() -> bool:
  """True while this jax lacks `device_put_replicated` and brax's PPO trainer still calls it.

  Returns:
    Whether `install` is needed.
  """
  from brax.training.agents.ppo import train as ppo_train  # pylint: disable=import-outside-toplevel

  calls = "jax.device_put_replicated" in inspect.getsource(ppo_train)
  return calls and getattr(jax, "device_put_replicated", None) in (None, device_put_replicated)


def install() -> None:
  """Adds the replacement to `jax` when jax lacks it (idempotent; a no-op on older jax).

  Returns:
    None.
  """
  if not hasattr(jax, "device_put_replicated"):
    jax.device_put_replicated = device_put_replicated
