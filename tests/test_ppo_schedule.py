"""PPO learning-rate schedules: rsl_rl's KL-adaptive rule, MVP's cosine, and train_ppo
moving the lr held in its optimizer state (optax.inject_hyperparams)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import toy_reach
from vipro_jax.policies import ppo


def test_adaptive_kl_lr_hand_computed():
  f = lambda lr, kl: float(ppo.adaptive_kl_lr(lr, kl, desired_kl=0.01))
  np.testing.assert_allclose(f(1e-3, 0.05), 1e-3 / 1.5, rtol=1e-6)  # KL > 2 x desired: down
  np.testing.assert_allclose(f(1e-3, 0.001), 1.5e-3, rtol=1e-6)  # 0 < KL < desired / 2: up
  np.testing.assert_allclose(f(1e-3, 0.01), 1e-3, rtol=1e-6)  # inside the band: unchanged
  np.testing.assert_allclose(f(1e-3, 0.02), 1e-3, rtol=1e-6)  # boundaries are strict
  np.testing.assert_allclose(f(1e-3, 0.005), 1e-3, rtol=1e-6)
  np.testing.assert_allclose(f(1e-3, 0.0), 1e-3, rtol=1e-6)  # KL == 0 (no update yet): unchanged
  np.testing.assert_allclose(f(1.2e-5, 1.0), 1e-5, rtol=1e-6)  # floor 1e-5
  np.testing.assert_allclose(f(8e-3, 1e-6), 1e-2, rtol=1e-6)  # cap 1e-2
  # Other factor / bounds, and vectorised (pure jnp).
  out = ppo.adaptive_kl_lr(
    jnp.array([1e-3, 1e-3]),
    jnp.array([1.0, 1e-9]),
    desired_kl=0.1,
    factor=2.0,
    min_lr=1e-4,
    max_lr=1.5e-3,
  )
  np.testing.assert_allclose(out, [5e-4, 1.5e-3], rtol=1e-6)


def test_cosine_lr_is_mvps():
  np.testing.assert_allclose(ppo.cosine_lr(1e-3, 0, 0, 10, 20), 1e-3, rtol=1e-6)
  np.testing.assert_allclose(ppo.cosine_lr(1e-3, 10, 0, 10, 20), 0.5e-3, rtol=1e-5)
  # iteration 19, epoch 5 of 10: frac = 19.5 / 20.
  np.testing.assert_allclose(
    ppo.cosine_lr(1e-3, 19, 5, 10, 20), 1e-3 * 0.5 * (1 + math.cos(math.pi * 19.5 / 20)), rtol=1e-4
  )  # f32 cancellation


def test_unknown_schedule_rejected():
  with pytest.raises(ValueError, match="schedule"):
    ppo.PPOHyper.from_config({"schedule": "linear"})


# About 20 s each on 2 CPU cores: the default suite runs the adaptive rule (the one with branches)
# in its large-KL case; `-m slow` all four.
@pytest.mark.parametrize(
  "schedule",
  ["adaptive_large_kl"]
  + [pytest.param(s, marks=pytest.mark.slow) for s in ("adaptive_small_kl", "fixed", "cos")],
)
def test_train_ppo_moves_the_lr_in_its_state(schedule):
  collect, evaluate = toy_reach.reach_1d()
  lr0 = 1e-3
  kw = dict(
    num_iterations=2, num_epochs=2, num_minibatches=2, learning_rate=lr0, hidden=(8,), init_std=0.5
  )
  if schedule == "adaptive_large_kl":  # any real update has KL >> 2e-9: lr / 1.5 per step
    hyper = ppo.PPOHyper(schedule="adaptive", desired_kl=1e-9, **kw)
  elif schedule == "adaptive_small_kl":  # every KL < 500: lr * 1.5 per step, capped at 1e-2
    hyper = ppo.PPOHyper(schedule="adaptive", desired_kl=1e3, **kw)
  else:
    hyper = ppo.PPOHyper(schedule=schedule, **kw)
  res = ppo.train_ppo(collect, evaluate, 1, 1, jax.random.key(0), hyper)
  lrs = [m["learning_rate"] for m in res.metrics]
  state_lr = ppo.current_lr(res.state.opt_state)
  assert state_lr == pytest.approx(lrs[-1], rel=1e-6)
  assert all(
    np.isfinite(m["loss"]) and np.isfinite(m["kl"]) and m["kl"] >= -1e-6 for m in res.metrics
  )
  assert "eval_return" in res.metrics[0]
  steps = hyper.num_epochs * hyper.num_minibatches  # 4 lr updates per iteration
  if schedule == "adaptive_large_kl":
    # The first minibatch after a collection has KL ~ 0 (unchanged or up by rounding); every
    # later one divides by 1.5.
    assert lrs[0] <= lr0 * 1.5 / 1.5 ** (steps - 1) * (1 + 1e-5)
    assert lrs[1] <= lrs[0] * 1.5 / 1.5 ** (steps - 1) * (1 + 1e-5)
    assert state_lr >= 1e-5 * (1 - 1e-6)
  elif schedule == "adaptive_small_kl":
    assert lrs[0] >= lr0 * 1.5 ** (steps - 1) * (1 - 1e-5)
    assert state_lr == pytest.approx(1e-2, rel=1e-6)  # 1e-3 x 1.5^7 > 1e-2: clamped
  elif schedule == "fixed":
    assert lrs == pytest.approx([lr0, lr0], rel=1e-6)
  else:  # cos: the lr of the last epoch of each iteration
    want = [
      float(ppo.cosine_lr(lr0, i, hyper.num_epochs - 1, hyper.num_epochs, 2)) for i in range(2)
    ]
    assert lrs == pytest.approx(want, rel=1e-5)


def test_orthogonal_selu_actor_critic_init():
  model = ppo.ActorCritic(action_dim=2, hidden=(16, 8), activation="selu", orthogonal_init=True)
  params = model.init(jax.random.key(0), jnp.zeros((1, 5)), jnp.zeros(5), jnp.ones(5))["params"]
  w = np.asarray(params["pi_0"]["kernel"])  # 5 x 16, orthogonal rows scaled by sqrt(2)
  np.testing.assert_allclose(w @ w.T, 2.0 * np.eye(5), atol=1e-5)
  wo = np.asarray(params["pi_out"]["kernel"])  # 8 x 2: orthonormal columns x 0.01
  np.testing.assert_allclose(wo.T @ wo, 1e-4 * np.eye(2), atol=1e-8)
  with pytest.raises(ValueError, match="activation"):
    ppo.ActorCritic(action_dim=1, activation="gelu").init(
      jax.random.key(0), jnp.zeros((1, 2)), jnp.zeros(2), jnp.ones(2)
    )


def test_brax_adaptive_kl_rule_is_rsl_rls():
  """train_ppo runs brax's adaptive-KL step; it is rsl_rl's rule (``adaptive_kl_lr``, factor 1.5)
  on every side of both thresholds, the floor and the cap."""
  import optax
  from brax.training.agents.ppo import optimizer as brax_opt

  for lr in (1e-5, 1.2e-5, 1e-3, 8e-3, 1e-2):
    for kl in (0.0, 1e-9, 0.004, 0.005, 0.006, 0.01, 0.02, 0.021, 1.0):
      st = optax.inject_hyperparams(optax.adam)(learning_rate=lr).init({"w": jnp.zeros(2)})
      _, got = brax_opt.adaptive_kl_learning_rate(st, jnp.float32(kl), 0.01, 1e-5, 1e-2)
      want = ppo.adaptive_kl_lr(lr, kl, desired_kl=0.01)
      np.testing.assert_allclose(float(got), float(want), rtol=1e-6, err_msg=f"lr {lr} kl {kl}")


def test_brax_gaussian_kl_is_kl_old_new():
  """brax's KL for the adaptive rule is KL(old || new), rsl_rl's estimate (brax adds 1e-5 inside
  the log of the scale ratio)."""
  from brax.training.distribution import _NormalDistribution

  rng = np.random.default_rng(0)
  m_old, m_new = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
  ls_old, ls_new = rng.normal(scale=0.3, size=(5, 3)), rng.normal(scale=0.3, size=(5, 3))
  new = _NormalDistribution(jnp.asarray(m_new), jnp.exp(jnp.asarray(ls_new)))
  old = _NormalDistribution(jnp.asarray(m_old), jnp.exp(jnp.asarray(ls_old)))
  np.testing.assert_allclose(
    new.kl_divergence(old), ppo.gaussian_kl(m_old, ls_old, m_new, ls_new), rtol=1e-4, atol=1e-4
  )
