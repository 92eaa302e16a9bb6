"""PPO on frozen features, laid out as brax's ``training/agents/ppo``: `losses` (pure maths: GAE,
the clipped objective, the Gaussian's log-density, entropy and KL), `networks` (the actor-critic
and its input normalisation), `optimizer` (the step-size schedules) and `train` (the loop,
``train_ppo``). Every public name is importable from here as well.
"""

from vipro_jax.policies.ppo.losses import (
  clipped_policy_loss,
  clipped_value_loss,
  compute_gae,
  gaussian_entropy,
  gaussian_kl,
  gaussian_log_prob,
  ppo_loss,
)
from vipro_jax.policies.ppo.networks import (
  OBS_STD_EPS,
  ActorCritic,
  init_obs_stats,
  init_params,
  make_apply,
)
from vipro_jax.policies.ppo.optimizer import (
  SCHEDULES,
  adaptive_kl_lr,
  cosine_lr,
  current_lr,
  make_optimizer,
  set_lr,
)
from vipro_jax.policies.ppo.train import (
  PPOHyper,
  PPOLearner,
  PPOResult,
  PPOState,
  learner_for,
  train_ppo,
  update_obs_stats,
)

__all__ = [
  "OBS_STD_EPS",
  "SCHEDULES",
  "ActorCritic",
  "PPOHyper",
  "PPOLearner",
  "PPOResult",
  "PPOState",
  "adaptive_kl_lr",
  "clipped_policy_loss",
  "clipped_value_loss",
  "compute_gae",
  "cosine_lr",
  "current_lr",
  "gaussian_entropy",
  "gaussian_kl",
  "gaussian_log_prob",
  "init_obs_stats",
  "init_params",
  "learner_for",
  "make_apply",
  "make_optimizer",
  "ppo_loss",
  "set_lr",
  "train_ppo",
  "update_obs_stats",
]
