"""MAE (He et al. 2022): per-sample random masking, patchify / unpatchify, the lightweight decoder
and `MAE(encoder, decoder)`: images + masking indices -> per-patch pixel predictions [B, L, p*p*3].
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from vipro_jax.models.vit import LN_EPS, Block, VisionTransformer, sincos_pos_embed_2d


def patchify(images: jax.Array, p: int) -> jax.Array:
  """MAE's ``patchify`` (``nhwpqc``), channels-last.

  Args:
    images: [B, H, W, C], H and W multiples of p.
    p: patch size.

  Returns:
    [B, L, p*p*C] in raster order (row-major patches, each row-major over (py, px, c)).
  """
  b, h, w, c = images.shape
  if h % p or w % p:
    raise ValueError(f"patchify: image {h}x{w} is not a multiple of the patch size {p}")
  x = images.reshape(b, h // p, p, w // p, p, c)
  x = jnp.transpose(x, (0, 1, 3, 2, 4, 5))
  return x.reshape(b, (h // p) * (w // p), p * p * c)


def unpatchify(patches: jax.Array, p: int, channels: int = 3) -> jax.Array:
  """Inverse of `patchify`.

  Args:
    patches: [B, L, p*p*C], L a square number.
    p: patch size.
    channels: C.

  Returns:
    [B, H, W, C].
  """
  b, l, _ = patches.shape
  g = int(round(l**0.5))
  if g * g != l:
    raise ValueError(f"unpatchify: {l} patches do not form a square grid")
  x = patches.reshape(b, g, g, p, p, channels)
  x = jnp.transpose(x, (0, 1, 3, 2, 4, 5))
  return x.reshape(b, g * p, g * p, channels)


def num_kept(num_patches: int, mask_ratio: float) -> int:
  """The visible patches per image.

  Args:
    num_patches: L.
    mask_ratio: fraction masked.

  Returns:
    L_keep = int(L * (1 - mask_ratio)).
  """
  return int(num_patches * (1 - mask_ratio))


def random_masking(key: jax.Array, batch: int, num_patches: int, mask_ratio: float = 0.75):
  """MAE `random_masking`: shuffle by argsort of uniform noise, keep the first L_keep.

  Args:
    key: PRNG key.
    batch: B.
    num_patches: L.
    mask_ratio: fraction masked, in [0, 1).

  Returns:
    ``(keep_indices int32[B, L_keep], mask f32[B, L] (1 = masked), ids_restore int32[B, L])``.
  """
  if not 0.0 <= mask_ratio < 1.0:
    raise ValueError(f"mask_ratio must be in [0, 1), got {mask_ratio}")
  keep = num_kept(num_patches, mask_ratio)
  if keep < 1:
    raise ValueError(f"mask_ratio {mask_ratio} keeps no patch out of {num_patches}")
  noise = jax.random.uniform(key, (batch, num_patches))
  ids_shuffle = jnp.argsort(noise, axis=1)
  ids_restore = jnp.argsort(ids_shuffle, axis=1)
  keep_indices = ids_shuffle[:, :keep]
  mask = jnp.ones((batch, num_patches), jnp.float32).at[:, :keep].set(0.0)
  mask = jnp.take_along_axis(mask, ids_restore, axis=1)
  return keep_indices.astype(jnp.int32), mask, ids_restore.astype(jnp.int32)


class MAEDecoder(nn.Module):
  """MAE's decoder: encoder tokens [B, 1 + L_keep, D_enc] (class token first) + ids_restore ->
  per-patch pixel predictions [B, L, p*p*3].

  Linear embed to ``embed_dim``, learned mask token, unshuffle, fixed 2-D sin-cos positions,
  ``depth`` pre-norm ViT blocks, LayerNorm, linear prediction; the class token is dropped.
  """

  num_patches: int
  patch_size: int
  embed_dim: int = 512
  depth: int = 8
  num_heads: int = 16
  mlp_ratio: float = 4.0
  in_chans: int = 3
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, tokens: jax.Array, ids_restore: jax.Array) -> jax.Array:
    b = tokens.shape[0]
    d = self.embed_dim
    x = nn.Dense(
      d, dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform(), name="decoder_embed"
    )(tokens.astype(self.dtype))
    mask_token = self.param("mask_token", nn.initializers.normal(0.02), (1, 1, d))
    n_mask = self.num_patches + 1 - x.shape[1]
    seq = jnp.concatenate(
      [x[:, 1:], jnp.broadcast_to(mask_token.astype(self.dtype), (b, n_mask, d))], axis=1
    )
    seq = jnp.take_along_axis(seq, ids_restore[:, :, None], axis=1)  # unshuffle
    x = jnp.concatenate([x[:, :1], seq], axis=1)
    grid = int(round(self.num_patches**0.5))
    pos = jnp.asarray(sincos_pos_embed_2d(d, grid)[None], jnp.float32)  # fixed (MAE)
    x = x + pos.astype(self.dtype)
    for i in range(self.depth):
      x = Block(self.num_heads, self.mlp_ratio, dtype=self.dtype, name=f"decoder_blocks_{i}")(x)
    x = nn.LayerNorm(epsilon=LN_EPS, dtype=jnp.float32, name="decoder_norm")(x)
    x = nn.Dense(
      self.patch_size**2 * self.in_chans,
      dtype=self.dtype,
      kernel_init=nn.initializers.xavier_uniform(),
      name="decoder_pred",
    )(x)
    return x[:, 1:].astype(jnp.float32)


class MAE(nn.Module):
  """``apply(variables, images, keep_indices, ids_restore)`` -> predictions [B, L, p*p*3]; the
  `VisionTransformer` encoder sees only the visible patches."""

  encoder: VisionTransformer
  decoder: MAEDecoder

  def __call__(self, images, keep_indices, ids_restore, train: bool = True):
    tokens = self.encoder(images, train=train, keep_indices=keep_indices, return_tokens=True)
    return self.decoder(tokens, ids_restore)
