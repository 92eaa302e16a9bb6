"""The train state every method shares (`TrainState`): a pytree, so it is checkpointed and sharded
as a whole; its `ApplyFn` names the backbone, which `backbone_export` reads back.
"""

from __future__ import annotations

from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
  """``TrainState(step, params, batch_stats, opt_state, rng, extra)``; ``apply_fn`` and ``tx`` are
  static (not leaves). ``extra`` holds method-specific arrays (MoCo-v3's momentum encoder, ...).
  ``rng`` is a raw ``uint32[2]`` key; a step's randomness is ``fold_in(rng, step)``, so a resumed
  run draws the same numbers as an uninterrupted one."""

  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array
  extra: Any = flax.struct.field(default_factory=dict)
  apply_fn: Callable = flax.struct.field(pytree_node=False, default=None)
  tx: optax.GradientTransformation = flax.struct.field(pytree_node=False, default=None)

  @classmethod
  def create(cls, *, apply_fn, params, tx, rng, batch_stats=None, extra=None) -> "TrainState":
    """A state at step 0 with ``tx.init(params)``.

    Args:
      apply_fn: the model's apply (static).
      params: parameters.
      tx: the optax transformation (static).
      rng: base PRNG key (each step uses ``fold_in(rng, step)``).
      batch_stats: BatchNorm statistics (default {}).
      extra: method-specific state, e.g. momentum parameters (default {}).

    Returns:
      The `TrainState`.
    """
    return cls(
      step=jnp.zeros((), jnp.int32),
      params=params,
      batch_stats=batch_stats or {},
      opt_state=jax.jit(tx.init)(params),  # one compile, not one per leaf
      rng=jnp.asarray(rng, jnp.uint32),
      extra=extra or {},
      apply_fn=apply_fn,
      tx=tx,
    )

  def step_rng(self) -> jax.Array:
    """This step's key: ``fold_in(rng, step)`` (so resuming is exact).

    Returns:
      A PRNG key uint32[2], a function of the state's ``rng`` and ``step`` only.
    """
    return jax.random.fold_in(self.rng, self.step)

  def apply_gradients(self, grads, **changes) -> "TrainState":
    """One optimiser update.

    Args:
      grads: gradients shaped like ``params``.
      **changes: other fields to replace (e.g. ``batch_stats``).

    Returns:
      The state with step + 1.
    """
    updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
    params = optax.apply_updates(self.params, updates)
    return self.replace(step=self.step + 1, params=params, opt_state=opt_state, **changes)


class ApplyFn:
  """`TrainState.apply_fn` that also remembers the backbone's (arch, model_kwargs), so that a state
  names the architecture it holds (`backbone_export`). A static field of the state pytree, equal
  by identity: one method builds one, and every state of its run carries that object."""

  def __init__(self, module, arch: str, model_kwargs: dict):
    self.module, self.arch, self.model_kwargs = module, arch, dict(model_kwargs)

  def __call__(self, *args, **kwargs):
    return self.module.apply(*args, **kwargs)

  def __repr__(self):
    return f"ApplyFn({type(self.module).__name__}, arch={self.arch!r})"


def backbone_export(state) -> tuple[str, dict, dict]:
  """The backbone a state's `ApplyFn` names (what `Method.encoder` exports by default).

  Args:
    state: a train state built by a `vipro_jax.methods` init.

  Returns:
    ``(arch, model_kwargs, {"params", "batch_stats"})`` of ``state.params["backbone"]``.
  """
  fn = state.apply_fn
  if not isinstance(fn, ApplyFn):
    raise ValueError(
      "encoder_variables: state.apply_fn does not carry the backbone arch (state "
      "not built by a vipro_jax.methods init)"
    )
  return (
    fn.arch,
    fn.model_kwargs,
    {"params": state.params["backbone"], "batch_stats": state.batch_stats.get("backbone", {})},
  )
