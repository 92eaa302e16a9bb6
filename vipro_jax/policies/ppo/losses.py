"""PPO's loss maths: pure functions of arrays (GAE, the diagonal Gaussian's log-density, entropy
and KL, the clipped objective), checked against hand-computed cases in tests/test_ppo_losses.py.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp


def compute_gae(rewards, values, dones, last_value, gamma: float, lam: float):
  """Generalised advantage estimates (Schulman et al. 2016, eq. 16) and returns; pure, lax.scan.

  delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t (V_T = ``last_value``),
  A_t = delta_t + gamma lam (1 - d_t) A_{t+1}; returns = A + V.

  Args:
    rewards: f[T, ...], time-major.
    values: f[T, ...] value estimates.
    dones: [T, ...]: the episode ended after step t (no bootstrap across it; the horizon ends an
      episode as a terminal state).
    last_value: f[...] value after the last step.
    gamma: discount.
    lam: GAE lambda.

  Returns:
    (advantages f[T, ...], returns f[T, ...]).
  """
  rewards = jnp.asarray(rewards, jnp.float32)
  values = jnp.asarray(values, jnp.float32)
  notdone = 1.0 - jnp.asarray(dones, jnp.float32)
  next_values = jnp.concatenate([values[1:], jnp.asarray(last_value, jnp.float32)[None]], axis=0)
  deltas = rewards + gamma * notdone * next_values - values

  def body(adv_next, xs):
    delta, nd = xs
    adv = delta + gamma * lam * nd * adv_next
    return adv, adv

  _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), (deltas, notdone), reverse=True)
  return adv, adv + values


def gaussian_log_prob(x, mean, log_std):
  """Sum over the last axis of log N(x; mean, exp(log_std)^2).

  Args:
    x, mean, log_std: f[..., A] (broadcastable).

  Returns:
    f[...].
  """
  z = (x - mean) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std):
  """Entropy of a diagonal Gaussian, summed over the last axis.

  Args:
    log_std: f[..., A].

  Returns:
    f[...].
  """
  return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new):
  """KL(old || new) of diagonal Gaussians, summed over the last axis.

  sum_i log(s_new / s_old) + (s_old^2 + (m_old - m_new)^2) / (2 s_new^2) - 1/2 (the estimate
  rsl_rl and MVP's Isaac-Gym ancestor compute per minibatch for the adaptive schedule).

  Args:
    mean_old, log_std_old: the collecting policy, f[..., A].
    mean_new, log_std_new: the updated policy, f[..., A].

  Returns:
    f[...].
  """
  var_old = jnp.exp(2.0 * jnp.asarray(log_std_old))
  var_new = jnp.exp(2.0 * jnp.asarray(log_std_new))
  return jnp.sum(
    jnp.asarray(log_std_new)
    - jnp.asarray(log_std_old)
    + (var_old + jnp.square(jnp.asarray(mean_old) - jnp.asarray(mean_new))) / (2.0 * var_new)
    - 0.5,
    axis=-1,
  )


def clipped_policy_loss(ratio, adv, clip_eps: float):
  """PPO's clipped surrogate, negated to a loss (Schulman et al. 2017, eq. 7).

  -mean(min(ratio A, clip(ratio, 1 - eps, 1 + eps) A)): the pessimistic bound; once the ratio
  leaves [1 - eps, 1 + eps] on the side the advantage favours, no gradient reaches it.

  Args:
    ratio: f[B], pi(a|s) / pi_old(a|s).
    adv: f[B] advantages.
    clip_eps: eps.

  Returns:
    f[] loss.
  """
  clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
  return -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))


def clipped_value_loss(value, value_old, ret, clip_eps: float):
  """The clipped value loss of PPO's reference code (baselines ppo2, MVP, rsl_rl).

  0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)).

  Args:
    value: f[B], the current value estimates V.
    value_old: f[B], those of the collecting policy V_old.
    ret: f[B] returns R.
    clip_eps: eps.

  Returns:
    f[] loss.
  """
  v_clipped = value_old + jnp.clip(value - value_old, -clip_eps, clip_eps)
  return 0.5 * jnp.mean(jnp.maximum(jnp.square(value - ret), jnp.square(v_clipped - ret)))


def ppo_loss(params, apply_fn: Callable, batch: dict, hyper):
  """Clipped PPO objective + clipped value loss - entropy bonus.

  ratio = exp(logp - logp_old); L_pi = `clipped_policy_loss`; L_v = `clipped_value_loss`;
  loss = L_pi + c_v L_v - c_e H (H = `gaussian_entropy`, the minibatch mean).

  Args:
    params: actor-critic parameters.
    apply_fn: ``apply_fn(params, x) -> (mean, log_std, value)``.
    batch: {"x", "action", "logp", "value", "adv", "ret"} of one minibatch; with "old_mean" and
      "old_log_std" (the collecting policy's Gaussian) the metrics hold its exact "kl".
    hyper: the settings: a `PPOHyper` (its clip_eps, value_coef, entropy_coef).

  Returns:
    (loss, metrics dict).
  """
  mean, log_std, value = apply_fn(params, batch["x"])
  logp = gaussian_log_prob(batch["action"], mean, log_std)
  ratio = jnp.exp(logp - batch["logp"])
  eps = hyper.clip_eps
  pg = clipped_policy_loss(ratio, batch["adv"], eps)
  v_loss = clipped_value_loss(value, batch["value"], batch["ret"], eps)
  ent = jnp.mean(jnp.broadcast_to(gaussian_entropy(log_std), logp.shape))
  loss = pg + hyper.value_coef * v_loss - hyper.entropy_coef * ent
  metrics = {
    "loss": loss,
    "policy_loss": pg,
    "value_loss": v_loss,
    "entropy": ent,
    "approx_kl": jnp.mean(batch["logp"] - logp),
    "clip_frac": jnp.mean((jnp.abs(ratio - 1) > eps).astype(jnp.float32)),
  }
  if "old_mean" in batch:  # the collection policy's Gaussian: exact KL(old || new) per sample
    metrics["kl"] = jnp.mean(
      gaussian_kl(
        batch["old_mean"],
        batch["old_log_std"],
        jax.lax.stop_gradient(mean),
        jax.lax.stop_gradient(jnp.broadcast_to(log_std, mean.shape)),
      )
    )
  return loss, metrics
