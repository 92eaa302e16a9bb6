"""Atomic, resumable checkpoints with orbax ``CheckpointManager``: `Checkpointer(directory, keep)`
saves whole step directories (an interrupted save leaves no step) and restores onto placed states.
"""

from __future__ import annotations

import os
import signal
from typing import Any

import jax
import orbax.checkpoint as ocp

FAULT_ENV = "VIPRO_JAX_CHECKPOINT_FAULT"


class _FaultableTemporaryPath(ocp.path.atomicity.AtomicRenameTemporaryPath):
  """orbax's default local temporary path (write to a tmp name, then rename), with the
  ``FAULT_ENV`` hook between the two."""

  async def finalize(self, *args, **kwargs):
    if os.environ.get(FAULT_ENV) == self.get_final().name:
      os.kill(os.getpid(), signal.SIGKILL)
    return await super().finalize(*args, **kwargs)


class Checkpointer:
  """``save(step, state)`` writes a step directory atomically (orbax writes to a temporary name and
  renames when complete) and keeps the last ``keep``; ``latest_step()``; ``restore(step,
  like=state)`` restores onto the shardings of ``like`` (a state already placed on the mesh).

  Fault injection (tests of crash recovery): with ``VIPRO_JAX_CHECKPOINT_FAULT=STEP`` in the
  environment the process kills itself (SIGKILL) while writing step ``STEP``, after every array
  is in the temporary directory and before the commit (rename).
  """

  def __init__(self, directory: str, keep: int = 3, async_save: bool = False):
    self.directory = os.path.abspath(directory)
    self._mngr = ocp.CheckpointManager(
      self.directory,
      options=ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=True,
        enable_async_checkpointing=async_save,
        cleanup_tmp_directories=True,
        temporary_path_class=_FaultableTemporaryPath if os.environ.get(FAULT_ENV) else None,
      ),
    )

  def latest_step(self) -> int | None:
    """The newest complete step.

    Returns:
      The step number, or None when no complete checkpoint exists.
    """
    return self._mngr.latest_step()

  def all_steps(self) -> list[int]:
    """Every complete step kept.

    Returns:
      The step numbers (orbax's `CheckpointManager.all_steps`).
    """
    return list(self._mngr.all_steps())

  def save(self, step: int, state: Any) -> None:
    """Saves ``state`` as step ``step`` (atomic; the oldest beyond ``keep`` is removed).

    Args:
      step: the step number.
      state: a pytree of arrays.
    """
    self._mngr.save(int(step), args=ocp.args.StandardSave(state))

  def restore(self, step: int, like: Any) -> Any:
    """Restores step ``step`` onto the shapes, dtypes and shardings of ``like``.

    Args:
      step: a saved step.
      like: a state of the same structure, already placed on the mesh.

    Returns:
      The restored state; RuntimeError suggesting a fresh workdir when it does not match.
    """
    abstract = jax.tree_util.tree_map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), like
    )
    try:
      return self._mngr.restore(int(step), args=ocp.args.StandardRestore(abstract))
    except Exception as e:
      raise RuntimeError(
        f"could not restore checkpoint step {step} from {self.directory}: {e}. If the config "
        "changed the model or optimiser, start a fresh --workdir."
      ) from e

  def wait(self) -> None:
    """Blocks until pending (async) saves are written."""
    self._mngr.wait_until_finished()

  def close(self) -> None:
    self._mngr.wait_until_finished()
    self._mngr.close()
