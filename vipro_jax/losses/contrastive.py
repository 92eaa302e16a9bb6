"""Contrastive objectives (InfoNCE and the symmetrised MoCo-v3 loss): pure functions of [B, D]
embeddings -> a float32 scalar (mean over the batch's queries).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-12) -> jax.Array:
  """x / max(||x||_2, eps) along `axis` (torch.nn.functional.normalize semantics).

  Args:
    x: any array.
    axis: the normalised axis.
    eps: lower bound of the norm.

  Returns:
    An array of x's shape.
  """
  norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=axis, keepdims=True))
  return x / jnp.maximum(norm, eps)


def _check_pair(name_q: str, q: jax.Array, name_k: str, k: jax.Array) -> None:
  if q.ndim != 2 or k.ndim != 2:
    raise ValueError(
      f"{name_q} and {name_k} must be [B, D] embeddings; got shapes {q.shape} and {k.shape}"
    )
  if q.shape[1] != k.shape[1]:
    raise ValueError(
      f"{name_q} and {name_k} must share the embedding width D; got {q.shape} and {k.shape}"
    )


def info_nce(
  query: jax.Array,
  keys: jax.Array,
  temperature: float = 1.0,
  *,
  labels: jax.Array | None = None,
  normalize: bool = True,
  stop_gradient_keys: bool = True,
) -> jax.Array:
  """InfoNCE (van den Oord et al. 2018; SimCLR / MoCo form) with in-batch negatives.

    L = mean_i  -log( exp(q_i . k_{y_i} / T) / sum_j exp(q_i . k_j / T) )

  Computed in float32 whatever the input dtype.

  Args:
    query: [B, D].
    keys: [M, D].
    temperature: T.
    labels: int[B], index of the positive key of each query (default ``arange(B)``: the positive
      of query i is key i and every other key is a negative).
    normalize: L2-normalise both sides first (cosine similarity).
    stop_gradient_keys: treat the keys as constants (MoCo's momentum keys).

  Returns:
    The float32 scalar loss.
  """
  _check_pair("query", query, "keys", keys)
  q = query.astype(jnp.float32)
  k = keys.astype(jnp.float32)
  if normalize:
    q, k = l2_normalize(q), l2_normalize(k)
  if stop_gradient_keys:
    k = jax.lax.stop_gradient(k)
  if labels is None:
    if q.shape[0] > k.shape[0]:
      raise ValueError(
        f"info_nce: default labels arange(B) need at least B={q.shape[0]} keys, got {k.shape[0]}"
      )
    labels = jnp.arange(q.shape[0])
  logits = q @ k.T / temperature
  logz = jax.nn.logsumexp(logits, axis=-1)
  pos = jnp.take_along_axis(logits, labels[:, None].astype(jnp.int32), axis=-1)[:, 0]
  return jnp.mean(logz - pos)


def moco_v3_contrastive(q: jax.Array, k: jax.Array, temperature: float = 1.0) -> jax.Array:
  """One MoCo-v3 term `ctr(q, k)` (Chen, Xie & He 2021, Alg. 1; docs/pretraining.md, MoCo-v3).

    ctr(q, k) = CE(normalize(q) . normalize(k)^T / T, arange(N)) * 2T,  k a constant.

  The 2T factor is MoCo-v3's (it makes the gradient scale independent of T).

  Args:
    q: queries [B, D].
    k: keys [B, D] (gradient stopped).
    temperature: T.

  Returns:
    The float32 scalar loss.
  """
  return info_nce(q, k, temperature, normalize=True, stop_gradient_keys=True) * (2.0 * temperature)


def moco_v3_loss(
  q1: jax.Array, q2: jax.Array, k1: jax.Array, k2: jax.Array, temperature: float = 1.0
) -> jax.Array:
  """Symmetrised MoCo-v3 loss `ctr(q1, k2) + ctr(q2, k1)` (MoCo-v3 Alg. 1; docs/pretraining.md).

  Args:
    q1, q2: predictor outputs of the base encoder on views 1 and 2, [B, D].
    k1, k2: momentum-encoder projector outputs on views 1 and 2, [B, D] (gradient stopped here).
    temperature: T.

  Under ``jax.jit`` on arrays sharded over a mesh axis the arrays are global, so ``q @ k.T``
  spans every key on every device and ``arange(B)`` is the global label of MoCo-v3's
  ``concat_all_gather``: no collective is written by hand.

  Returns:
    The float32 scalar loss.
  """
  for name, x in (("q2", q2), ("k1", k1), ("k2", k2)):
    if x.shape != q1.shape:
      raise ValueError(f"moco_v3_loss: {name} has shape {x.shape}, expected q1's {q1.shape}")
  return moco_v3_contrastive(q1, k2, temperature) + moco_v3_contrastive(q2, k1, temperature)
