"""PPO's actor-critic: separate policy and value MLPs with a state-independent log-std, over inputs
normalised by brax's running statistics."""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics

# Added under the square root of the running variance (the normalisation's epsilon).
OBS_STD_EPS = 1e-8


_ACTIVATIONS = {"elu": nn.elu, "selu": nn.selu, "tanh": jnp.tanh, "relu": nn.relu}


class ActorCritic(nn.Module):
  """(x f[B, D]) -> (mean f[B, A], log_std f[A], value f[B]); x normalised by ``obs_stats``.

  Separate policy and value MLPs over the same input ([embedding, proprio]); a diagonal Gaussian
  policy with a state-independent log-std (init log ``init_std``); evaluation uses the mean.

  ``orthogonal_init``: MVP's (stable-baselines) init: orthogonal weights, gain sqrt(2) on hidden
  layers, 0.01 on the policy output, 1.0 on the value output, zero biases. Otherwise flax's
  default init with the policy output drawn from N(0, 1e-2).
  """

  action_dim: int
  hidden: Sequence[int] = (256, 128, 64)
  init_std: float = 1.0
  activation: str = "elu"
  orthogonal_init: bool = False

  @nn.compact
  def __call__(self, x, obs_mean, obs_std):
    if self.activation not in _ACTIVATIONS:
      raise ValueError(
        f"ActorCritic: activation {self.activation!r}; valid: {sorted(_ACTIVATIONS)}"
      )
    act = _ACTIVATIONS[self.activation]
    if self.orthogonal_init:
      hid_init = nn.initializers.orthogonal(math.sqrt(2.0))
      pi_init, vf_init = nn.initializers.orthogonal(0.01), nn.initializers.orthogonal(1.0)
    else:
      hid_init = vf_init = nn.linear.default_kernel_init
      pi_init = nn.initializers.normal(1e-2)
    x = (x - obs_mean) / obs_std
    h = x
    for i, w in enumerate(self.hidden):
      h = act(nn.Dense(w, name=f"pi_{i}", kernel_init=hid_init)(h))
    mean = nn.Dense(self.action_dim, name="pi_out", kernel_init=pi_init)(h)
    v = x
    for i, w in enumerate(self.hidden):
      v = act(nn.Dense(w, name=f"vf_{i}", kernel_init=hid_init)(v))
    value = nn.Dense(1, name="vf_out", kernel_init=vf_init)(v)[..., 0]
    log_std = self.param(
      "log_std", lambda k, s: jnp.full(s, math.log(self.init_std)), (self.action_dim,)
    )
    return mean, log_std, value


def init_params(model: ActorCritic, key: jax.Array, input_dim: int):
  """The actor-critic's parameters for f[input_dim] inputs.

  Args:
    model: the `ActorCritic`.
    key: PRNG key.
    input_dim: D.

  Returns:
    The ``params`` collection.
  """
  d = int(input_dim)
  return model.init(key, jnp.zeros((1, d)), jnp.zeros((d,)), jnp.ones((d,)))["params"]


def init_obs_stats(input_dim: int) -> running_statistics.RunningStatisticsState:
  """brax running statistics of f[input_dim] inputs: mean 0, std 1 until the first update.

  Args:
    input_dim: D.

  Returns:
    A ``RunningStatisticsState``.
  """
  return running_statistics.init_state(jnp.zeros((input_dim,), jnp.float32), std_eps=OBS_STD_EPS)


def make_apply(model: ActorCritic):
  """The actor-critic forward with input normalisation.

  Args:
    model: the `ActorCritic`.

  Returns:
    ``apply(params, x, obs_stats) -> (mean, log_std, value)`` with x normalised by ``obs_stats``.
  """

  def apply(params, x, obs_stats):
    return model.apply({"params": params}, x, obs_stats.mean, obs_stats.std)

  return apply
