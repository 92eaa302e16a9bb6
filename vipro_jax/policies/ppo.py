"""PPO on frozen features (the paper's PPO rows of Table IV; reward and loss as in MVP).

``train_ppo(collect, evaluate, input_dim, action_dim, key, hyper)`` runs ``num_iterations`` x
(collect -> ``compute_gae`` -> ``num_epochs`` x minibatch Adam steps on ``ppo_loss``), evaluating
after each iteration and keeping the best success (as BC does); ``PPOHyper`` holds every setting.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training.acme import running_statistics
from brax.training.agents.ppo import optimizer as brax_ppo_optimizer

# Added under the square root of the running variance (the normalisation's epsilon).
OBS_STD_EPS = 1e-8


def compute_gae(rewards, values, dones, last_value, gamma: float, lam: float):
  """Generalised advantage estimates (Schulman et al. 2016, eq. 16) and returns; pure, lax.scan.

  delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t (V_T = ``last_value``),
  A_t = delta_t + gamma lam (1 - d_t) A_{t+1}; returns = A + V.

  Args:
    rewards: f[T, ...], time-major.
    values: f[T, ...] value estimates.
    dones: [T, ...]: the episode ended after step t (no bootstrap across it; the horizon ends an
      episode as a terminal state).
    last_value: f[...] value after the last step.
    gamma: discount.
    lam: GAE lambda.

  Returns:
    (advantages f[T, ...], returns f[T, ...]).
  """
  rewards = jnp.asarray(rewards, jnp.float32)
  values = jnp.asarray(values, jnp.float32)
  notdone = 1.0 - jnp.asarray(dones, jnp.float32)
  next_values = jnp.concatenate([values[1:], jnp.asarray(last_value, jnp.float32)[None]], axis=0)
  deltas = rewards + gamma * notdone * next_values - values

  def body(adv_next, xs):
    delta, nd = xs
    adv = delta + gamma * lam * nd * adv_next
    return adv, adv

  _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), (deltas, notdone), reverse=True)
  return adv, adv + values


def gaussian_log_prob(x, mean, log_std):
  """Sum over the last axis of log N(x; mean, exp(log_std)^2).

  Args:
    x, mean, log_std: f[..., A] (broadcastable).

  Returns:
    f[...].
  """
  z = (x - mean) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std):
  """Entropy of a diagonal Gaussian, summed over the last axis.

  Args:
    log_std: f[..., A].

  Returns:
    f[...].
  """
  return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new):
  """KL(old || new) of diagonal Gaussians, summed over the last axis.

  sum_i log(s_new / s_old) + (s_old^2 + (m_old - m_new)^2) / (2 s_new^2) - 1/2 (the estimate
  rsl_rl and MVP's Isaac-Gym ancestor compute per minibatch for the adaptive schedule).

  Args:
    mean_old, log_std_old: the collecting policy, f[..., A].
    mean_new, log_std_new: the updated policy, f[..., A].

  Returns:
    f[...].
  """
  var_old = jnp.exp(2.0 * jnp.asarray(log_std_old))
  var_new = jnp.exp(2.0 * jnp.asarray(log_std_new))
  return jnp.sum(
    jnp.asarray(log_std_new)
    - jnp.asarray(log_std_old)
    + (var_old + jnp.square(jnp.asarray(mean_old) - jnp.asarray(mean_new))) / (2.0 * var_new)
    - 0.5,
    axis=-1,
  )


SCHEDULES = ("fixed", "adaptive", "cos")


def adaptive_kl_lr(
  lr, kl, desired_kl: float, factor: float = 1.5, min_lr: float = 1e-5, max_lr: float = 1e-2
):
  """rsl_rl's / brax's KL-adaptive step size (``PPOHyper`` "adaptive"); pure, works on floats and traced arrays.

  kl > 2 desired_kl -> max(lr / factor, min_lr); 0 < kl < desired_kl / 2 -> min(lr * factor,
  max_lr); otherwise lr. (kl == 0, e.g. the first minibatch after collection, leaves lr alone.)

  Args:
    lr: current learning rate.
    kl: measured KL.
    desired_kl: target KL.
    factor: step factor.
    min_lr, max_lr: bounds.

  Returns:
    The new learning rate (float32).
  """
  lr = jnp.asarray(lr, jnp.float32)
  kl = jnp.asarray(kl, jnp.float32)
  down = jnp.maximum(lr / factor, min_lr)
  up = jnp.minimum(lr * factor, max_lr)
  return jnp.where(
    kl > 2.0 * desired_kl, down, jnp.where((kl < 0.5 * desired_kl) & (kl > 0.0), up, lr)
  )


def cosine_lr(lr0, iteration, epoch, num_epochs: int, num_iterations: int):
  """MVP's ``adjust_learning_rate_cos``: lr0 * (1 + cos(pi * (i + e / E) / N)) / 2.

  Args:
    lr0: peak learning rate.
    iteration: i.
    epoch: e, the epoch within the iteration.
    num_epochs: E.
    num_iterations: N.

  Returns:
    The float32 learning rate.
  """
  frac = (
    jnp.asarray(iteration, jnp.float32) + jnp.asarray(epoch, jnp.float32) / num_epochs
  ) / num_iterations
  return jnp.asarray(lr0, jnp.float32) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))


def _set_lr(opt_state, lr):
  """Optimizer state of ``optax.inject_hyperparams`` with its learning rate replaced."""
  hp = dict(opt_state.hyperparams)
  hp["learning_rate"] = jnp.asarray(lr, hp["learning_rate"].dtype)
  return opt_state._replace(hyperparams=hp)


def current_lr(opt_state) -> float:
  """The learning rate held in an ``optax.inject_hyperparams`` optimizer state.

  Args:
    opt_state: the optimizer state.

  Returns:
    The learning rate as a Python float.
  """
  return float(opt_state.hyperparams["learning_rate"])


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
    if self.schedule not in SCHEDULES:
      raise ValueError(f"PPO schedule {self.schedule!r} unknown; valid: {', '.join(SCHEDULES)}")


def ppo_loss(params, apply_fn: Callable, batch: dict, hyper: PPOHyper):
  """Clipped PPO objective (Schulman et al. 2017, eq. 7) + clipped value loss - entropy bonus.

  ratio = exp(logp - logp_old); L_pi = -mean(min(ratio A, clip(ratio, 1-eps, 1+eps) A));
  L_v = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2));
  loss = L_pi + c_v L_v - c_e H.

  Args:
    params: actor-critic parameters.
    apply_fn: ``make_apply``'s function.
    batch: {"x", "action", "logp", "value", "adv", "ret"} of one minibatch.
    hyper: the settings (clip_eps, value_coef, entropy_coef).

  Returns:
    (loss, metrics dict).
  """
  mean, log_std, value = apply_fn(params, batch["x"])
  logp = gaussian_log_prob(batch["action"], mean, log_std)
  ratio = jnp.exp(logp - batch["logp"])
  adv = batch["adv"]
  eps = hyper.clip_eps
  pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - eps, 1 + eps) * adv))
  v_clipped = batch["value"] + jnp.clip(value - batch["value"], -eps, eps)
  v_loss = 0.5 * jnp.mean(
    jnp.maximum(jnp.square(value - batch["ret"]), jnp.square(v_clipped - batch["ret"]))
  )
  ent = jnp.mean(jnp.broadcast_to(gaussian_entropy(log_std), logp.shape))
  loss = pg + hyper.value_coef * v_loss - hyper.entropy_coef * ent
  metrics = {
    "loss": loss,
    "policy_loss": pg,
    "value_loss": v_loss,
    "entropy": ent,
    "approx_kl": jnp.mean(batch["logp"] - logp),
    "clip_frac": jnp.mean((jnp.abs(ratio - 1) > eps).astype(jnp.float32)),
  }
  if "old_mean" in batch:  # the collection policy's Gaussian: exact KL(old || new) per sample
    metrics["kl"] = jnp.mean(
      gaussian_kl(
        batch["old_mean"],
        batch["old_log_std"],
        jax.lax.stop_gradient(mean),
        jax.lax.stop_gradient(jnp.broadcast_to(log_std, mean.shape)),
      )
    )
  return loss, metrics


_ACTIVATIONS = {"elu": nn.elu, "selu": nn.selu, "tanh": jnp.tanh, "relu": nn.relu}


class ActorCritic(nn.Module):
  """(x f[B, D]) -> (mean f[B, A], log_std f[A], value f[B]); x normalised by ``obs_stats``.

  Separate policy and value MLPs over the same input ([embedding, proprio]); a diagonal Gaussian
  policy with a state-independent log-std (init log ``init_std``); evaluation uses the mean.

  ``orthogonal_init``: MVP's (stable-baselines) init: orthogonal weights, gain sqrt(2) on hidden
  layers, 0.01 on the policy output, 1.0 on the value output, zero biases. Otherwise flax's
  default init with the policy output drawn from N(0, 1e-2).
  """

  action_dim: int
  hidden: Sequence[int] = (256, 128, 64)
  init_std: float = 1.0
  activation: str = "elu"
  orthogonal_init: bool = False

  @nn.compact
  def __call__(self, x, obs_mean, obs_std):
    if self.activation not in _ACTIVATIONS:
      raise ValueError(
        f"ActorCritic: activation {self.activation!r}; valid: {sorted(_ACTIVATIONS)}"
      )
    act = _ACTIVATIONS[self.activation]
    if self.orthogonal_init:
      hid_init = nn.initializers.orthogonal(math.sqrt(2.0))
      pi_init, vf_init = nn.initializers.orthogonal(0.01), nn.initializers.orthogonal(1.0)
    else:
      hid_init = vf_init = nn.linear.default_kernel_init
      pi_init = nn.initializers.normal(1e-2)
    x = (x - obs_mean) / obs_std
    h = x
    for i, w in enumerate(self.hidden):
      h = act(nn.Dense(w, name=f"pi_{i}", kernel_init=hid_init)(h))
    mean = nn.Dense(self.action_dim, name="pi_out", kernel_init=pi_init)(h)
    v = x
    for i, w in enumerate(self.hidden):
      v = act(nn.Dense(w, name=f"vf_{i}", kernel_init=hid_init)(v))
    value = nn.Dense(1, name="vf_out", kernel_init=vf_init)(v)[..., 0]
    log_std = self.param(
      "log_std", lambda k, s: jnp.full(s, math.log(self.init_std)), (self.action_dim,)
    )
    return mean, log_std, value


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
    return jnp.square(self.obs_stats.std) - OBS_STD_EPS


def init_obs_stats(input_dim: int) -> running_statistics.RunningStatisticsState:
  """brax running statistics of f[input_dim] inputs: mean 0, std 1 until the first update.

  Args:
    input_dim: D.

  Returns:
    A ``RunningStatisticsState``.
  """
  return running_statistics.init_state(jnp.zeros((input_dim,), jnp.float32), std_eps=OBS_STD_EPS)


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


def make_apply(model: ActorCritic):
  """The actor-critic forward with input normalisation.

  Args:
    model: the `ActorCritic`.

  Returns:
    ``apply(params, x, obs_stats) -> (mean, log_std, value)`` with x normalised by ``obs_stats``.
  """

  def apply(params, x, obs_stats):
    return model.apply({"params": params}, x, obs_stats.mean, obs_stats.std)

  return apply


@dataclasses.dataclass
class PPOResult:
  success: np.ndarray  # f32[num_iterations]
  best_success: float
  best_iteration: int
  metrics: list
  state: PPOState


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
  collected episodes); the best evaluation success is kept.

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

  model = ActorCritic(
    action_dim=action_dim,
    hidden=tuple(hyper.hidden),
    init_std=hyper.init_std,
    activation=hyper.activation,
    orthogonal_init=hyper.orthogonal_init,
  )
  k_init, k_loop = jax.random.split(key)
  params = model.init(
    k_init, jnp.zeros((1, input_dim)), jnp.zeros((input_dim,)), jnp.ones((input_dim,))
  )["params"]
  # The lr is a hyperparameter in the optimizer state (inject_hyperparams): the schedules below
  # change it inside the jitted update without recompiling.
  tx = optax.inject_hyperparams(
    lambda learning_rate: optax.chain(
      optax.clip_by_global_norm(hyper.max_grad_norm), optax.adam(learning_rate)
    )
  )(learning_rate=hyper.learning_rate)
  state = PPOState(params=params, opt_state=tx.init(params), obs_stats=init_obs_stats(input_dim))
  apply = make_apply(model)

  @jax.jit
  def sample(state, x, k):
    mean, log_std, value = apply(state.params, x, state.obs_stats)
    a = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
    return {"action": a, "logp": gaussian_log_prob(a, mean, log_std), "value": value}

  @jax.jit
  def mean_action(state, x):
    return apply(state.params, x, state.obs_stats)[0]

  @jax.jit
  def update(state, data, k, iteration):
    adv, ret = compute_gae(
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
      return ppo_loss(p, fn, b, hyper)

    def epoch(carry, xs):
      params, opt_state = carry
      ek, e = xs
      if hyper.schedule == "cos":
        opt_state = _set_lr(
          opt_state,
          cosine_lr(hyper.learning_rate, iteration, e, hyper.num_epochs, hyper.num_iterations),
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

  success = np.zeros(hyper.num_iterations, np.float32)
  metrics = []
  for it in tqdm(range(hyper.num_iterations), desc=desc, disable=not progress, leave=False):
    k_c, k_u = jax.random.split(jax.random.fold_in(k_loop, it))
    data = collect(it, lambda x, k, _s=state: sample(_s, x, k), k_c)
    data = {n: jnp.asarray(v) for n, v in data.items()}
    # The update uses the normalisation the data were collected with (so the ratio starts at 1);
    # the running statistics then absorb this iteration's inputs for the next collection.
    state, met = update(state, data, k_u, jnp.asarray(it, jnp.int32))
    state = update_obs_stats(state, data["x"])
    met = {n: float(v) for n, v in met.items()}
    met["mean_return"] = float(jnp.mean(jnp.sum(data["reward"], 0)))
    if not all(np.isfinite(v) for v in met.values()):
      raise FloatingPointError(f"train_ppo ({desc}): non-finite metrics at iteration {it}: {met}")
    ev = evaluate(it, lambda x, _s=state: mean_action(_s, x))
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
