"""PPO's loop (the paper's PPO rows of Table IV; reward and loss as in MVP).

``train_ppo(collect, evaluate, input_dim, action_dim, key, hyper)`` runs ``num_iterations`` x
(collect -> ``losses.compute_gae`` -> ``num_epochs`` x minibatch Adam steps on
``losses.ppo_loss``), evaluating after each iteration and keeping the best success (as BC does);
``PPOHyper`` holds every setting.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training.acme import running_statistics
from brax.training.agents.ppo import optimizer as brax_ppo_optimizer

from vipro_jax.policies.ppo import losses, networks, optimizer


@dataclasses.dataclass(frozen=True)
class PPOHyper:
  """PPO settings; defaults: clip 0.2, 10 epochs, 4 minibatches, Adam 3e-4 fixed, grad norm 1.0,
  gamma 0.99, lambda 0.95, value coef 1.0 with clipping, no entropy bonus, init std 1.0,
  advantages normalised over the iteration's batch, MLPs (256, 128, 64) ELU.

  ``schedule`` (the lr enters optax through ``optax.inject_hyperparams``, so changing it does not
  recompile): "fixed": ``learning_rate`` throughout; "adaptive": before every minibatch step, with
  kl the minibatch mean of ``gaussian_kl(collection policy, current policy)``, lr / 1.5 (floor
  ``min_lr``) when kl > 2 desired_kl, lr * 1.5 (cap ``max_lr``) when 0 < kl < desired_kl / 2,
  carried over between iterations (brax's ``adaptive_kl_learning_rate``; ``adaptive_kl_lr`` is
  the same rule); "cos": MVP's ``adjust_learning_rate_cos`` (``cosine_lr``).
  ``activation="selu"`` with ``orthogonal_init=True`` gives MVP's actor-critic
  (experiments/configs/eval_ppo.py selects MVP's published settings).
  """

  num_iterations: int = 20
  num_epochs: int = 10
  num_minibatches: int = 4
  learning_rate: float = 3e-4
  clip_eps: float = 0.2
  value_coef: float = 1.0
  entropy_coef: float = 0.0
  max_grad_norm: float = 1.0
  gamma: float = 0.99
  lam: float = 0.95
  init_std: float = 1.0
  hidden: tuple = (256, 128, 64)
  normalize_advantages: bool = True
  schedule: str = "fixed"  # "fixed" | "adaptive" | "cos" (class docstring)
  desired_kl: float = 0.016
  min_lr: float = 1e-5
  max_lr: float = 1e-2
  activation: str = "elu"  # "elu" | "selu" (MVP) | "tanh"
  orthogonal_init: bool = False  # MVP: orthogonal, gain sqrt(2); last layers 0.01 / 1.0

  @classmethod
  def from_config(cls, cfg) -> "PPOHyper":
    """The fields of ``cfg`` that name a field (others ignored).

    Args:
      cfg: a ConfigDict or dict (``config.ppo``).

    Returns:
      The `PPOHyper`.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(
      **{k: (tuple(v) if k == "hidden" else v) for k, v in dict(cfg).items() if k in names}
    )

  def __post_init__(self):
    object.__setattr__(self, "hidden", tuple(self.hidden))  # hashable: the learner's key
    if self.schedule not in optimizer.SCHEDULES:
      raise ValueError(
        f"PPO schedule {self.schedule!r} unknown; valid: {', '.join(optimizer.SCHEDULES)}"
      )


@flax.struct.dataclass
class PPOState:
  """PPO's training state: policy/value ``params``, optax ``opt_state`` and brax running
  statistics of the policy inputs (``obs_stats``)."""

  params: Any
  opt_state: Any
  obs_stats: running_statistics.RunningStatisticsState

  @property
  def obs_mean(self) -> jax.Array:
    """Returns: f[D], the running mean of the policy inputs."""
    return self.obs_stats.mean

  @property
  def obs_var(self) -> jax.Array:
    """Returns: f[D], the running population variance of everything seen so far."""
    return jnp.square(self.obs_stats.std) - networks.OBS_STD_EPS


def update_obs_stats(state: PPOState, x) -> PPOState:
  """Absorb a batch into the running statistics (brax's Welford update).

  Args:
    state: the `PPOState`.
    x: f[..., D] inputs.

  Returns:
    The state with updated ``obs_stats``.
  """
  x = jnp.reshape(jnp.asarray(x, jnp.float32), (-1, x.shape[-1]))
  return state.replace(obs_stats=running_statistics.update(state.obs_stats, x))


@dataclasses.dataclass
class PPOResult:
  success: np.ndarray  # f32[num_iterations]
  best_success: float
  best_iteration: int
  metrics: list
  state: PPOState


class PPOLearner:
  """PPO's jitted pieces for one setting: the actor-critic, the optimizer and four functions of
  arrays, traced once per input shape (jit's own cache) and reused by every `train_ppo` call with
  the same settings (`learner_for`).

  Attributes:
    hyper: the `PPOHyper` (bound here; nothing jitted takes it).
    input_dim: D.
    action_dim: A.
    model: the `networks.ActorCritic`.
    tx: the optimizer (`optimizer.make_optimizer`).
    init: ``init(key) -> PPOState`` (statistics mean 0, std 1).
    sample: ``sample(state, x f[B, D], key) -> dict(action, logp, value)``.
    mean_action: ``mean_action(state, x f[B, D]) -> f[B, A]``.
    update: ``update(state, data, key, iteration) -> (state, metrics)``: GAE, then ``num_epochs``
      x minibatch steps on ``losses.ppo_loss`` (data as ``train_ppo``'s ``collect`` returns it).
  """

  def __init__(self, hyper: PPOHyper, input_dim: int, action_dim: int):
    self.hyper, self.input_dim, self.action_dim = hyper, int(input_dim), int(action_dim)
    self.model = networks.ActorCritic(
      action_dim=self.action_dim,
      hidden=tuple(hyper.hidden),
      init_std=hyper.init_std,
      activation=hyper.activation,
      orthogonal_init=hyper.orthogonal_init,
    )
    self.tx = optimizer.make_optimizer(hyper.learning_rate, hyper.max_grad_norm)
    apply = networks.make_apply(self.model)
    model, tx, d = self.model, self.tx, self.input_dim

    def init(key):
      params = networks.init_params(model, key, d)
      return PPOState(
        params=params, opt_state=tx.init(params), obs_stats=networks.init_obs_stats(d)
      )

    def sample(state, x, k):
      mean, log_std, value = apply(state.params, x, state.obs_stats)
      a = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
      return {"action": a, "logp": losses.gaussian_log_prob(a, mean, log_std), "value": value}

    def mean_action(state, x):
      return apply(state.params, x, state.obs_stats)[0]

    def update(state, data, k, iteration):
      return _update(apply, tx, hyper, state, data, k, iteration)

    self.init = jax.jit(init)
    self.sample = jax.jit(sample)
    self.mean_action = jax.jit(mean_action)
    self.update = jax.jit(update)


@functools.lru_cache(maxsize=8)
def learner_for(hyper: PPOHyper, input_dim: int, action_dim: int) -> PPOLearner:
  """The `PPOLearner` of these settings, built on the first call and kept (8 settings at most):
  a sweep's cells with one setting compile PPO once.

  Args:
    hyper: the `PPOHyper` (frozen, hashable: the key with the sizes).
    input_dim: D.
    action_dim: A.

  Returns:
    The `PPOLearner`.
  """
  return PPOLearner(hyper, input_dim, action_dim)


def _update(apply, tx, hyper: PPOHyper, state: PPOState, data, k, iteration):
  """`PPOLearner.update` (traced under jit; ``apply``, ``tx`` and ``hyper`` are bound)."""
  adv, ret = losses.compute_gae(
    data["reward"], data["value"], data["done"], data["last_value"], hyper.gamma, hyper.lam
  )
  flat = {
    n: jnp.reshape(v, (-1,) + v.shape[2:])
    for n, v in dict(
      x=data["x"], action=data["action"], logp=data["logp"], value=data["value"], adv=adv, ret=ret
    ).items()
  }
  # The collection policy's Gaussian (params and input statistics are those it sampled with).
  old_mean, old_log_std, _ = apply(state.params, flat["x"], state.obs_stats)
  flat["old_mean"] = old_mean
  flat["old_log_std"] = jnp.broadcast_to(old_log_std, old_mean.shape)
  if hyper.normalize_advantages:
    flat["adv"] = (flat["adv"] - flat["adv"].mean()) / (flat["adv"].std() + 1e-8)
  m = flat["x"].shape[0]
  mb = m // hyper.num_minibatches

  def loss_fn(p, b):
    fn = lambda pp, x: apply(pp, x, state.obs_stats)
    return losses.ppo_loss(p, fn, b, hyper)

  def epoch(carry, xs):
    params, opt_state = carry
    ek, e = xs
    if hyper.schedule == "cos":
      opt_state = optimizer.set_lr(
        opt_state,
        optimizer.cosine_lr(
          hyper.learning_rate, iteration, e, hyper.num_epochs, hyper.num_iterations
        ),
      )
    perm = jax.random.permutation(ek, m)[: mb * hyper.num_minibatches]
    batches = jax.tree.map(
      lambda v: v[perm].reshape((hyper.num_minibatches, mb) + v.shape[1:]), flat
    )

    def step(c, b):
      p, o = c
      (_, met), g = jax.value_and_grad(loss_fn, has_aux=True)(p, b)
      if hyper.schedule == "adaptive":  # before this minibatch's step, as rsl_rl and brax
        # brax writes the new lr into the state's hyperparams dict: give it a copy.
        o, _ = brax_ppo_optimizer.adaptive_kl_learning_rate(
          o._replace(hyperparams=dict(o.hyperparams)),
          met["kl"],
          hyper.desired_kl,
          min_learning_rate=hyper.min_lr,
          max_learning_rate=hyper.max_lr,
        )
      met["learning_rate"] = o.hyperparams["learning_rate"]
      u, o = tx.update(g, o, p)
      return (optax.apply_updates(p, u), o), met

    (params, opt_state), mets = jax.lax.scan(step, (params, opt_state), batches)
    return (params, opt_state), mets

  (params, opt_state), mets = jax.lax.scan(
    epoch,
    (state.params, state.opt_state),
    (jax.random.split(k, hyper.num_epochs), jnp.arange(hyper.num_epochs)),
  )
  met = jax.tree.map(jnp.mean, mets)
  met["learning_rate"] = opt_state.hyperparams["learning_rate"]  # after the last step
  met["lr_mean"] = jnp.mean(mets["learning_rate"])
  return state.replace(params=params, opt_state=opt_state), met


def train_ppo(
  collect: Callable,
  evaluate: Callable,
  input_dim: int,
  action_dim: int,
  key: jax.Array,
  hyper: PPOHyper,
  progress: bool = False,
  desc: str = "ppo",
) -> PPOResult:
  """PPO: ``num_iterations`` x (collect -> GAE -> ``num_epochs`` x minibatch Adam steps, jitted).

  Inputs are normalised by brax's running statistics (Welford over every input collected so far,
  std = sqrt(var + 1e-8)), updated after each iteration's update so that the update sees the
  statistics the data were collected with. Per-iteration metrics include ``learning_rate`` (after
  the update), ``kl`` (mean minibatch Gaussian KL) and ``mean_return`` (mean dense return of the
  collected episodes); the best evaluation success is kept. The jitted pieces are those of
  ``learner_for(hyper, input_dim, action_dim)``: a second call with the same settings and data
  shapes compiles nothing.

  Args:
    collect: ``collect(iteration, policy_fn, key)`` -> dict of time-major arrays [T, E, ...]:
      "x" (inputs), "action", "logp", "value", "reward", "done"; plus "last_value" f[E] (0 at a
      terminal end). ``policy_fn(x f[B, D], key) -> dict(action, logp, value)`` samples (jitted,
      non-blocking).
    evaluate: ``evaluate(iteration, mean_fn)`` -> success rate in [0, 1], or a dict with
      "success" and other numbers (stored as ``eval_<name>`` in the metrics); ``mean_fn(x)`` ->
      mean action.
    input_dim: D.
    action_dim: A.
    key: PRNG key (init and sampling).
    hyper: the `PPOHyper`.
    progress: show a progress bar.
    desc: its label.

  Returns:
    A `PPOResult`.
  """
  from tqdm.auto import tqdm

  learner = learner_for(hyper, int(input_dim), int(action_dim))
  k_init, k_loop = jax.random.split(key)
  state = learner.init(k_init)
  success = np.zeros(hyper.num_iterations, np.float32)
  metrics = []
  for it in tqdm(range(hyper.num_iterations), desc=desc, disable=not progress, leave=False):
    k_c, k_u = jax.random.split(jax.random.fold_in(k_loop, it))
    data = collect(it, lambda x, k, _s=state: learner.sample(_s, x, k), k_c)
    data = {n: jnp.asarray(v) for n, v in data.items()}
    # The update uses the normalisation the data were collected with (so the ratio starts at 1);
    # the running statistics then absorb this iteration's inputs for the next collection.
    state, met = learner.update(state, data, k_u, jnp.asarray(it, jnp.int32))
    state = update_obs_stats(state, data["x"])
    met = {n: float(v) for n, v in met.items()}
    met["mean_return"] = float(jnp.mean(jnp.sum(data["reward"], 0)))
    if not all(np.isfinite(v) for v in met.values()):
      raise FloatingPointError(f"train_ppo ({desc}): non-finite metrics at iteration {it}: {met}")
    ev = evaluate(it, lambda x, _s=state: learner.mean_action(_s, x))
    if isinstance(ev, dict):  # {"success": rate, ...}: the rest lands in the metrics as eval_*
      met.update({f"eval_{n}": float(v) for n, v in ev.items() if n != "success"})
      ev = ev["success"]
    success[it] = float(ev)
    met["success"] = float(success[it])
    metrics.append(met)
  best_it = int(np.argmax(success))
  return PPOResult(
    success=success,
    best_success=float(success[best_it]),
    best_iteration=best_it,
    metrics=metrics,
    state=state,
  )
