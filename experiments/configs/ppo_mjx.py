"""brax PPO on the pure-JAX MJX envs (state observation). ``--config=experiments/configs/ppo_mjx.py:VARIANT``.

Variants:
- ``paper``: sized for one H100: drawer-open (any MetaWorld task via ``--config.task``), the
  protocol's horizon 500 (terminal), 4096 envs, 50 M env steps, starts from 4096 seeded resets,
  deterministic evaluation on 128 episodes from held-out seeds at 10 points. Hyper-parameters
  follow brax / mujoco_playground manipulation PPO (discount 0.97 -> 0.99 for 500-step episodes,
  entropy 1e-2, lr 3e-4, 32 minibatches x 8 updates, unroll 10, observation normalisation).
- ``tiny``: a CPU smoke run that must finish and improve its return: 4 envs, episodes of 12
  steps, 2 solver iterations (MJX on CPU is ~1000x slower than native MuJoCo; these shortcuts are
  for this run only), 1,536 env steps, evaluation on 4 episodes at 3 points. It still compiles
  the MJX step twice (training and evaluation), minutes on a CPU.
"""

import ml_collections


def get_config(variant: str = "paper") -> ml_collections.ConfigDict:
  """The brax PPO (MJX envs) config of one variant.

  Args:
    variant: "paper" or "tiny" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  if variant not in ("paper", "tiny"):
    raise ValueError(f"unknown ppo_mjx variant {variant!r}; valid: ['paper', 'tiny']")
  c = ml_collections.ConfigDict()
  c.variant = variant
  c.suite = "metaworld"
  c.task = "drawer-open"
  c.seed = 0
  c.num_train_starts = 4096  # start bank of training episodes: seeds seed*10**6 + [0, n)
  c.num_eval_starts = 128  # held-out starts: seeds seed*10**6 + 500_000 + [0, n)
  c.horizon = 0  # 0 = the suite's (MetaWorld 500); terminal
  c.solver_iterations = 0  # 0 = the model's (MetaWorld 50)
  c.ls_iterations = 0
  c.time_limit_s = 0.0  # > 0: stop at the first evaluation point past this wall time
  c.ppo = ml_collections.ConfigDict(
    dict(
      num_timesteps=50_000_000,
      max_devices_per_host=1,  # one accelerator (0 = every local device)
      num_envs=4096,
      num_eval_envs=128,
      num_evals=10,
      unroll_length=10,
      batch_size=512,
      num_minibatches=32,
      num_updates_per_batch=8,
      learning_rate=3e-4,
      entropy_cost=1e-2,
      discounting=0.99,
      gae_lambda=0.95,
      reward_scaling=1.0,
      clipping_epsilon=0.2,
      max_grad_norm=1.0,
      normalize_observations=True,
      deterministic_eval=True,
      policy_hidden_layer_sizes=(256, 256, 256),
      value_hidden_layer_sizes=(256, 256, 256),
    )
  )
  if variant == "tiny":
    c.num_train_starts = 16
    c.num_eval_starts = 4
    c.horizon = 12
    c.solver_iterations = 2
    c.ls_iterations = 2
    c.ppo.update(
      dict(
        num_timesteps=1536,
        num_envs=4,
        num_eval_envs=4,
        num_evals=3,
        unroll_length=12,
        batch_size=4,
        num_minibatches=4,
        num_updates_per_batch=4,
        learning_rate=3e-3,
        entropy_cost=1e-3,
        discounting=0.9,
        policy_hidden_layer_sizes=(32, 32),
        value_hidden_layer_sizes=(32, 32),
      )
    )
  return c
