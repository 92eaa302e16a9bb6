"""PPO's step-size schedules (``PPOHyper.schedule``): rsl_rl's / brax's KL-adaptive rule and MVP's
cosine, on the learning rate held in an ``optax.inject_hyperparams`` optimizer state."""

from __future__ import annotations

import jax.numpy as jnp
import optax

SCHEDULES = ("fixed", "adaptive", "cos")


def adaptive_kl_lr(
  lr, kl, desired_kl: float, factor: float = 1.5, min_lr: float = 1e-5, max_lr: float = 1e-2
):
  """rsl_rl's / brax's KL-adaptive step size (``PPOHyper`` "adaptive"); pure, works on floats and traced arrays.

  kl > 2 desired_kl -> max(lr / factor, min_lr); 0 < kl < desired_kl / 2 -> min(lr * factor,
  max_lr); otherwise lr. (kl == 0, e.g. the first minibatch after collection, leaves lr alone.)

  Args:
    lr: current learning rate.
    kl: measured KL.
    desired_kl: target KL.
    factor: step factor.
    min_lr, max_lr: bounds.

  Returns:
    The new learning rate (float32).
  """
  lr = jnp.asarray(lr, jnp.float32)
  kl = jnp.asarray(kl, jnp.float32)
  down = jnp.maximum(lr / factor, min_lr)
  up = jnp.minimum(lr * factor, max_lr)
  return jnp.where(
    kl > 2.0 * desired_kl, down, jnp.where((kl < 0.5 * desired_kl) & (kl > 0.0), up, lr)
  )


def cosine_lr(lr0, iteration, epoch, num_epochs: int, num_iterations: int):
  """MVP's ``adjust_learning_rate_cos``: lr0 * (1 + cos(pi * (i + e / E) / N)) / 2.

  Args:
    lr0: peak learning rate.
    iteration: i.
    epoch: e, the epoch within the iteration.
    num_epochs: E.
    num_iterations: N.

  Returns:
    The float32 learning rate.
  """
  frac = (
    jnp.asarray(iteration, jnp.float32) + jnp.asarray(epoch, jnp.float32) / num_epochs
  ) / num_iterations
  return jnp.asarray(lr0, jnp.float32) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))


def set_lr(opt_state, lr):
  """Optimizer state of ``optax.inject_hyperparams`` with its learning rate replaced."""
  hp = dict(opt_state.hyperparams)
  hp["learning_rate"] = jnp.asarray(lr, hp["learning_rate"].dtype)
  return opt_state._replace(hyperparams=hp)


def current_lr(opt_state) -> float:
  """The learning rate held in an ``optax.inject_hyperparams`` optimizer state.

  Args:
    opt_state: the optimizer state.

  Returns:
    The learning rate as a Python float.
  """
  return float(opt_state.hyperparams["learning_rate"])


def make_optimizer(learning_rate: float, max_grad_norm: float) -> optax.GradientTransformation:
  """Adam after global-norm gradient clipping, its learning rate held in the optimizer state.

  The lr is a hyperparameter of the state (``optax.inject_hyperparams``): the schedules change it
  inside the jitted update (`set_lr`, brax's ``adaptive_kl_learning_rate``) without recompiling.

  Args:
    learning_rate: the initial learning rate.
    max_grad_norm: the clipping norm.

  Returns:
    The optax transformation.
  """
  return optax.inject_hyperparams(
    lambda learning_rate: optax.chain(
      optax.clip_by_global_norm(max_grad_norm), optax.adam(learning_rate)
    )
  )(learning_rate=learning_rate)
