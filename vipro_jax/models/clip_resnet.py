"""CLIP's modified ResNet image tower in Flax Linen (OpenAI ``ModifiedResNet`` layout): float NHWC
``[B, S, S, 3]`` normalised with CLIP's mean/std -> the image embedding ``f32[B, output_dim]``.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

CLIP_RESNETS = {
  # name: (layers, width, output_dim, heads, image_size)  (OpenAI's released towers)
  "clip_rn50": ((3, 4, 6, 3), 64, 1024, 32, 224),
  "clip_rn101": ((3, 4, 23, 3), 64, 512, 32, 224),
  "clip_rn50x4": ((4, 6, 10, 6), 80, 640, 40, 288),
}

_PAD1 = ((1, 1), (1, 1))


def _avg_pool(x, s: int):
  return x if s == 1 else nn.avg_pool(x, (s, s), strides=(s, s))


class CLIPBottleneck(nn.Module):
  planes: int
  stride: int
  conv: Any
  norm: Any

  @nn.compact
  def __call__(self, x):
    out = nn.relu(self.norm(name="bn1")(self.conv(self.planes, (1, 1), name="conv1")(x)))
    out = nn.relu(
      self.norm(name="bn2")(self.conv(self.planes, (3, 3), padding=_PAD1, name="conv2")(out))
    )
    out = _avg_pool(out, self.stride)
    out = self.norm(name="bn3")(self.conv(self.planes * 4, (1, 1), name="conv3")(out))
    identity = x
    if self.stride > 1 or x.shape[-1] != self.planes * 4:
      identity = _avg_pool(x, self.stride)
      identity = self.conv(self.planes * 4, (1, 1), name="downsample_0")(identity)
      identity = self.norm(name="downsample_1")(identity)
    return nn.relu(out + identity)


class AttentionPool2d(nn.Module):
  """Mean-token attention pooling of a ``[B, H, W, C]`` grid (OpenAI ``AttentionPool2d``)."""

  spacial_dim: int
  num_heads: int
  output_dim: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, h, w, c = x.shape
    if (h, w) != (self.spacial_dim, self.spacial_dim):
      raise ValueError(
        f"AttentionPool2d built for a {self.spacial_dim}x{self.spacial_dim} grid, got {h}x{w}"
      )
    x = x.reshape(b, h * w, c)
    x = jnp.concatenate([jnp.mean(x, axis=1, keepdims=True), x], axis=1)  # [B, 1+HW, C]
    pos = self.param("positional_embedding", nn.initializers.normal(c**-0.5), (h * w + 1, c))
    x = x + pos[None].astype(x.dtype)
    dense = functools.partial(nn.Dense, dtype=self.dtype)
    hd = c // self.num_heads
    q = dense(c, name="q_proj")(x[:, :1]).reshape(b, 1, self.num_heads, hd) * hd**-0.5
    k = dense(c, name="k_proj")(x).reshape(b, -1, self.num_heads, hd)
    v = dense(c, name="v_proj")(x).reshape(b, -1, self.num_heads, hd)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32)
    attn = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
    out = jnp.einsum("bhqk,bkhd->bqhd", attn, v).reshape(b, c)
    return dense(self.output_dim, name="c_proj")(out)


class CLIPModifiedResNet(nn.Module):
  """CLIP's ModifiedResNet (RN50: ``layers=(3, 4, 6, 3), width=64, output_dim=1024, heads=32``).

  Differences from a torchvision ResNet: a stem of three 3x3 convs (stride 2 to ``width/2``, then
  ``width/2``, ``width``; each BN + ReLU) and a 2x2 average pool; anti-aliased strided blocks
  (3x3 conv at stride 1, then ``s x s`` average pool before ``conv3``; shortcut ``AvgPool(s) ->
  1x1 conv -> BN``); attention pooling (`AttentionPool2d`). BN eps 1e-5. Module names mirror the
  state-dict keys (``layer1_0/downsample_0`` <-> ``layer1.0.downsample.0``) for
  `vipro_jax.convert.clip`.

  ``model.apply(variables, x, train=False)``: ``x`` float NHWC ``[B, image_size, image_size, 3]``
  (``CLIP_MEAN``, ``CLIP_STD``) -> ``f32[B, output_dim]``; ``pool="avg"`` returns the mean-pooled
  ``[B, 32 * width]`` grid instead.
  """

  layers: Sequence[int] = (3, 4, 6, 3)
  width: int = 64
  output_dim: int = 1024
  heads: int = 32
  image_size: int = 224
  pool: str = "attn"
  dtype: Any = jnp.float32

  def __post_init__(self):
    if self.pool not in ("attn", "avg"):
      raise ValueError(f"CLIPModifiedResNet.pool must be 'attn' or 'avg', got {self.pool!r}")
    if self.image_size % 32:
      raise ValueError(
        f"CLIPModifiedResNet.image_size must be a multiple of 32, got {self.image_size}"
      )
    super().__post_init__()

  @property
  def num_features(self) -> int:
    """Returns: D of the features f32[B, D] (output_dim with attention pooling, else 32 x width)."""
    return self.output_dim if self.pool == "attn" else self.width * 32

  @nn.compact
  def __call__(self, x, train: bool = False):
    s = self.image_size
    if x.ndim != 4 or tuple(x.shape[1:]) != (s, s, 3):
      raise ValueError(f"CLIPModifiedResNet expects NHWC images [B, {s}, {s}, 3], got {x.shape}")
    conv = functools.partial(
      nn.Conv,
      use_bias=False,
      padding="VALID",
      dtype=self.dtype,
      kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
    )
    norm = functools.partial(
      nn.BatchNorm, use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=self.dtype
    )
    w = self.width
    x = x.astype(self.dtype)
    x = nn.relu(
      norm(name="bn1")(conv(w // 2, (3, 3), strides=(2, 2), padding=_PAD1, name="conv1")(x))
    )
    x = nn.relu(norm(name="bn2")(conv(w // 2, (3, 3), padding=_PAD1, name="conv2")(x)))
    x = nn.relu(norm(name="bn3")(conv(w, (3, 3), padding=_PAD1, name="conv3")(x)))
    x = _avg_pool(x, 2)
    for stage, blocks in enumerate(self.layers):
      for b in range(blocks):
        stride = 2 if stage > 0 and b == 0 else 1
        x = CLIPBottleneck(w * 2**stage, stride, conv, norm, name=f"layer{stage + 1}_{b}")(x)
    if self.pool == "avg":
      return jnp.mean(x.astype(jnp.float32), axis=(1, 2))
    out = AttentionPool2d(s // 32, self.heads, self.output_dim, dtype=self.dtype, name="attnpool")(
      x
    )
    return out.astype(jnp.float32)


def clip_resnet(arch: str = "clip_rn50", **kwargs) -> CLIPModifiedResNet:
  """A registered CLIP ResNet by name.

  Args:
    arch: a key of ``CLIP_RESNETS``.
    **kwargs: further `CLIPModifiedResNet` fields.

  Returns:
    The (uninitialised) `CLIPModifiedResNet`.
  """
  if arch not in CLIP_RESNETS:
    raise ValueError(f"unknown CLIP ResNet arch {arch!r}; valid: {sorted(CLIP_RESNETS)}")
  layers, width, output_dim, heads, image_size = CLIP_RESNETS[arch]
  kwargs.setdefault("image_size", image_size)
  return CLIPModifiedResNet(
    layers=layers, width=width, output_dim=output_dim, heads=heads, **kwargs
  )
