"""PPO on frozen features (the paper's PPO rows of Table IV; reward as in MVP, Xiao et al. 2022).

Contract
- ``compute_gae(rewards, values, dones, last_value, gamma, lam)`` (Schulman et al. 2016, eq. 16):
  delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t (V_T = ``last_value``),
  A_t = delta_t + gamma lam (1 - d_t) A_{t+1}; returns = A + V. Arrays are time-major [T, ...];
  ``dones[t]`` = the episode ended after step t (no bootstrap across it). Pure, ``lax.scan``.
- ``ppo_loss(params, apply_fn, batch, hyper)`` (Schulman et al. 2017, eq. 7 + value + entropy):
  ratio = exp(logp - logp_old); L_pi = -mean(min(ratio A, clip(ratio, 1-eps, 1+eps) A));
  L_v = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)) (clipped value loss,
  as MVP's PPO); loss = L_pi + c_v L_v - c_e H. Returns (loss, metrics).
- ``ActorCritic``: separate policy and value MLPs over the same input ([embedding, proprio],
  normalised by running mean/std of the collected inputs); diagonal Gaussian policy with a
  state-independent log-std (init log 1.0, MVP's ``init_noise_std``); the evaluation uses the mean.
- ``train_ppo(collect, evaluate, input_dim, action_dim, key, hyper)``: ``num_iterations`` x
  (collect rollouts -> GAE -> ``num_epochs`` x minibatch Adam steps, jitted + ``lax.scan``) with a
  deterministic evaluation after each iteration; best success kept (as for BC).

Settings (``PPOHyper`` defaults, "MVP-style": clip 0.2, 10 epochs, 4 minibatches, Adam 3e-4, grad
norm 1.0, gamma 0.99, lambda 0.95, value coef 1.0 with clipping, no entropy bonus, init std 1.0,
advantages normalised over the iteration's batch, MLPs (256, 128, 64) ELU). The horizon ends an
episode as a terminal state (fixed-horizon tasks; the policy does not see time).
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


def compute_gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimates and returns (module docstring); time-major arrays."""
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
    """Sum over the last axis of log N(x; mean, exp(log_std)^2)."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


@dataclasses.dataclass(frozen=True)
class PPOHyper:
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

    @classmethod
    def from_config(cls, cfg) -> "PPOHyper":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if k == "hidden" else v) for k, v in dict(cfg).items() if k in names})


def ppo_loss(params, apply_fn: Callable, batch: dict, hyper: PPOHyper):
    """Clipped PPO objective (module docstring). batch: x, action, logp, value, adv, ret."""
    mean, log_std, value = apply_fn(params, batch["x"])
    logp = gaussian_log_prob(batch["action"], mean, log_std)
    ratio = jnp.exp(logp - batch["logp"])
    adv = batch["adv"]
    eps = hyper.clip_eps
    pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - eps, 1 + eps) * adv))
    v_clipped = batch["value"] + jnp.clip(value - batch["value"], -eps, eps)
    v_loss = 0.5 * jnp.mean(jnp.maximum(jnp.square(value - batch["ret"]), jnp.square(v_clipped - batch["ret"])))
    ent = jnp.mean(jnp.broadcast_to(gaussian_entropy(log_std), logp.shape))
    loss = pg + hyper.value_coef * v_loss - hyper.entropy_coef * ent
    metrics = {"loss": loss, "policy_loss": pg, "value_loss": v_loss, "entropy": ent,
               "approx_kl": jnp.mean(batch["logp"] - logp),
               "clip_frac": jnp.mean((jnp.abs(ratio - 1) > eps).astype(jnp.float32))}
    return loss, metrics


class ActorCritic(nn.Module):
    """(x f[B, D]) -> (mean f[B, A], log_std f[A], value f[B]); x normalised by ``obs_stats``."""

    action_dim: int
    hidden: Sequence[int] = (256, 128, 64)
    init_std: float = 1.0

    @nn.compact
    def __call__(self, x, obs_mean, obs_std):
        x = (x - obs_mean) / obs_std
        h = x
        for i, w in enumerate(self.hidden):
            h = nn.elu(nn.Dense(w, name=f"pi_{i}")(h))
        mean = nn.Dense(self.action_dim, name="pi_out", kernel_init=nn.initializers.normal(1e-2))(h)
        v = x
        for i, w in enumerate(self.hidden):
            v = nn.elu(nn.Dense(w, name=f"vf_{i}")(v))
        value = nn.Dense(1, name="vf_out")(v)[..., 0]
        log_std = self.param("log_std", lambda k, s: jnp.full(s, math.log(self.init_std)), (self.action_dim,))
        return mean, log_std, value


@flax.struct.dataclass
class PPOState:
    params: Any
    opt_state: Any
    obs_mean: jax.Array
    obs_var: jax.Array
    obs_count: jax.Array


def update_obs_stats(state: PPOState, x) -> PPOState:
    """Parallel (Chan et al.) update of the running mean/variance with a batch x f[M, D]."""
    x = jnp.reshape(x, (-1, x.shape[-1]))
    n_b = x.shape[0]
    m_b = jnp.mean(x, 0)
    v_b = jnp.var(x, 0)
    n = state.obs_count + n_b
    delta = m_b - state.obs_mean
    mean = state.obs_mean + delta * n_b / n
    m2 = state.obs_var * state.obs_count + v_b * n_b + jnp.square(delta) * state.obs_count * n_b / n
    return state.replace(obs_mean=mean, obs_var=m2 / n, obs_count=n)


def make_apply(model: ActorCritic, state_stats=None):
    def apply(params, x, obs_mean, obs_var):
        return model.apply({"params": params}, x, obs_mean, jnp.sqrt(obs_var + 1e-8))
    return apply


@dataclasses.dataclass
class PPOResult:
    success: np.ndarray  # f32[num_iterations]
    best_success: float
    best_iteration: int
    metrics: list
    state: PPOState


def train_ppo(collect: Callable, evaluate: Callable, input_dim: int, action_dim: int,
              key: jax.Array, hyper: PPOHyper, progress: bool = False, desc: str = "ppo") -> PPOResult:
    """PPO loop (module docstring).

    collect(iteration, policy_fn, key) -> dict of time-major arrays [T, E, ...]: "x" (inputs),
      "action", "logp", "value", "reward", "done"; plus "last_value" f[E] (0 at a terminal end).
    policy_fn(x f[B, D], key) -> dict(action, logp, value) (sampling; jitted, non-blocking).
    evaluate(iteration, mean_fn) -> success rate in [0, 1]; mean_fn(x) -> mean action.
    """
    from tqdm.auto import tqdm

    model = ActorCritic(action_dim=action_dim, hidden=tuple(hyper.hidden), init_std=hyper.init_std)
    k_init, k_loop = jax.random.split(key)
    params = model.init(k_init, jnp.zeros((1, input_dim)), jnp.zeros((input_dim,)), jnp.ones((input_dim,)))["params"]
    tx = optax.chain(optax.clip_by_global_norm(hyper.max_grad_norm), optax.adam(hyper.learning_rate))
    state = PPOState(params=params, opt_state=tx.init(params), obs_mean=jnp.zeros((input_dim,)),
                     obs_var=jnp.ones((input_dim,)), obs_count=jnp.zeros(()) + 1e-4)
    apply = make_apply(model)

    @jax.jit
    def sample(state, x, k):
        mean, log_std, value = apply(state.params, x, state.obs_mean, state.obs_var)
        a = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
        return {"action": a, "logp": gaussian_log_prob(a, mean, log_std), "value": value}

    @jax.jit
    def mean_action(state, x):
        return apply(state.params, x, state.obs_mean, state.obs_var)[0]

    @jax.jit
    def update(state, data, k):
        adv, ret = compute_gae(data["reward"], data["value"], data["done"], data["last_value"],
                               hyper.gamma, hyper.lam)
        flat = {n: jnp.reshape(v, (-1,) + v.shape[2:]) for n, v in
                dict(x=data["x"], action=data["action"], logp=data["logp"], value=data["value"],
                     adv=adv, ret=ret).items()}
        if hyper.normalize_advantages:
            flat["adv"] = (flat["adv"] - flat["adv"].mean()) / (flat["adv"].std() + 1e-8)
        m = flat["x"].shape[0]
        mb = m // hyper.num_minibatches

        def loss_fn(p, b):
            fn = lambda pp, x: apply(pp, x, state.obs_mean, state.obs_var)
            return ppo_loss(p, fn, b, hyper)

        def epoch(carry, ek):
            params, opt_state = carry
            perm = jax.random.permutation(ek, m)[: mb * hyper.num_minibatches]
            batches = jax.tree.map(lambda v: v[perm].reshape((hyper.num_minibatches, mb) + v.shape[1:]), flat)

            def step(c, b):
                p, o = c
                (_, met), g = jax.value_and_grad(loss_fn, has_aux=True)(p, b)
                u, o = tx.update(g, o, p)
                return (optax.apply_updates(p, u), o), met

            (params, opt_state), mets = jax.lax.scan(step, (params, opt_state), batches)
            return (params, opt_state), mets

        (params, opt_state), mets = jax.lax.scan(epoch, (state.params, state.opt_state),
                                                 jax.random.split(k, hyper.num_epochs))
        return state.replace(params=params, opt_state=opt_state), jax.tree.map(jnp.mean, mets)

    success = np.zeros(hyper.num_iterations, np.float32)
    metrics = []
    for it in tqdm(range(hyper.num_iterations), desc=desc, disable=not progress, leave=False):
        k_c, k_u = jax.random.split(jax.random.fold_in(k_loop, it))
        data = collect(it, lambda x, k, _s=state: sample(_s, x, k), k_c)
        data = {n: jnp.asarray(v) for n, v in data.items()}
        # The update uses the normalisation the data were collected with (so the ratio starts at 1);
        # the running statistics then absorb this iteration's inputs for the next collection.
        state, met = update(state, data, k_u)
        state = update_obs_stats(state, data["x"])
        met = {n: float(v) for n, v in met.items()}
        met["mean_return"] = float(jnp.mean(jnp.sum(data["reward"], 0)))
        if not all(np.isfinite(v) for v in met.values()):
            raise FloatingPointError(f"train_ppo ({desc}): non-finite metrics at iteration {it}: {met}")
        success[it] = float(evaluate(it, lambda x, _s=state: mean_action(_s, x)))
        met["success"] = float(success[it])
        metrics.append(met)
    best_it = int(np.argmax(success))
    return PPOResult(success=success, best_success=float(success[best_it]), best_iteration=best_it,
                     metrics=metrics, state=state)
