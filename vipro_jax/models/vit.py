"""Vision Transformer in Flax Linen with timm's ``VisionTransformer`` layout and numerics (MAE and
MVP checkpoints): float NHWC ``[B, H, W, 3]`` -> f32 ``[B, D]`` (or the token sequence).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

VIT_VARIANTS = {
  # name: (embed_dim, depth, num_heads)
  "vit_tiny_patch16": (192, 12, 3),
  "vit_small_patch16": (384, 12, 6),
  "vit_base_patch16": (768, 12, 12),
  "vit_large_patch16": (1024, 24, 16),
  "vit_huge_patch14": (1280, 32, 16),
}

LN_EPS = 1e-6


def sincos_pos_embed_2d(embed_dim: int, grid_size: int, cls_token: bool = True) -> np.ndarray:
  """MAE's fixed 2-D sin-cos positional table ``[1 + grid^2, D]`` (class row zero).

  Half of the channels encode the column (w) and half the row (h) coordinate, each as
  ``[sin(pos * omega), cos(pos * omega)]`` with ``omega_k = 1 / 10000^(k / (D/4))``
  (MAE ``util/pos_embed.py``; MoCo-v3 uses the same construction).

  Args:
    embed_dim: D, a multiple of 4.
    grid_size: patches per side.
    cls_token: prepend a zero row for the class token.

  Returns:
    f32 ``[grid^2 (+ 1), D]``.
  """
  if embed_dim % 4:
    raise ValueError(f"sin-cos positional embedding needs embed_dim % 4 == 0, got {embed_dim}")
  gh, gw = np.meshgrid(
    np.arange(grid_size, dtype=np.float64), np.arange(grid_size, dtype=np.float64), indexing="ij"
  )
  omega = 1.0 / 10000 ** (np.arange(embed_dim // 4, dtype=np.float64) / (embed_dim / 4.0))

  def enc(pos):
    out = pos.reshape(-1)[:, None] * omega[None, :]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)

  # MAE uses grid[0] = w coordinate for the first half, grid[1] = h for the second.
  table = np.concatenate([enc(gw), enc(gh)], axis=1)
  if cls_token:
    table = np.concatenate([np.zeros((1, embed_dim)), table], axis=0)
  return table.astype(np.float32)


def resample_pos_embed(pos_embed, new_grid: int, num_prefix_tokens: int = 1):
  """Bicubic resampling of a ``[1, P + g^2, D]`` table to ``[1, P + new_grid^2, D]``: timm's
  ``resample_abs_pos_embed`` defaults (``F.interpolate(mode="bicubic", antialias=True)``); the
  prefix (class) rows are kept.

  Args:
    pos_embed: ``[1, P + g^2, D]`` table with a square grid of ``g^2`` patch rows.
    new_grid: patches per side of the result.
    num_prefix_tokens: P, rows copied unchanged (the class token).

  Returns:
    ``[1, P + new_grid^2, D]`` (the input itself when the grid already matches).
  """
  pos_embed = jnp.asarray(pos_embed)
  prefix, grid = pos_embed[:, :num_prefix_tokens], pos_embed[:, num_prefix_tokens:]
  old = int(round(grid.shape[1] ** 0.5))
  if old * old != grid.shape[1]:
    raise ValueError(f"positional table of {grid.shape[1]} patch rows is not a square grid")
  if old == new_grid:
    return pos_embed
  d = grid.shape[-1]
  grid = grid.reshape(1, old, old, d)
  grid = jax.image.resize(grid, (1, new_grid, new_grid, d), method="bicubic", antialias=True)
  return jnp.concatenate([prefix, grid.reshape(1, new_grid * new_grid, d)], axis=1)


_dense = functools.partial(
  nn.Dense, kernel_init=nn.initializers.xavier_uniform(), bias_init=nn.initializers.zeros
)
_layer_norm = functools.partial(nn.LayerNorm, epsilon=LN_EPS, use_fast_variance=False)


class Attention(nn.Module):
  """Multi-head self-attention with a fused ``qkv`` projection (timm ``Attention``)."""

  num_heads: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, n, d = x.shape
    head_dim = d // self.num_heads
    qkv = _dense(3 * d, dtype=self.dtype, name="qkv")(x)
    qkv = qkv.reshape(b, n, 3, self.num_heads, head_dim)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, N, H, hd]
    logits = jnp.einsum("bqhd,bkhd->bhqk", q * (head_dim**-0.5), k).astype(jnp.float32)
    weights = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
    out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, n, d)
    return _dense(d, dtype=self.dtype, name="proj")(out)


class Mlp(nn.Module):
  hidden: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    d = x.shape[-1]
    x = _dense(self.hidden, dtype=self.dtype, name="fc1")(x)
    x = nn.gelu(x, approximate=False)
    return _dense(d, dtype=self.dtype, name="fc2")(x)


class Block(nn.Module):
  """Pre-norm transformer block: ``x + attn(norm1(x))`` then ``x + mlp(norm2(x))``."""

  num_heads: int
  mlp_ratio: float = 4.0
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    d = x.shape[-1]
    y = _layer_norm(dtype=jnp.float32, name="norm1")(x).astype(self.dtype)
    x = x + Attention(self.num_heads, dtype=self.dtype, name="attn")(y)
    y = _layer_norm(dtype=jnp.float32, name="norm2")(x).astype(self.dtype)
    return x + Mlp(int(d * self.mlp_ratio), dtype=self.dtype, name="mlp")(y)


class VisionTransformer(nn.Module):
  """timm-layout ViT (``class_token=True``, ``no_embed_class=False``, ``qkv_bias=True``).

  Patch embedding ``Conv(patch, stride patch)``; ``pos_embed[:, 1:]`` is added to the patch tokens
  and ``cls_token + pos_embed[:, :1]`` prepended; ``depth`` pre-norm blocks (LayerNorm eps 1e-6,
  exact-erf GELU MLP ``D -> 4D -> D``); final LayerNorm ``norm``. Parameter names mirror timm's
  state-dict keys so that `vipro_jax.convert.vit` is a renaming plus transposes.

  ``model.apply(variables, x, train=False, keep_indices=None, return_tokens=False)``:

  * ``x``: float NHWC ``[B, img_size, img_size, 3]``, already normalised (ImageNet mean/std for
    MAE/MVP).
  * ``keep_indices``: int32 ``[B, L_keep]`` indices into the ``N`` patches (raster order), MAE's
    random masking: the visible patches are gathered after the positional embedding is added and
    before the class token is prepended. ``None`` keeps every patch.
  * ``return_tokens=True`` returns the normed sequence ``f32[B, 1 + L, D]`` (class token first).
    Otherwise the pooled ``f32[B, D]`` per ``global_pool``: ``"token"`` (default) ``norm(x)[:, 0]``,
    the frozen-encoder feature of MVP and MAE's linear probe; ``"avg"`` ``norm(x)[:, 1:].mean(1)``.
    ``num_classes`` adds a ``head`` Dense on the pooled feature.
  * ``train`` is accepted for uniformity with the ResNets; there is no dropout or drop-path.

  ``pos_embed_init`` is ``"sincos"`` (MAE's fixed table) or ``"learned"`` (truncated normal, std
  0.02); ``freeze_pos_embed=True`` stops its gradient (it stays a parameter so checkpoints
  round-trip). Another resolution's table is loaded with `resample_pos_embed`. ``dtype`` is the
  compute dtype; parameters, LayerNorm statistics, the softmax and the returned features are f32.
  """

  img_size: int = 224
  patch_size: int = 16
  embed_dim: int = 768
  depth: int = 12
  num_heads: int = 12
  mlp_ratio: float = 4.0
  global_pool: str = "token"
  num_classes: int | None = None
  pos_embed_init: str = "sincos"
  freeze_pos_embed: bool = False
  dtype: Any = jnp.float32

  def __post_init__(self):
    if self.global_pool not in ("token", "avg"):
      raise ValueError(
        f"VisionTransformer.global_pool must be 'token' or 'avg', got {self.global_pool!r}"
      )
    if self.pos_embed_init not in ("sincos", "learned"):
      raise ValueError(
        f"VisionTransformer.pos_embed_init must be 'sincos' or 'learned', got {self.pos_embed_init!r}"
      )
    if self.img_size % self.patch_size:
      raise ValueError(
        f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}"
      )
    if self.embed_dim % self.num_heads:
      raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
    super().__post_init__()

  @property
  def grid_size(self) -> int:
    """Returns: patches per image side (img_size // patch_size)."""
    return self.img_size // self.patch_size

  @property
  def num_patches(self) -> int:
    """Returns: the number of patch tokens, grid_size ** 2."""
    return self.grid_size**2

  @property
  def num_features(self) -> int:
    """Returns: D, the feature width (embed_dim)."""
    return self.embed_dim

  def _pos_init(self, key, shape, dtype=jnp.float32):
    if self.pos_embed_init == "sincos":
      return jnp.asarray(sincos_pos_embed_2d(self.embed_dim, self.grid_size)[None], dtype)
    return nn.initializers.truncated_normal(0.02)(key, shape, dtype)

  @nn.compact
  def __call__(self, x, train: bool = False, keep_indices=None, return_tokens: bool = False):
    del train  # no stochastic layers
    expected = (self.img_size, self.img_size, 3)
    if x.ndim != 4 or tuple(x.shape[1:]) != expected:
      raise ValueError(
        f"VisionTransformer expects NHWC images of shape [B, {self.img_size}, {self.img_size}, 3], got {x.shape}"
      )
    b = x.shape[0]
    p, d = self.patch_size, self.embed_dim
    patch_init = nn.initializers.variance_scaling(
      1.0, "fan_avg", "uniform", in_axis=(0, 1, 2), out_axis=-1
    )
    x = nn.Conv(
      d,
      (p, p),
      strides=(p, p),
      padding="VALID",
      kernel_init=patch_init,
      dtype=self.dtype,
      name="patch_embed",
    )(x.astype(self.dtype))
    x = x.reshape(b, -1, d)
    cls_token = self.param("cls_token", nn.initializers.normal(0.02), (1, 1, d))
    pos_embed = self.param("pos_embed", self._pos_init, (1, 1 + self.num_patches, d))
    if self.freeze_pos_embed:
      pos_embed = jax.lax.stop_gradient(pos_embed)
    x = x + pos_embed[:, 1:].astype(self.dtype)
    if keep_indices is not None:
      keep_indices = jnp.asarray(keep_indices)
      if keep_indices.ndim != 2 or keep_indices.shape[0] != b:
        raise ValueError(f"keep_indices must be int[B={b}, L_keep], got shape {keep_indices.shape}")
      x = jnp.take_along_axis(x, keep_indices[:, :, None].astype(jnp.int32), axis=1)
    cls = (cls_token + pos_embed[:, :1]).astype(self.dtype)
    x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, d)), x], axis=1)
    for i in range(self.depth):
      x = Block(self.num_heads, self.mlp_ratio, dtype=self.dtype, name=f"blocks_{i}")(x)
    x = _layer_norm(dtype=jnp.float32, name="norm")(x)
    if return_tokens:
      return x
    x = x[:, 0] if self.global_pool == "token" else jnp.mean(x[:, 1:], axis=1)
    if self.num_classes is not None:
      x = nn.Dense(
        self.num_classes, dtype=jnp.float32, kernel_init=nn.initializers.zeros, name="head"
      )(x)
    return x


def vit(arch: str, **kwargs) -> VisionTransformer:
  """``vit("vit_base_patch16", img_size=224, global_pool="token")`` -> VisionTransformer.

  Args:
    arch: a key of `VIT_VARIANTS` (sets width, depth, heads and the default patch size).
    **kwargs: further `VisionTransformer` fields; ``depth`` and ``patch_size`` override the arch's.

  Returns:
    The (uninitialised) `VisionTransformer`.
  """
  if arch not in VIT_VARIANTS:
    raise ValueError(f"unknown ViT arch {arch!r}; valid: {sorted(VIT_VARIANTS)}")
  embed_dim, depth, num_heads = VIT_VARIANTS[arch]
  patch = int(arch.rsplit("patch", 1)[1])
  kwargs.setdefault("patch_size", patch)
  kwargs.setdefault("depth", depth)
  return VisionTransformer(embed_dim=embed_dim, num_heads=num_heads, **kwargs)


VIT_ARCHS = tuple(VIT_VARIANTS)
