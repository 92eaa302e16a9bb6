"""MAE reconstruction objective (He et al. 2022, "Masked Autoencoders Are Scalable Vision Learners").

Contract: pure function of arrays; pred and target are patch sequences [B, L, P] (P = p*p*3 pixel
values per patch, in `vipro_jax.models.mae.patchify` order), mask [B, L] with 1 = masked (removed
from the encoder, to be reconstructed), 0 = visible.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def normalize_patches(target: jax.Array, eps: float = 1e-6) -> jax.Array:
  """Per-patch pixel normalisation of MAE's `norm_pix_loss`: (t - mean) / sqrt(var + eps).

  The variance is the unbiased one (ddof = 1), as in MAE's PyTorch reference (`Tensor.var`).

  Args:
    target: [..., P] patch pixels.
    eps: added to the variance.

  Returns:
    float32 [..., P].
  """
  t = target.astype(jnp.float32)
  mean = jnp.mean(t, axis=-1, keepdims=True)
  var = jnp.var(t, axis=-1, keepdims=True, ddof=1)
  return (t - mean) / jnp.sqrt(var + eps)


def mae_loss(
  pred: jax.Array, target: jax.Array, mask: jax.Array, norm_pix: bool = True
) -> jax.Array:
  """MSE on masked patches only (MAE Sec. 3, docs/pretraining.md, MAE):

    L = sum_{b,l} mask_{b,l} * mean_p (pred - t)^2_{b,l,p} / sum_{b,l} mask_{b,l}

  with t = normalize_patches(target) when `norm_pix`, else the raw target.

  Args:
    pred: [B, L, P] predicted patches.
    target: [B, L, P] (`vipro_jax.models.mae.patchify` of the input).
    mask: [B, L], 1 = masked.
    norm_pix: normalise the target per patch.

  Returns:
    The float32 scalar loss.
  """
  if pred.shape != target.shape or pred.ndim != 3:
    raise ValueError(
      f"mae_loss: pred {pred.shape} and target {target.shape} must both be [B, L, P]"
    )
  if mask.shape != pred.shape[:2]:
    raise ValueError(f"mae_loss: mask {mask.shape} must be [B, L] = {pred.shape[:2]}")
  t = normalize_patches(target) if norm_pix else target.astype(jnp.float32)
  per_patch = jnp.mean(jnp.square(pred.astype(jnp.float32) - t), axis=-1)
  m = mask.astype(jnp.float32)
  return jnp.sum(per_patch * m) / jnp.maximum(jnp.sum(m), 1.0)
