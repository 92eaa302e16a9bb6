"""R3M's objectives as its trainer computes them (time-contrastive InfoNCE, video-language
alignment, L1/L2 penalties), with S(a, b) = -||a - b||_2: pure functions of arrays -> float32
scalars.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

EPS = 1e-8  # R3M's `epsilon`
LOG_EPS = math.log(EPS)


def neg_l2_similarity(a: jax.Array, b: jax.Array) -> jax.Array:
  """S(a, b) = -||a - b||_2 over the last axis (R3M's `sim` with l2dist=True).

  Args:
    a, b: [..., D] (broadcastable).

  Returns:
    float32 [...].
  """
  return -jnp.sqrt(
    jnp.sum(jnp.square(a.astype(jnp.float32) - b.astype(jnp.float32)), axis=-1) + 1e-12
  )


def r3m_nce(pos: jax.Array, negs: jax.Array, neg_mask: jax.Array | None = None) -> jax.Array:
  """Per-row R3M InfoNCE: -log(eps + e^pos / (eps + e^pos + sum_m e^negs_m)).

  Computed through logsumexp (eps = 1e-8), so large scores cannot overflow.

  Args:
    pos: positive scores [...].
    negs: negative scores [..., M].
    neg_mask: optional bool [..., M]; False drops a negative.

  Returns:
    The per-row loss [...].
  """
  pos = pos.astype(jnp.float32)
  negs = negs.astype(jnp.float32)
  if neg_mask is not None:
    negs = jnp.where(neg_mask, negs, -jnp.inf)
  log_eps = jnp.full(pos.shape + (1,), LOG_EPS, jnp.float32)
  log_den = jax.nn.logsumexp(jnp.concatenate([log_eps, pos[..., None], negs], -1), axis=-1)
  return -jnp.log(EPS + jnp.exp(pos - log_den))


def _other_rows(b: int) -> jax.Array:
  """int[B - 1, B]: for row i, every other row (i + k) % B, k = 1..B-1."""
  return (jnp.arange(b)[None, :] + jnp.arange(1, b)[:, None]) % b


def time_contrastive_loss(
  e_s0: jax.Array,
  e_s1: jax.Array,
  e_s2: jax.Array,
  neg_idx0: jax.Array | None = None,
  neg_idx2: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
  """R3M's time-contrastive loss over frames s0 < s1 <= s2 of each clip (its trainer's TCN term):

    L1 = nce(S(s2, s1); S(s2, s0), S(s2_i, s2_j) for the other-video rows j)
    L2 = nce(S(s1, s0); S(s2, s0), S(s0_i, s0_j) for the other-video rows j)
    L  = mean_i (L1 + L2) / 2

  i.e. a frame is closer to its temporal neighbour than to a farther frame of its own clip and
  than to the same kind of frame of other videos.

  Args:
    e_s0, e_s1, e_s2: [B, D] embeddings.
    neg_idx0, neg_idx2: int [M, B], the batch rows giving the negatives of s0 and of s2 (R3M: M = 3
      random permutations each); None = every other row.

  Returns:
    (loss, R3M's "aligned" accuracy mean[S(s2,s0) < S(s2,s1) and S(s1,s0) > S(s2,s0)]).
  """
  for name, x in (("e_s1", e_s1), ("e_s2", e_s2)):
    if x.shape != e_s0.shape or x.ndim != 2:
      raise ValueError(
        f"time_contrastive_loss: {name} {x.shape} must match e_s0 {e_s0.shape} [B, D]"
      )
  b = e_s0.shape[0]
  idx0 = _other_rows(b) if neg_idx0 is None else neg_idx0
  idx2 = _other_rows(b) if neg_idx2 is None else neg_idx2
  for name, idx in (("neg_idx0", idx0), ("neg_idx2", idx2)):
    if idx.ndim != 2 or idx.shape[1] != b:
      raise ValueError(f"time_contrastive_loss: {name} must be int [M, B={b}], got {idx.shape}")
  s02 = neg_l2_similarity(e_s2, e_s0)
  s12 = neg_l2_similarity(e_s2, e_s1)
  s01 = neg_l2_similarity(e_s1, e_s0)
  neg0 = jnp.stack([neg_l2_similarity(e_s0, e_s0[i]) for i in idx0], -1)
  neg2 = jnp.stack([neg_l2_similarity(e_s2, e_s2[i]) for i in idx2], -1)
  l1 = r3m_nce(s12, jnp.concatenate([s02[:, None], neg2], -1))
  l2 = r3m_nce(s01, jnp.concatenate([s02[:, None], neg0], -1))
  acc = jnp.mean(((s02 < s12) & (s01 > s02)).astype(jnp.float32))
  return jnp.mean((l1 + l2) / 2.0), acc


def language_alignment_loss(
  score_pos: jax.Array, score_negs: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
  """R3M's video-language alignment InfoNCE over its pairs of progress.

  R3M's trainer uses P = 3 pairs, (e_g vs e_0), (e_s1 vs e_s0), (e_s2 vs e_s1), and averages them.

  Args:
    score_pos: [B] or [B, P], G(e_0, e_t, l) for a later frame t of the clip with its own
      narration.
    score_negs: [B, M] or [B, P, M], scores that must be lower (an earlier frame of the same clip,
      the other videos' frames with this narration; built by `vipro_jax.methods.r3m`).
    mask: optional [B], clips with a narration (R3M multiplies the per-clip loss by it, then
      takes the mean over the whole batch).

  Returns:
    The float32 scalar ``mean_i mask_i * mean_p nce(pos_ip; negs_ip)``.
  """
  pos, negs = score_pos, score_negs
  if pos.ndim == 1:
    pos, negs = pos[:, None], negs[:, None]
  if pos.ndim != 2 or negs.ndim != 3 or negs.shape[:2] != pos.shape:
    raise ValueError(
      f"language_alignment_loss: score_pos must be [B] / [B, P] and score_negs [B, M] / "
      f"[B, P, M]; got {score_pos.shape} and {score_negs.shape}"
    )
  per_clip = jnp.mean(r3m_nce(pos, negs), axis=1)
  if mask is not None:
    per_clip = per_clip * mask.astype(jnp.float32)
  return jnp.mean(per_clip)


def embedding_penalties(embeddings: jax.Array) -> tuple[jax.Array, jax.Array]:
  """R3M's sparsity / magnitude penalties (weighted 1e-5 each by the method).

  Args:
    embeddings: [..., D], flattened over the leading axes.

  Returns:
    ``(mean_i ||e_i||_1, mean_i ||e_i||_2)``, float32 scalars.
  """
  e = embeddings.astype(jnp.float32).reshape(-1, embeddings.shape[-1])
  return (
    jnp.mean(jnp.sum(jnp.abs(e), axis=-1)),
    jnp.mean(jnp.sqrt(jnp.sum(jnp.square(e), axis=-1) + 1e-12)),
  )
