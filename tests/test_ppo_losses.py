"""PPO's loss maths (`vipro_jax.policies.ppo.losses`) on hand-computed cases and the published
formulas: GAE (Schulman et al. 2016, eq. 16), the clipped surrogate (Schulman et al. 2017, eq. 7),
the clipped value loss, the diagonal Gaussian's log-density, entropy and KL."""

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vipro_jax.policies.ppo import losses


# ---------------------------------------------------------------------------------------- GAE
def test_gae_hand_computed():
  r = np.array([[1.0], [0.0], [2.0]])
  v = np.array([[0.5], [1.0], [0.2]])
  # No episode end: deltas 1.4, -0.82, 3.15; A = delta + 0.72 * A_next.
  adv, ret = losses.compute_gae(r, v, np.zeros_like(r), np.array([1.5]), gamma=0.9, lam=0.8)
  np.testing.assert_allclose(adv[:, 0], [2.44256, 1.448, 3.15], rtol=1e-5)
  np.testing.assert_allclose(ret, adv + v, rtol=1e-6)
  # Episode ends after step 1: no bootstrap from V_2 and no advantage carried back across it.
  adv, _ = losses.compute_gae(
    r, v, np.array([[0.0], [1.0], [0.0]]), np.array([1.5]), gamma=0.9, lam=0.8
  )
  np.testing.assert_allclose(adv[:, 0], [0.68, -1.0, 3.15], rtol=1e-5)


def test_gae_lambda_one_is_discounted_return_minus_value():
  rng = np.random.default_rng(0)
  r = rng.normal(size=(6, 2))
  v = rng.normal(size=(6, 2))
  adv, ret = losses.compute_gae(r, v, np.zeros_like(r), np.zeros(2), gamma=0.95, lam=1.0)
  g = np.zeros(2)
  want = np.zeros_like(r)
  for t in reversed(range(6)):
    g = r[t] + 0.95 * g
    want[t] = g
  np.testing.assert_allclose(ret, want, rtol=1e-5)
  np.testing.assert_allclose(adv, want - v, rtol=1e-5, atol=1e-6)


def test_gae_lambda_zero_is_the_td_error():
  """lambda = 0: A_t = r_t + gamma (1 - d_t) V_{t+1} - V_t, the one-step TD error."""
  rng = np.random.default_rng(1)
  r, v = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
  d = rng.random((5, 3)) < 0.3
  last = rng.normal(size=3)
  adv, _ = losses.compute_gae(r, v, d, last, gamma=0.9, lam=0.0)
  nxt = np.concatenate([v[1:], last[None]])
  np.testing.assert_allclose(adv, r + 0.9 * (1 - d) * nxt - v, rtol=1e-5, atol=1e-6)


def test_gae_envs_are_independent_and_a_final_done_ignores_last_value():
  rng = np.random.default_rng(2)
  r, v = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
  d = np.zeros((4, 2))
  d[-1] = 1.0  # the horizon ends both episodes
  a1, _ = losses.compute_gae(r, v, d, np.array([5.0, -5.0]), gamma=0.99, lam=0.95)
  a2, _ = losses.compute_gae(r, v, d, np.array([0.0, 0.0]), gamma=0.99, lam=0.95)
  np.testing.assert_allclose(a1, a2, rtol=1e-6)
  for e in range(2):  # each column is its own episode
    col, _ = losses.compute_gae(
      r[:, e : e + 1], v[:, e : e + 1], d[:, e : e + 1], np.zeros(1), gamma=0.99, lam=0.95
    )
    np.testing.assert_allclose(col[:, 0], a1[:, e], rtol=1e-6)


# ------------------------------------------------------------------------------- policy, value
@pytest.mark.parametrize(
  "ratio,adv,want",
  [
    (1.0, 2.0, -2.0),  # at the collecting policy: -A
    (1.1, 2.0, -2.2),  # inside the trust region: -ratio A
    (1.5, 2.0, -2.4),  # A > 0, ratio above 1 + eps: clipped at 1.2 A
    (0.5, 2.0, -1.0),  # A > 0, ratio below 1 - eps: min picks ratio A (pessimistic)
    (1.5, -2.0, 3.0),  # A < 0, ratio above 1 + eps: min picks ratio A (pessimistic)
    (0.5, -2.0, 1.6),  # A < 0, ratio below 1 - eps: clipped at 0.8 A
  ],
)
def test_clipped_policy_loss_hand_computed(ratio, adv, want):
  got = losses.clipped_policy_loss(jnp.array([ratio]), jnp.array([adv]), 0.2)
  np.testing.assert_allclose(got, want, rtol=1e-6)


