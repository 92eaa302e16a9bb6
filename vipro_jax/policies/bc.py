"""Behaviour cloning on frozen features (R3M's protocol): `BCPolicy` maps ``[embedding, proprio]``
f32[B, D] to actions f32[B, A]; `train_bc` trains K cells at once (vmap) with periodic evaluation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax


def policy_inputs(embedding: jax.Array, proprio: jax.Array) -> jax.Array:
  """The policy input (docs/protocol.md).

  Args:
    embedding: f[..., E] frozen features.
    proprio: f[..., P] proprioception.

  Returns:
    f32[..., E + P], ``[embedding, proprio]``.
  """
  return jnp.concatenate(
    [jnp.asarray(embedding, jnp.float32), jnp.asarray(proprio, jnp.float32)], axis=-1
  )


def torch_linear_init(fan_in: int):
  """PyTorch's default ``nn.Linear`` init (kaiming_uniform a=sqrt(5)): U(-1/sqrt(fan_in), ..).

  Args:
    fan_in: the layer's input width.

  Returns:
    A Flax initializer ``init(key, shape, dtype)``.
  """
  bound = 1.0 / math.sqrt(fan_in)

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


# ----------------------------------------------------------------------------- fused first layer
@jax.custom_vjp
def _bn_dense_train(x, gamma, beta, kernel, bias, eps):
  y, _ = _bn_dense_train_fwd(x, gamma, beta, kernel, bias, eps)
  return y


def _bn_stats(x, eps):
  mean = jnp.mean(x, axis=0)
  var = jnp.mean(jnp.square(x - mean), axis=0)  # biased, as torch normalises
  return mean, var, jax.lax.rsqrt(var + eps)


def _bn_dense_train_fwd(x, gamma, beta, kernel, bias, eps):
  mean, var, rstd = _bn_stats(x, eps)
  xhat = (x - mean) * rstd
  h = (xhat * gamma + beta) @ kernel + bias
  return h, (xhat, gamma, beta, kernel, eps)


def _bn_dense_train_bwd(res, g):
  xhat, gamma, beta, kernel, eps = res
  big = xhat.T @ g  # [D, H]: the single large product of the backward pass
  gsum = jnp.sum(g, axis=0)  # [H]
  d_kernel = gamma[:, None] * big + beta[:, None] * gsum[None, :]
  d_gamma = jnp.sum(kernel * big, axis=1)
  d_beta = kernel @ gsum
  # The input is a frozen feature: the module stop-gradients it, so its cotangent is zero.
  return jnp.zeros_like(xhat), d_gamma, d_beta, d_kernel, gsum, jnp.zeros_like(eps)


_bn_dense_train.defvjp(_bn_dense_train_fwd, _bn_dense_train_bwd)


def bn_dense(
  x,
  gamma,
  beta,
  kernel,
  bias,
  *,
  train: bool,
  running_mean=None,
  running_var=None,
  eps: float = 1e-5,
):
  """BatchNorm1d then Dense. ``train``: batch statistics (fused VJP; no gradient w.r.t. ``x``).

  The input is a frozen feature, so the custom VJP needs one matrix product instead of autodiff's
  two: with xhat the normalised batch and G = xhat^T g, dW = gamma*G + beta*sum_b g,
  dgamma = rowsum(W*G), dbeta = W sum_b g.

  Args:
    x: f[B, D] inputs (gradient stopped).
    gamma, beta: BatchNorm scale and bias [D].
    kernel, bias: Dense [D, H] and [H].
    train: use batch statistics.
    running_mean, running_var: the inference statistics [D].
    eps: BatchNorm epsilon.

  Returns:
    ``(h, (batch_mean, batch_var_unbiased))`` in training, ``(h, None)`` in inference; h f[B, H].
  """
  x = jax.lax.stop_gradient(x)
  eps = jnp.asarray(eps, x.dtype)
  if train:
    h = _bn_dense_train(x, gamma, beta, kernel, bias, eps)
    n = x.shape[0]
    mean = jnp.mean(x, axis=0)
    var_unbiased = jnp.sum(jnp.square(x - mean), axis=0) / max(n - 1, 1)
    return h, (mean, var_unbiased)
  y = (x - running_mean) * jax.lax.rsqrt(running_var + eps) * gamma + beta
  return y @ kernel + bias, None


class BCPolicy(nn.Module):
  """BatchNorm([embedding, proprio]) -> Dense 256 -> tanh -> Dense 256 -> tanh -> Dense A.

  mjrl's MLP, as R3M's BC uses it: the last layer's weights and bias are multiplied by
  ``last_layer_scale`` (1e-2) at initialisation; linear layers use PyTorch's default init; the
  BatchNorm follows ``torch.nn.BatchNorm1d`` (momentum 0.1, eps 1e-5, biased batch variance to
  normalise, unbiased in the running estimate).

  ``__call__(x f32[B, D], train)``; training needs ``mutable=["batch_stats"]``.
  """

  action_dim: int
  hidden: Sequence[int] = (256, 256)
  last_layer_scale: float = 1e-2
  bn_momentum: float = 0.1  # torch convention: new = (1 - m) * old + m * batch
  bn_eps: float = 1e-5

  @nn.compact
  def __call__(self, x, train: bool = False):
    d = x.shape[-1]
    gamma = self.param("bn_scale", nn.initializers.ones, (d,))
    beta = self.param("bn_bias", nn.initializers.zeros, (d,))
    r_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((d,), jnp.float32))
    r_var = self.variable("batch_stats", "var", lambda: jnp.ones((d,), jnp.float32))
    widths = list(self.hidden) + [self.action_dim]
    fan_ins = [d] + list(self.hidden)
    kernels, biases = [], []
    for i, (fi, w) in enumerate(zip(fan_ins, widths)):
      scale = self.last_layer_scale if i == len(widths) - 1 else 1.0
      init = torch_linear_init(fi)
      kernels.append(
        self.param(
          f"dense_{i}_kernel", lambda k, s, init=init, scale=scale: init(k, s) * scale, (fi, w)
        )
      )
      biases.append(
        self.param(f"dense_{i}_bias", lambda k, s, init=init, scale=scale: init(k, s) * scale, (w,))
      )
    h, stats = bn_dense(
      x,
      gamma,
      beta,
      kernels[0],
      biases[0],
      train=train,
      running_mean=r_mean.value,
      running_var=r_var.value,
      eps=self.bn_eps,
    )
    if train and not self.is_initializing():
      m = self.bn_momentum
      r_mean.value = (1 - m) * r_mean.value + m * stats[0]
      r_var.value = (1 - m) * r_var.value + m * stats[1]
    for kernel, bias in zip(kernels[1:], biases[1:]):
      h = jnp.tanh(h) @ kernel + bias
    return h


@flax.struct.dataclass
class BCState:
  """Everything that changes while training one BC policy (a pytree; K cells stack on axis 0)."""

  params: Any
  batch_stats: Any
  opt_state: Any
  step: jax.Array


@dataclasses.dataclass(frozen=True)
class BCHyper:
  """BC hyper-parameters; defaults are the paper's / R3M's (docs/protocol.md)."""

  hidden: tuple = (256, 256)
  learning_rate: float = 1e-3
  batch_size: int = 32
  num_steps: int = 20_000
  eval_every: int = 1_000
  last_layer_scale: float = 1e-2
  bn_momentum: float = 0.1
  bn_eps: float = 1e-5
  scan_unroll: int = 1

  @classmethod
  def from_config(cls, cfg) -> "BCHyper":
    """The fields of ``cfg`` that name a field (others ignored).

    Args:
      cfg: a ConfigDict or dict (``config.bc``).

    Returns:
      The `BCHyper`.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    kw = {k: (tuple(v) if k == "hidden" else v) for k, v in dict(cfg).items() if k in names}
    return cls(**kw)

  def __post_init__(self):
    # A zero batch trains on nothing and ends, much later, in a non-finite loss: refuse it here.
    for name in ("batch_size", "num_steps", "eval_every"):
      v = getattr(self, name)
      if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ValueError(f"bc.{name} must be a positive int, got {v!r}")
    if not self.learning_rate > 0:
      raise ValueError(f"bc.learning_rate must be > 0, got {self.learning_rate!r}")
    if not self.hidden or any(int(h) < 1 for h in self.hidden):
      raise ValueError(f"bc.hidden must list positive layer widths, got {self.hidden!r}")
    if self.num_steps % self.eval_every:
      raise ValueError(
        f"BCHyper: num_steps={self.num_steps} must be a multiple of eval_every={self.eval_every}"
      )


