"""PPO's loop and networks: the running input statistics, a tiny end-to-end run on a 1-D reaching
task, and one compilation per setting (the loss maths: tests/test_ppo_losses.py)."""

import collections

import jax
import jax.numpy as jnp
import numpy as np

from tests import toy_reach
from vipro_jax.policies import ppo
from vipro_jax.policies.ppo import train as ppo_train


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


# jax.monitoring's event for one trace of a jitted function to a jaxpr (kwarg fun_name).
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


def _traced(fn):
  """Runs fn(); returns (its value, the number of traces per function name meanwhile)."""
  counts = collections.Counter()

  def listener(event, duration, **kw):
    if event == TRACE_EVENT:
      counts[kw.get("fun_name")] += 1

  jax.monitoring.register_event_duration_secs_listener(listener)
  try:
    return fn(), counts
  finally:
    jax.monitoring.unregister_event_duration_listener(listener)


def test_train_ppo_compiles_once_per_settings():
  """A second train_ppo with the same settings and shapes traces nothing (the learner of those
  settings is kept); other settings build and trace their own."""
  hyper = ppo.PPOHyper(num_iterations=2, num_epochs=2, num_minibatches=2, hidden=(8,))
  collect, evaluate = toy_reach.reach_1d(n_env=8, horizon=4)
  ppo_train.learner_for.cache_clear()
  run = lambda h, seed: ppo.train_ppo(collect, evaluate, 1, 1, jax.random.key(seed), h)
  first, n1 = _traced(lambda: run(hyper, 0))
  ours = ("init", "sample", "mean_action", "update")
  assert all(n1[f] >= 1 for f in ours), n1
  second, n2 = _traced(lambda: run(hyper, 1))
  assert sum(n2.values()) == 0, n2  # nothing at all is traced again
  assert ppo.learner_for(hyper, 1, 1) is ppo.learner_for(ppo.PPOHyper(**vars(hyper)), 1, 1)
  assert second.metrics[0]["loss"] != first.metrics[0]["loss"]  # another seed, another run
  _, n3 = _traced(lambda: run(ppo.PPOHyper(**dict(vars(hyper), clip_eps=0.3)), 0))
  assert all(n3[f] >= 1 for f in ours), n3