def test_clipped_policy_loss_gradient_vanishes_only_where_the_clip_binds():
  f = lambda r, a: losses.clipped_policy_loss(jnp.array([r]), jnp.array([a]), 0.2)
  g = lambda r, a: float(jax.grad(f)(r, a))
  assert g(1.5, 2.0) == 0.0 and g(0.5, -2.0) == 0.0  # the clip binds: no push further out
  np.testing.assert_allclose(g(1.5, -2.0), 2.0, rtol=1e-6)  # pessimistic side: -A
  np.testing.assert_allclose(g(1.1, 2.0), -2.0, rtol=1e-6)
  # The batch mean.
  ratios, advs = jnp.array([1.0, 1.5, 0.5]), jnp.array([1.0, 2.0, -2.0])
  np.testing.assert_allclose(
    losses.clipped_policy_loss(ratios, advs, 0.2), (-1.0 - 2.4 + 1.6) / 3, rtol=1e-6
  )


def test_clipped_value_loss_hand_computed():
  # V 1.0, V_old 0.5, R 2.0, eps 0.2: max((1 - 2)^2, (0.7 - 2)^2) / 2 = 0.845 (the clipped term).
  np.testing.assert_allclose(
    losses.clipped_value_loss(jnp.array([1.0]), jnp.array([0.5]), jnp.array([2.0]), 0.2),
    0.845,
    rtol=1e-6,
  )
  # V 1.0, V_old 0.5, R 0.0: max(1, 0.49) / 2 = 0.5 (the unclipped term).
  np.testing.assert_allclose(
    losses.clipped_value_loss(jnp.array([1.0]), jnp.array([0.5]), jnp.array([0.0]), 0.2),
    0.5,
    rtol=1e-6,
  )
  # Within eps of V_old: the plain 0.5 (V - R)^2, averaged.
  v, vo, ret = jnp.array([0.6, 0.4]), jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0])
  np.testing.assert_allclose(
    losses.clipped_value_loss(v, vo, ret, 0.2), 0.5 * (0.16 + 0.16) / 2, rtol=1e-6
  )


# -------------------------------------------------------------------------------- the Gaussian
def test_entropy_and_log_prob_match_closed_form():
  ls = jnp.array([0.2, -1.0])
  np.testing.assert_allclose(
    losses.gaussian_entropy(ls),
    np.sum(0.5 * np.log(2 * np.pi * np.e * np.exp(2 * ls))),
    rtol=1e-6,
  )
  x, mu = np.array([0.5, -0.3]), np.array([0.1, 0.0])
  want = np.sum(-0.5 * ((x - mu) / np.exp(ls)) ** 2 - np.asarray(ls) - 0.5 * np.log(2 * np.pi))
  np.testing.assert_allclose(losses.gaussian_log_prob(x, mu, ls), want, rtol=1e-6)


def test_gaussian_kl_hand_computed():
  # 1-D: KL(N(0, 1) || N(1, 2^2)) = log 2 + (1 + 1) / 8 - 1/2.
  kl = losses.gaussian_kl(
    jnp.array([0.0]), jnp.array([0.0]), jnp.array([1.0]), jnp.array([math.log(2.0)])
  )
  np.testing.assert_allclose(kl, math.log(2.0) + 0.25 - 0.5, rtol=1e-6)
  # Sum over dimensions; zero for identical Gaussians; batch axes kept.
  m, ls = jnp.array([[0.3, -0.2], [1.0, 0.0]]), jnp.array([[-0.5, 0.1], [0.0, 0.2]])
  np.testing.assert_allclose(losses.gaussian_kl(m, ls, m, ls), [0.0, 0.0], atol=1e-7)
  want = sum(
    losses.gaussian_kl(
      m[:, i : i + 1], ls[:, i : i + 1], m[:, i : i + 1] + 0.5, ls[:, i : i + 1] * 0.5
    )
    for i in range(2)
  )
  np.testing.assert_allclose(losses.gaussian_kl(m, ls, m + 0.5, ls * 0.5), want, rtol=1e-6)


