"""Reads a checkpoint's arrays back without a state template, for tests that compare runs."""

import os

import jax
import orbax.checkpoint as ocp


def raw_checkpoint(directory, step):
  """Every array of a checkpoint, on this process's first device (whatever topology wrote it).

  Args:
    directory: the run's `checkpoints` directory.
    step: the checkpoint step.

  Returns:
    The checkpoint's pytree of arrays.
  """
  path = os.path.join(directory, str(step), "default")
  ckptr = ocp.StandardCheckpointer()
  dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  target = jax.tree_util.tree_map(
    lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=dev),
    ckptr.metadata(path).item_metadata,
  )
  return ckptr.restore(path, target)