def make_model(action_dim: int, hyper: BCHyper) -> BCPolicy:
  """The `BCPolicy` of ``hyper``.

  Args:
    action_dim: A.
    hyper: the `BCHyper`.

  Returns:
    The (uninitialised) `BCPolicy`.
  """
  return BCPolicy(
    action_dim=action_dim,
    hidden=tuple(hyper.hidden),
    last_layer_scale=hyper.last_layer_scale,
    bn_momentum=hyper.bn_momentum,
    bn_eps=hyper.bn_eps,
  )


def make_optimizer(hyper: BCHyper) -> optax.GradientTransformation:
  """Adam at ``hyper.learning_rate``.

  Args:
    hyper: the `BCHyper`.

  Returns:
    The optax transformation.
  """
  return optax.adam(hyper.learning_rate)  # b1 0.9, b2 0.999, eps 1e-8: torch.optim.Adam defaults


def init_state(key: jax.Array, model: BCPolicy, tx, input_dim: int) -> BCState:
  """A fresh BC state.

  Args:
    key: PRNG key of the initialisation.
    model: the `BCPolicy`.
    tx: its optimizer.
    input_dim: D.

  Returns:
    `BCState` at step 0.
  """
  variables = model.init(key, jnp.zeros((2, input_dim), jnp.float32), train=False)
  params = variables["params"]
  return BCState(
    params=params,
    batch_stats=variables["batch_stats"],
    opt_state=tx.init(params),
    step=jnp.zeros((), jnp.int32),
  )


