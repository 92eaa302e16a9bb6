"""Device mesh and placement: a 1-D ``("data",)`` mesh, batches sharded on ``data`` (global arrays
from each process's slice), state replicated; multi-host initialisation.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A 1-D mesh over ``devices`` (default: all) with the axis ``data``.

  Args:
    devices: the devices, or None for ``jax.devices()``.

  Returns:
    The ``Mesh``.
  """
  devices = list(jax.devices() if devices is None else devices)
  return Mesh(np.array(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  """The sharding that puts a full copy on every device of ``mesh``.

  Args:
    mesh: the mesh.

  Returns:
    A ``NamedSharding``.
  """
  return NamedSharding(mesh, P())


def data_sharding(mesh: Mesh) -> NamedSharding:
  """The sharding that splits the leading axis over ``data``.

  Args:
    mesh: the mesh.

  Returns:
    A ``NamedSharding``.
  """
  return NamedSharding(mesh, P(DATA_AXIS))


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Places ``tree`` replicated on ``mesh``.

  Args:
    tree: a pytree of arrays.
    mesh: the mesh.

  Returns:
    The placed pytree.
  """
  return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: Any, mesh: Mesh) -> Any:
  """Places this process's batch split over ``data`` (one global array per leaf).

  Args:
    batch: a pytree of host arrays, leading axis = this process's batch.
    mesh: the mesh.

  Returns:
    The global sharded pytree; ValueError when a leading axis does not split over the local
    devices.
  """
  sharding = data_sharding(mesh)
  n_local = len([d for d in mesh.devices.flat if d.process_index == jax.process_index()])

  def put(x):
    x = np.asarray(x)
    if x.ndim == 0 or x.shape[0] % n_local:
      raise ValueError(
        f"batch leaf of shape {x.shape} cannot be split over {n_local} local devices: the "
        "per-process batch size must be a multiple of the local device count"
      )
    return jax.make_array_from_process_local_data(sharding, x)

  return jax.tree_util.tree_map(put, batch)


def initialize_distributed(
  coordinator_address: str | None = None,
  num_processes: int | None = None,
  process_id: int | None = None,
) -> None:
  """``jax.distributed.initialize`` (arguments None: detected from the cluster environment) with
  gloo as the CPU collectives, before anything touches a device.

  jax's CPU backend has no other cross-process implementation; the setting does not touch GPU/TPU
  collectives.

  Args:
    coordinator_address: ``host:port`` of process 0.
    num_processes: processes in the job.
    process_id: this process's index.

  Returns:
    None.
  """
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  jax.distributed.initialize(coordinator_address, num_processes, process_id)


def maybe_initialize_distributed() -> bool:
  """Initialise multi-host JAX when launched as one process of many (coordinator environment
  variables, SLURM or a TPU pod); a no-op otherwise.

  Returns:
    Whether it initialised.
  """
  if jax.distributed.is_initialized() if hasattr(jax.distributed, "is_initialized") else False:
    return True
  markers = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")
  multi_slurm = int(os.environ.get("SLURM_NTASKS", "1")) > 1
  if any(m in os.environ for m in markers) or multi_slurm or os.environ.get("TPU_WORKER_HOSTNAMES"):
    initialize_distributed()
    return True
  return False
