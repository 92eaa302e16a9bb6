"""PPO evaluation of frozen encoders (Table IV's PPO columns). ``--config=experiments/configs/eval_ppo.py:VARIANT``.

Settings (vipro_jax.policies.ppo, "MVP-style"): 20 iterations x 10 epochs (the paper), 4 minibatches,
clip 0.2, Adam 3e-4, grad norm 1, gamma 0.99, lambda 0.95, clipped value loss (coef 1), no entropy
bonus, init std 1, MLPs (256, 128, 64) ELU over [embedding, proprio] (running-normalised); dense
rewards from the env (MetaWorld's own v3 reward, the kitchen task core's); each iteration collects
``ppo.episodes_per_iteration`` full episodes; success = mean-action evaluation on 50 episodes
after each iteration, best kept. PPO does not use demos: the demos axis is a single 0.

Variants: ``paper``; ``tiny`` (one task per suite, 64 px, 3 iterations, 4 episodes of <= 40 steps).
"""

import ml_collections

from experiments.configs import eval_bc


def get_config(variant: str = "paper") -> ml_collections.ConfigDict:
    c = eval_bc.base("ppo")
    c.variant = variant
    c.demos = (0,)
    c.ppo = ml_collections.ConfigDict(dict(
        num_iterations=20, num_epochs=10, num_minibatches=4, learning_rate=3e-4, clip_eps=0.2,
        value_coef=1.0, entropy_coef=0.0, max_grad_norm=1.0, gamma=0.99, lam=0.95, init_std=1.0,
        hidden=(256, 128, 64), normalize_advantages=True, episodes_per_iteration=50))
    if variant == "paper":
        pass
    elif variant == "tiny":
        c.suites = eval_bc._suites(["drawer-open"], ["top_cap2"], ["knob1_on"], ["left_cap2"])
        c.seeds = (100,)
        c.image_size = 64
        c.ppo.update(num_iterations=3, num_epochs=2, num_minibatches=2, hidden=(32, 32),
                     episodes_per_iteration=4)
        c.eval.update(num_episodes=4, num_envs=4, max_steps=40)
    else:
        raise ValueError(f"eval_ppo: unknown variant {variant!r}; valid: paper, tiny")
    return c