def bc_loss(params, batch_stats, model: BCPolicy, x, y):
  """MSE of the policy output against the demonstrated action (training-mode BatchNorm).

  Args:
    params, batch_stats: the policy's variables.
    model: the `BCPolicy`.
    x: f32[B, D] inputs.
    y: f32[B, A] demonstrated actions.

  Returns:
    ``(loss, new batch_stats)``.
  """
  pred, upd = model.apply(
    {"params": params, "batch_stats": batch_stats}, x, train=True, mutable=["batch_stats"]
  )
  return jnp.mean(jnp.square(pred - y)), upd["batch_stats"]


def train_step(state: BCState, x, y, model: BCPolicy, tx) -> tuple[BCState, jax.Array]:
  """One Adam step on one minibatch (pure).

  Args:
    state: the `BCState`.
    x: f32[B, D] inputs.
    y: f32[B, A] actions.
    model: the `BCPolicy`.
    tx: its optimizer.

  Returns:
    ``(new state, loss)``.
  """
  (loss, new_stats), grads = jax.value_and_grad(bc_loss, has_aux=True)(
    state.params, state.batch_stats, model, x, y
  )
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  return BCState(params, new_stats, opt_state, state.step + 1), loss


def sample_indices(key: jax.Array, num_valid, batch_size: int) -> jax.Array:
  """Uniform minibatch indices in [0, num_valid) drawn with replacement.

  Args:
    key: PRNG key.
    num_valid: rows in use (may be traced).
    batch_size: indices to draw.

  Returns:
    int32[batch_size].
  """
  return jax.random.randint(key, (batch_size,), 0, num_valid)