def test_entropy_and_kl_are_the_expectations_of_log_prob():
  """H = -E_p[log p], KL(p || q) = E_p[log p - log q], by Monte Carlo over 400k samples."""
  m_p, ls_p = np.array([0.3, -1.0]), np.array([-0.4, 0.2])
  m_q, ls_q = np.array([0.0, -0.5]), np.array([0.1, -0.1])
  x = m_p + np.exp(ls_p) * np.random.default_rng(3).normal(size=(400_000, 2))
  logp = np.asarray(losses.gaussian_log_prob(x, m_p, ls_p))
  logq = np.asarray(losses.gaussian_log_prob(x, m_q, ls_q))
  np.testing.assert_allclose(-logp.mean(), losses.gaussian_entropy(ls_p), atol=1e-2)
  np.testing.assert_allclose(
    (logp - logq).mean(), losses.gaussian_kl(m_p, ls_p, m_q, ls_q), atol=1e-2
  )


# ----------------------------------------------------------------------------- the whole loss
def _fixed_apply(params, x):
  b = x.shape[0]
  return (
    jnp.broadcast_to(params["mean"], (b, 1)),
    params["log_std"],
    jnp.broadcast_to(params["value"], (b,)),
  )


def _batch(adv, ratio, action=0.3, mean=0.1, log_std=-0.5):
  logp = float(
    losses.gaussian_log_prob(jnp.array([action]), jnp.array([mean]), jnp.array([log_std]))
  )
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


def _hyper(clip_eps=0.2, value_coef=1.0, entropy_coef=0.0):
  return SimpleNamespace(clip_eps=clip_eps, value_coef=value_coef, entropy_coef=entropy_coef)


def test_ppo_loss_hand_computed_clipping():
  hyper = _hyper()
  params, batch = _batch(adv=2.0, ratio=1.5)
  loss, m = losses.ppo_loss(params, _fixed_apply, batch, hyper)
  # Policy: min(1.5 * 2, 1.2 * 2) = 2.4. Value: max((1 - 2)^2, (0.5 + 0.2 - 2)^2) / 2 = 0.845.
  np.testing.assert_allclose(m["policy_loss"], -2.4, rtol=1e-5)
  np.testing.assert_allclose(m["value_loss"], 0.845, rtol=1e-5)
  np.testing.assert_allclose(loss, -2.4 + 0.845, rtol=1e-5)
  assert float(m["clip_frac"]) == 1.0
  np.testing.assert_allclose(m["approx_kl"], -math.log(1.5), rtol=1e-5)  # mean(logp_old - logp)
  # Clipped ratio: no gradient reaches the policy mean.
  g = jax.grad(lambda p: losses.ppo_loss(p, _fixed_apply, batch, hyper)[0])(params)
  assert float(jnp.abs(g["mean"]).max()) == 0.0
  # Negative advantage, ratio above 1 + eps: the unclipped (pessimistic) term wins.
  params, batch = _batch(adv=-2.0, ratio=1.5)
  _, m = losses.ppo_loss(params, _fixed_apply, batch, hyper)
  np.testing.assert_allclose(m["policy_loss"], 3.0, rtol=1e-5)
  # Inside the trust region the objective is ratio * A; gradient d/dmean = -A * ratio * dlogp/dmean.
  params, batch = _batch(adv=1.0, ratio=1.1)
  g = jax.grad(lambda p: losses.ppo_loss(p, _fixed_apply, batch, hyper)[1]["policy_loss"])(params)
  dlogp = (0.3 - 0.1) / math.exp(-0.5) ** 2
  np.testing.assert_allclose(g["mean"], [-1.1 * dlogp], rtol=1e-4)


def test_ppo_loss_weighs_value_and_entropy():
  params, batch = _batch(adv=2.0, ratio=1.5, log_std=-0.5)
  loss, m = losses.ppo_loss(params, _fixed_apply, batch, _hyper(value_coef=0.5, entropy_coef=0.1))
  ent = 0.5 * math.log(2 * math.pi * math.e) - 0.5
  np.testing.assert_allclose(m["entropy"], ent, rtol=1e-6)
  np.testing.assert_allclose(loss, -2.4 + 0.5 * 0.845 - 0.1 * ent, rtol=1e-5)
  assert "kl" not in m  # no collecting Gaussian given
  batch = dict(batch, old_mean=jnp.array([[0.1]]), old_log_std=jnp.array([[-0.5]]))
  _, m = losses.ppo_loss(params, _fixed_apply, batch, _hyper())
  np.testing.assert_allclose(m["kl"], 0.0, atol=1e-7)  # the same Gaussian
  batch = dict(batch, old_mean=jnp.array([[0.6]]))  # means 0.5 apart, std e^-0.5
  _, m = losses.ppo_loss(params, _fixed_apply, batch, _hyper())
  np.testing.assert_allclose(m["kl"], 0.25 / (2 * math.exp(-1.0)), rtol=1e-5)
