"""PPO pieces on hand-computed cases, plus a tiny end-to-end run on a 1-D reaching task."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from tests import toy_reach
from vipro_jax.policies import ppo


def test_gae_hand_computed():
  r = np.array([[1.0], [0.0], [2.0]])
  v = np.array([[0.5], [1.0], [0.2]])
  # No episode end: deltas 1.4, -0.82, 3.15; A = delta + 0.72 * A_next.
  adv, ret = ppo.compute_gae(r, v, np.zeros_like(r), np.array([1.5]), gamma=0.9, lam=0.8)
  np.testing.assert_allclose(adv[:, 0], [2.44256, 1.448, 3.15], rtol=1e-5)
  np.testing.assert_allclose(ret, adv + v, rtol=1e-6)
  # Episode ends after step 1: no bootstrap from V_2 and no advantage carried back across it.
  adv, _ = ppo.compute_gae(
    r, v, np.array([[0.0], [1.0], [0.0]]), np.array([1.5]), gamma=0.9, lam=0.8
  )
  np.testing.assert_allclose(adv[:, 0], [0.68, -1.0, 3.15], rtol=1e-5)


def test_gae_lambda_one_is_discounted_return_minus_value():
  rng = np.random.default_rng(0)
  r = rng.normal(size=(6, 2))
  v = rng.normal(size=(6, 2))
  adv, ret = ppo.compute_gae(r, v, np.zeros_like(r), np.zeros(2), gamma=0.95, lam=1.0)
  g = np.zeros(2)
  want = np.zeros_like(r)
  for t in reversed(range(6)):
    g = r[t] + 0.95 * g
    want[t] = g
  np.testing.assert_allclose(ret, want, rtol=1e-5)


def _fixed_apply(params, x):
  b = x.shape[0]
  return (
    jnp.broadcast_to(params["mean"], (b, 1)),
    params["log_std"],
    jnp.broadcast_to(params["value"], (b,)),
  )


def _batch(adv, ratio, action=0.3, mean=0.1, log_std=-0.5):
  logp = float(ppo.gaussian_log_prob(jnp.array([action]), jnp.array([mean]), jnp.array([log_std])))
  return (
    {"mean": jnp.array([mean]), "log_std": jnp.array([log_std]), "value": jnp.array(1.0)},
    {
      "x": jnp.zeros((1, 2)),
      "action": jnp.array([[action]]),
      "logp": jnp.array([logp - math.log(ratio)]),
      "value": jnp.array([0.5]),
      "adv": jnp.array([adv]),
      "ret": jnp.array([2.0]),
    },
  )


def test_ppo_loss_hand_computed_clipping():
  hyper = ppo.PPOHyper(clip_eps=0.2, value_coef=1.0, entropy_coef=0.0)
  params, batch = _batch(adv=2.0, ratio=1.5)
  loss, m = ppo.ppo_loss(params, _fixed_apply, batch, hyper)
  # Policy: min(1.5 * 2, 1.2 * 2) = 2.4. Value: max((1 - 2)^2, (0.5 + 0.2 - 2)^2) / 2 = 0.845.
  np.testing.assert_allclose(m["policy_loss"], -2.4, rtol=1e-5)
  np.testing.assert_allclose(m["value_loss"], 0.845, rtol=1e-5)
  np.testing.assert_allclose(loss, -2.4 + 0.845, rtol=1e-5)
  assert float(m["clip_frac"]) == 1.0
  # Clipped ratio: no gradient reaches the policy mean.
  g = jax.grad(lambda p: ppo.ppo_loss(p, _fixed_apply, batch, hyper)[0])(params)
  assert float(jnp.abs(g["mean"]).max()) == 0.0
  # Negative advantage, ratio above 1 + eps: the unclipped (pessimistic) term wins.
  params, batch = _batch(adv=-2.0, ratio=1.5)
  _, m = ppo.ppo_loss(params, _fixed_apply, batch, hyper)
  np.testing.assert_allclose(m["policy_loss"], 3.0, rtol=1e-5)
  # Inside the trust region the objective is ratio * A; gradient d/dmean = -A * ratio * dlogp/dmean.
  params, batch = _batch(adv=1.0, ratio=1.1)
  g = jax.grad(lambda p: ppo.ppo_loss(p, _fixed_apply, batch, hyper)[1]["policy_loss"])(params)
  dlogp = (0.3 - 0.1) / math.exp(-0.5) ** 2
  np.testing.assert_allclose(g["mean"], [-1.1 * dlogp], rtol=1e-4)


def test_entropy_and_log_prob_match_closed_form():
  ls = jnp.array([0.2, -1.0])
  np.testing.assert_allclose(
    ppo.gaussian_entropy(ls), np.sum(0.5 * np.log(2 * np.pi * np.e * np.exp(2 * ls))), rtol=1e-6
  )
  x, mu = np.array([0.5, -0.3]), np.array([0.1, 0.0])
  want = np.sum(-0.5 * ((x - mu) / np.exp(ls)) ** 2 - np.asarray(ls) - 0.5 * np.log(2 * np.pi))
  np.testing.assert_allclose(ppo.gaussian_log_prob(x, mu, ls), want, rtol=1e-6)


def test_running_obs_stats_equal_full_batch_stats():
  rng = np.random.default_rng(1)
  a, b = rng.normal(2, 3, size=(50, 3)), rng.normal(-1, 0.5, size=(30, 3))
  st = ppo.PPOState(params=None, opt_state=None, obs_stats=ppo.init_obs_stats(3))
  np.testing.assert_allclose(st.obs_mean, np.zeros(3))  # before any data: the identity
  np.testing.assert_allclose(st.obs_var, np.ones(3), rtol=1e-6)
  st = ppo.update_obs_stats(ppo.update_obs_stats(st, jnp.asarray(a)), jnp.asarray(b))
  allx = np.concatenate([a, b])
  np.testing.assert_allclose(st.obs_mean, allx.mean(0), rtol=1e-4)
  np.testing.assert_allclose(st.obs_var, allx.var(0), rtol=1e-4)


def test_train_ppo_learns_a_1d_reach():
  """Episodes of 8 steps: x_{t+1} = x_t + 0.25 a, reward -|x - 1|; success = end within 0.25 of 1."""
  hyper = ppo.PPOHyper(
    num_iterations=12,
    num_epochs=4,
    num_minibatches=2,
    learning_rate=3e-3,
    hidden=(16, 16),
    init_std=0.5,
  )
  collect, evaluate = toy_reach.reach_1d(n_env=32, horizon=8)

  res = ppo.train_ppo(collect, evaluate, 1, 1, jax.random.key(0), hyper)
  assert res.success.shape == (12,)
  assert res.best_success >= 0.9, res.success
  assert res.metrics[-1]["mean_return"] > res.metrics[0]["mean_return"]


def test_obs_normalisation_is_brax_running_statistics():
  """The policy sees (x - running mean) / sqrt(running var + 1e-8), brax's statistics, accumulated
  over iterations exactly as numpy over the concatenated inputs."""
  rng = np.random.default_rng(2)
  xs = [rng.normal(3.0, 2.0, size=(4, 6, 3)).astype(np.float32) for _ in range(3)]
  st = ppo.PPOState(params=None, opt_state=None, obs_stats=ppo.init_obs_stats(3))
  for x in xs:
    st = ppo.update_obs_stats(st, x)  # [T, E, D] batches, as train_ppo passes them
  allx = np.concatenate([x.reshape(-1, 3) for x in xs])
  np.testing.assert_allclose(st.obs_stats.std, np.sqrt(allx.var(0) + 1e-8), rtol=1e-4)
  model = ppo.ActorCritic(action_dim=2, hidden=(8,))
  params = model.init(jax.random.key(0), jnp.zeros((1, 3)), jnp.zeros(3), jnp.ones(3))["params"]
  apply = ppo.make_apply(model)
  got = apply(params, jnp.asarray(allx[:5]), st.obs_stats)[0]
  z = (allx[:5] - allx.mean(0)) / np.sqrt(allx.var(0) + 1e-8)
  want = model.apply({"params": params}, jnp.asarray(z), jnp.zeros(3), jnp.ones(3))[0]
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