def make_train_chunk(model: BCPolicy, tx, batch_size: int, num_steps: int, unroll: int = 1):
  """f(state, key, inputs f32[N, D], targets f32[N, A], num_valid) -> (state, losses f32[num_steps]).

  Pure; ``num_valid`` may be traced (rows beyond it are padding), so demo sets of different
  sizes padded to one capacity share one compilation.

  Args:
    model: the `BCPolicy`.
    tx: its optimizer.
    batch_size: minibatch size.
    num_steps: steps per chunk (a ``lax.scan``).
    unroll: scan unroll.

  Returns:
    The chunk function above.
  """

  def chunk(state, key, inputs, targets, num_valid):
    def body(st, k):
      idx = sample_indices(k, num_valid, batch_size)
      return train_step(st, inputs[idx], targets[idx], model, tx)

    return jax.lax.scan(body, state, jax.random.split(key, num_steps), unroll=unroll)

  return chunk


def make_act_fn(model: BCPolicy):
  """The evaluation policy.

  Args:
    model: the `BCPolicy`.

  Returns:
    ``f(params, batch_stats, inputs f32[B, D]) -> mean action f32[B, A]`` (inference-mode BN).
  """

  def act(params, batch_stats, x):
    return model.apply({"params": params, "batch_stats": batch_stats}, x, train=False)

  return act


@dataclasses.dataclass
class BCResult:
  """Per cell: success at each evaluation point, its best, the losses and the final state."""

  eval_steps: list
  success: np.ndarray  # f32[K, num_evals]
  best_success: np.ndarray  # f32[K]
  best_step: np.ndarray  # int[K]
  loss_curve: np.ndarray  # f32[K, num_evals]: mean loss over each chunk
  state: BCState
  train_seconds: float = 0.0
  eval_seconds: float = 0.0


@functools.lru_cache(maxsize=64)
def _compiled(action_dim: int, input_dim: int, hyper: BCHyper, shared: bool, single: bool = False):
  """Jitted (vmapped init, vmapped chunk) per model/hyper, reused across cells (jit caches shapes).

  ``single``: one cell, same K=1-stacked interface but no vmap inside: XLA's CPU backend runs the
  batch-1 dot_generals and gathers of a vmapped step about 2x slower than the plain ones
  (3.5 vs 1.7 ms per step at D 2,052, docs/measurements.md).
  """
  model = make_model(action_dim, hyper)
  tx = make_optimizer(hyper)
  init_fn = jax.jit(jax.vmap(lambda kk: init_state(kk, model, tx, input_dim)))
  chunk = make_train_chunk(model, tx, hyper.batch_size, hyper.eval_every, hyper.scan_unroll)
  if single:

    def one(state, key, inputs, targets, num_valid):
      first = lambda t: jax.tree.map(lambda v: v[0], t)
      inputs, targets = (inputs, targets) if shared else (inputs[0], targets[0])
      st, losses = chunk(first(state), key[0], inputs, targets, num_valid[0])
      return jax.tree.map(lambda v: v[None], (st, losses))

    return init_fn, jax.jit(one)
  data_axis = None if shared else 0
  return init_fn, jax.jit(jax.vmap(chunk, in_axes=(0, 0, data_axis, data_axis, 0)))


EvaluateFn = Callable[[int, Any, Any], np.ndarray]
"""evaluate(eval_index, params[K,...], batch_stats[K,...]) -> success rate f32[K] in [0, 1]."""


