"""brax PPO on the MJX scenes (state observation). ``--config=experiments/configs/ppo_mjx.py:VARIANT``.

One recipe, three sizes (the variants change only envs, batch, steps, evaluation and start-bank
sizes, never a hyper-parameter of the recipe):
- ``paper``: one H100: 4096 envs, 50 M env steps, 128 evaluation episodes at 10 points.
- ``cpu``: this project's 2-core CPU: 128 envs, 3 M env steps, 16 evaluation episodes at 12
  points, stopped at 2 h of wall time.
- ``tiny``: a smoke run with its own fast learner (not the recipe): 4 envs, 12-step episodes,
  1,536 env steps; it must finish and improve its return.

The recipe: drawer-open (any MetaWorld task via ``--config.task``), the task's 500-step episodes
as truncations (brax bootstraps the value at a time-out; these tasks have no terminal state),
the task's MJX scene (solver 5 / 8), starts drawn from seeded native resets, deterministic
evaluation on held-out starts. Hyper-parameters follow brax / mujoco_playground manipulation PPO
(discount 0.99 for 500-step episodes, entropy 1e-2, lr 3e-4, 32 minibatches x 8 updates, unroll
10, observation normalisation, rewards x 0.1: MetaWorld's reach 10 per step).
"""

import ml_collections

VARIANTS = ("paper", "cpu", "tiny")


def get_config(variant: str = "paper") -> ml_collections.ConfigDict:
  """The brax PPO (MJX envs) config of one variant.

  Args:
    variant: one of `VARIANTS` (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  if variant not in VARIANTS:
    raise ValueError(f"unknown ppo_mjx variant {variant!r}; valid: {list(VARIANTS)}")
  c = ml_collections.ConfigDict()
  c.variant = variant
  c.suite = "metaworld"
  c.task = "drawer-open"
  c.seed = 0
  c.num_train_starts = 4096  # start bank of training episodes: seeds seed*10**6 + [0, n)
  c.num_eval_starts = 128  # held-out starts: seeds seed*10**6 + 500_000 + [0, n)
  # MJX env settings (vipro_jax.envs.mjx.env.default_config): 0 / "" keep the task's own.
  c.horizon = 0  # episode_length; 0 = the task's (MetaWorld 500), a truncation
  c.solver_iterations = 0  # 0 = the scene's (5)
  c.ls_iterations = 0  # 0 = the scene's (8)
  c.impl = "jax"  # "warp" where MuJoCo Warp is installed
  c.compile_mode = "fast_compile"  # XLA CPU options of the MJX programs (mjx_compile.MODES)
  c.compilation_cache = True  # jax's persistent cache: a second start reuses the compiles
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
      reward_scaling=0.1,
      clipping_epsilon=0.2,
      max_grad_norm=1.0,
      normalize_observations=True,
      deterministic_eval=True,
      policy_hidden_layer_sizes=(256, 256, 256),
      value_hidden_layer_sizes=(256, 256, 256),
    )
  )
  if variant == "cpu":
    c.num_train_starts = 1024
    c.num_eval_starts = 16
    c.time_limit_s = 7200.0
    c.ppo.update(
      dict(num_timesteps=3_000_000, num_envs=128, num_eval_envs=16, num_evals=12, batch_size=32)
    )
  elif variant == "tiny":
    # Not the recipe at a small size: a few thousand steps must show learning, so the smoke run
    # has short episodes and a fast learner of its own.
    c.num_train_starts = 16
    c.num_eval_starts = 4
    c.horizon = 12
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
        reward_scaling=1.0,
        policy_hidden_layer_sizes=(32, 32),
        value_hidden_layer_sizes=(32, 32),
      )
    )
  return c
