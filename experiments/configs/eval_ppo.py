"""PPO evaluation of frozen encoders (Table IV's PPO columns). ``--config=experiments/configs/eval_ppo.py:VARIANT``.

Settings (vipro_jax.policies.ppo): 20 iterations x 10 epochs (the paper); the rest is MVP's
published PPO configuration (ir413/mvp, configs/ppo/train/*.yaml and mvp/ppo/*.py, read through the
code search): 4 minibatches, clip 0.1, Adam 1e-3 with MVP's cosine schedule over the iterations
(``schedule="cos"``), grad norm 1, gamma 0.99, lambda 0.95, clipped value loss
mean(max(...)) (= ``value_coef`` 2 with our 1/2 factor), no entropy bonus, init std 1, pi and vf
MLPs (256, 128, 64) SELU with orthogonal init, over [embedding, proprio] (running-normalised: ours,
MVP feeds a learnt projection). ``schedule="adaptive"`` selects rsl_rl's KL-adaptive step size
(``desired_kl`` 0.016 as the Isaac-Gym PPO MVP's code descends from; MVP itself does not use it),
``"fixed"`` a constant lr. Dense rewards from the env (MetaWorld's own v3 reward, the kitchen task
core's); each iteration collects ``ppo.episodes_per_iteration`` full episodes (MVP: 32 steps x
many parallel envs; the paper does not say); success = mean-action evaluation on 50 episodes after
each iteration, best kept. PPO does not use demos: the demos axis is a single 0.

Variants:
- ``paper``: the protocol's tasks, cameras and seeds.
- ``tiny``: one task per suite, 64 px, 3 iterations, 4 episodes of <= 40 steps.
- ``state``: the no-vision control (true state instead of an embedding, no rendering) with the
  paper's PPO (20 iterations, 50 episodes each, 500 steps): drawer-open, button-press-topdown,
  knob1_on; seed 100.
- ``state_tiny``: drawer-open, 8 iterations of 16 episodes capped at 100 steps, fixed lr 3e-3,
  evaluation on 8 episodes (tests/test_ppo_real_env.py; ~40 s on 2 loaded cores).
"""

import ml_collections

from experiments.configs import eval_bc


def get_config(variant: str = "paper") -> ml_collections.ConfigDict:
  """The PPO evaluation config of one variant.

  Args:
    variant: one of "paper", "tiny", "state", "state_tiny" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = eval_bc.base("ppo")
  c.variant = variant
  c.demos = (0,)
  c.ppo = ml_collections.ConfigDict(
    dict(
      num_iterations=20,
      num_epochs=10,
      num_minibatches=4,
      learning_rate=1e-3,
      clip_eps=0.1,
      value_coef=2.0,
      entropy_coef=0.0,
      max_grad_norm=1.0,
      gamma=0.99,
      lam=0.95,
      init_std=1.0,
      hidden=(256, 128, 64),
      normalize_advantages=True,
      episodes_per_iteration=50,
      schedule="cos",
      desired_kl=0.016,
      min_lr=1e-5,
      max_lr=1e-2,
      activation="selu",
      orthogonal_init=True,
    )
  )
  if variant == "paper":
    pass
  elif variant == "tiny":
    c.suites = eval_bc._suites(["drawer-open"], ["top_cap2"], ["knob1_on"], ["left_cap2"])
    c.seeds = (100,)
    c.image_size = 64
    c.ppo.update(
      num_iterations=3, num_epochs=2, num_minibatches=2, hidden=(32, 32), episodes_per_iteration=4
    )
    c.eval.update(num_episodes=4, num_envs=4, max_steps=40)
  elif variant in ("state", "state_tiny"):
    c.use_state = True
    c.seeds = (100,)
    # The camera does not matter without vision: one per suite.
    c.suites = eval_bc._suites(
      ["drawer-open", "button-press-topdown"], ["top_cap2"], ["knob1_on"], ["left_cap2"]
    )
    if variant == "state_tiny":
      # A fixed lr 3e-3: MVP's cosine over 8 iterations decays before learning shows.
      c.suites = eval_bc._suites(["drawer-open"], ["top_cap2"], [], [])
      c.ppo.update(
        num_iterations=8, episodes_per_iteration=16, schedule="fixed", learning_rate=3e-3
      )
      c.eval.update(num_episodes=8, num_envs=16, max_steps=100)
  else:
    raise ValueError(
      f"eval_ppo: unknown variant {variant!r}; valid: paper, tiny, state, state_tiny"
    )
  return c
