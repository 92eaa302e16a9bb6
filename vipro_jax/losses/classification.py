"""Classification objectives of Vi-PRoM's stage 2 (paper Sec. III-C, Eqs. 2-4) and of supervised
pre-training.

Contract: pure functions of arrays; logits [..., K] float; labels int [...] or probabilities
[..., K]; returns a float32 scalar (mean over every labelled position).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

DEFAULT_TD_WEIGHT = 0.33  # lambda of Eq. 4 ("set as 0.33 in practice").


def cross_entropy(
  logits: jax.Array, labels: jax.Array, *, label_smoothing: float = 0.0
) -> jax.Array:
  """Mean softmax cross-entropy with integer labels: mean(-log softmax(logits)[label]).

  Args:
    logits: [..., K].
    labels: int [...], the same leading shape.
    label_smoothing: uniform label smoothing.

  Returns:
    The float32 scalar loss.
  """
  if not jnp.issubdtype(labels.dtype, jnp.integer):
    raise ValueError(f"cross_entropy: labels must be integers, got dtype {labels.dtype}")
  if logits.shape[:-1] != labels.shape:
    raise ValueError(
      f"cross_entropy: logits {logits.shape} and labels {labels.shape} must share the leading shape"
    )
  logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
  nll = -jnp.take_along_axis(logp, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]
  if label_smoothing:
    nll = (1.0 - label_smoothing) * nll - label_smoothing * jnp.mean(logp, axis=-1)
  return jnp.mean(nll)


def soft_cross_entropy(logits: jax.Array, probs: jax.Array) -> jax.Array:
  """Mean cross-entropy against target distributions: mean(-sum_c p_c log softmax(logits)_c).

  Args:
    logits: [..., K].
    probs: target distributions, the same shape (gradient stopped).

  Returns:
    The float32 scalar loss.
  """
  if logits.shape != probs.shape:
    raise ValueError(f"soft_cross_entropy: logits {logits.shape} and probs {probs.shape} differ")
  logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
  return jnp.mean(-jnp.sum(jax.lax.stop_gradient(probs.astype(jnp.float32)) * logp, axis=-1))


def pseudo_label_loss(
  logits: jax.Array, labels_or_probs: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
  """Visual-semantics loss L_VS (paper Eq. 2): L_VS = -E_D sum_c T(x)_c log h1(f(x))_c.

  Args:
    logits: h1(f(x)), [B, K] or [B, N, K] (one row per frame of a clip).
    labels_or_probs: the teacher's output T(x): hard labels int [B] / [B, N] (top-1
      pseudo-labels) or probabilities float [B, K] / [B, N, K]. Per-clip targets ([B] or [B, K])
      are broadcast over the N frames of [B, N, K] logits.
    mask: optional bool / float [B] or [B, N] (broadcast like the targets): positions without a
      label are left out and their label slots never read as a class.

  Returns:
    The float32 scalar mean over the labelled positions (0 when none is).
  """
  t = labels_or_probs
  integer = jnp.issubdtype(t.dtype, jnp.integer)
  lead = logits.shape[:-1]
  want = t.ndim if integer else t.ndim - 1
  if logits.ndim == 3 and want == 1:  # per-clip target for per-frame logits
    t = jnp.broadcast_to(
      t[:, None] if integer else t[:, None, :], lead if integer else logits.shape
    )
  if integer:
    if t.shape != lead:
      raise ValueError(
        f"pseudo_label_loss: labels {labels_or_probs.shape} do not match logits {logits.shape}"
      )
  elif t.shape != logits.shape:
    raise ValueError(
      f"pseudo_label_loss: probabilities {labels_or_probs.shape} do not match logits "
      f"{logits.shape} (K classes must agree)"
    )
  if mask is None:
    return cross_entropy(logits, t) if integer else soft_cross_entropy(logits, t)
  m = mask.astype(jnp.float32)
  if logits.ndim == 3 and m.ndim == 1:
    m = jnp.broadcast_to(m[:, None], lead)
  if m.shape != lead:
    raise ValueError(f"pseudo_label_loss: mask {mask.shape} does not match logits {logits.shape}")
  logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
  if integer:
    safe = jnp.where(m > 0, t, 0).astype(jnp.int32)
    nll = -jnp.take_along_axis(logp, safe[..., None], axis=-1)[..., 0]
  else:
    nll = -jnp.sum(jax.lax.stop_gradient(t.astype(jnp.float32)) * logp, axis=-1)
  return jnp.sum(jnp.where(m > 0, nll, 0.0) * m) / jnp.maximum(jnp.sum(m), 1.0)


def frame_order_loss(logits: jax.Array, order: jax.Array) -> jax.Array:
  """Temporal-dynamics loss L_TD (paper Eq. 3): -E_D sum_k y_k log h2(f(x_k)).

  Args:
    logits: h2's N-way logits for each frame of the shuffled clip, [B, N, N] (from the frame
      alone, the literal Eq. 3, or from the whole clip, `models.heads.SetOrderHead`).
    order: int [B, N], the original position (0..N-1) of each shuffled frame.

  Returns:
    The float32 scalar mean over clips and frames (the paper's sum over k divided by N; a
    constant factor absorbed in lambda).
  """
  if logits.ndim != 3 or logits.shape[1] != logits.shape[2]:
    raise ValueError(
      f"frame_order_loss: logits must be [B, N, N] (N-way per frame), got {logits.shape}"
    )
  if order.shape != logits.shape[:2]:
    raise ValueError(f"frame_order_loss: order {order.shape} must be [B, N] = {logits.shape[:2]}")
  return cross_entropy(logits, order)


def vipro_loss(
  vs_logits: jax.Array | None,
  pseudo_labels: jax.Array | None,
  td_logits: jax.Array | None,
  order: jax.Array | None,
  *,
  td_weight: float = DEFAULT_TD_WEIGHT,
  use_vs: bool = True,
  use_td: bool = True,
  vs_mask: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Vi-PRoM joint objective (paper Eq. 4): L = L_VS + lambda * L_TD, lambda = 0.33.

  Args:
    vs_logits, pseudo_labels, vs_mask: inputs of `pseudo_label_loss` (None when ``use_vs`` is off).
    td_logits, order: inputs of `frame_order_loss` (None when ``use_td`` is off).
    td_weight: lambda.
    use_vs, use_td: switch either term off (the Table V ablation); at least one must be on.

  Returns:
    ``(loss, {"loss_vs", "loss_td"})``, a disabled term reported as 0.
  """
  if not (use_vs or use_td):
    raise ValueError("vipro_loss: at least one of use_vs / use_td must be on")
  zero = jnp.zeros((), jnp.float32)
  l_vs = pseudo_label_loss(vs_logits, pseudo_labels, vs_mask) if use_vs else zero
  l_td = frame_order_loss(td_logits, order) if use_td else zero
  total = (l_vs if use_vs else zero) + (td_weight * l_td if use_td else zero)
  return total, {"loss_vs": l_vs, "loss_td": l_td}