def train_bc(
  inputs,
  targets,
  keys,
  hyper: BCHyper,
  evaluate: EvaluateFn | None = None,
  *,
  num_valid=None,
  progress: bool = False,
  desc: str = "bc",
) -> BCResult:
  """Train K BC policies at once (vmap) and evaluate every ``eval_every`` steps.

  MSE loss over batch and action dims, Adam, minibatches drawn uniformly with replacement, ``jit``
  + ``lax.scan`` over ``eval_every`` steps between evaluations.

  Args:
    inputs: f32[N, D] shared by all cells, or f32[K, N, D] one data set per cell.
    targets: f32[N, A] or f32[K, N, A] demonstrated actions.
    keys: PRNG keys [K] (one per cell: init + minibatch sampling).
    hyper: the `BCHyper`.
    evaluate: called with the stacked parameters of the K cells at each evaluation point.
    num_valid: int or int[K] rows in use (default N).
    progress: show a progress bar.
    desc: its label.

  Returns:
    A `BCResult` with K rows: success at each evaluation point, the best (max over points) and its
    step, the loss curve and the final state.
  """
  import time

  from tqdm.auto import tqdm

  keys = jnp.asarray(keys)
  if keys.ndim == 0 or (jnp.issubdtype(keys.dtype, jnp.uint32) and keys.ndim == 1):
    keys = keys[None]
  k = keys.shape[0]
  inputs = jnp.asarray(inputs, jnp.float32)
  targets = jnp.asarray(targets, jnp.float32)
  shared = inputs.ndim == 2
  if targets.ndim != inputs.ndim or targets.shape[:-1] != inputs.shape[:-1]:
    raise ValueError(f"train_bc: inputs {inputs.shape} and targets {targets.shape} disagree")
  if not shared and inputs.shape[0] != k:
    raise ValueError(f"train_bc: per-cell inputs have {inputs.shape[0]} cells but {k} keys")
  n = inputs.shape[-2]
  if n < 1:
    raise ValueError("train_bc: no training rows")
  nv = jnp.broadcast_to(jnp.asarray(n if num_valid is None else num_valid, jnp.int32), (k,))
  init_keys, train_keys = jnp.split(jax.vmap(lambda kk: jax.random.split(kk, 2))(keys), 2, axis=1)
  init_keys, train_keys = init_keys[:, 0], train_keys[:, 0]
  init_fn, chunk = _compiled(int(targets.shape[-1]), int(inputs.shape[-1]), hyper, shared, k == 1)
  state = init_fn(init_keys)
  num_evals = hyper.num_steps // hyper.eval_every
  success = np.full((k, num_evals), np.nan, np.float32)
  losses = np.zeros((k, num_evals), np.float32)
  t_train = t_eval = 0.0
  it = tqdm(range(num_evals), desc=desc, disable=not progress, leave=False)
  for e in it:
    t0 = time.perf_counter()
    chunk_keys = jax.vmap(lambda kk, e=e: jax.random.fold_in(kk, e))(train_keys)
    state, chunk_losses = chunk(state, chunk_keys, inputs, targets, nv)
    losses[:, e] = np.asarray(jnp.mean(chunk_losses, axis=-1))
    t_train += time.perf_counter() - t0
    if not np.all(np.isfinite(losses[:, e])):
      raise FloatingPointError(
        f"train_bc ({desc}): non-finite loss at step {(e + 1) * hyper.eval_every}: {losses[:, e]}"
      )
    if evaluate is not None:
      t0 = time.perf_counter()
      success[:, e] = np.asarray(evaluate(e, state.params, state.batch_stats), np.float32)
      t_eval += time.perf_counter() - t0
      it.set_postfix(loss=float(losses[:, e].mean()), success=float(success[:, e].mean()))
  if evaluate is not None:
    best = success.max(axis=1)
    best_step = (success.argmax(axis=1) + 1) * hyper.eval_every
  else:
    best = np.full((k,), np.nan, np.float32)
    best_step = np.zeros((k,), np.int64)
  return BCResult(
    eval_steps=[(e + 1) * hyper.eval_every for e in range(num_evals)],
    success=success,
    best_success=best,
    best_step=best_step,
    loss_curve=losses,
    state=state,
    train_seconds=t_train,
    eval_seconds=t_eval,
  )
