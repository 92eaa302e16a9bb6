"""Projection / prediction / classification heads of the pre-training methods: Flax Linen modules on
pooled features f32[B, D] -> f32[B, out] (`SetOrderHead`: clip features f32[B, N, D]).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

BN_MOMENTUM = 0.9  # Flax convention (= PyTorch momentum 0.1)
BN_EPS = 1e-5


class MLPHead(nn.Module):
  """MoCo-v3's ``_build_mlp``: f32[B, D] -> f32[B, out_dim].

  Every Linear without bias; BN + ReLU after each hidden Linear; the last Linear followed by a BN
  without affine parameters when ``last_bn`` (projector) and by nothing otherwise (predictor).
  ResNet-50: projector 2048 -> 4096 -> 256 (last_bn), predictor 256 -> 4096 -> 256. ``train=True``
  uses batch statistics (global under jit over a sharded batch) and needs
  ``mutable=["batch_stats"]``.
  """

  hidden_dim: int
  out_dim: int
  num_layers: int = 2
  last_bn: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, train: bool = False):
    norm = lambda **kw: nn.BatchNorm(
      use_running_average=not train, momentum=BN_MOMENTUM, epsilon=BN_EPS, dtype=jnp.float32, **kw
    )
    x = x.astype(self.dtype)
    for i in range(self.num_layers - 1):
      x = nn.Dense(self.hidden_dim, use_bias=False, dtype=self.dtype, name=f"linear{i}")(x)
      x = nn.relu(norm(name=f"bn{i}")(x)).astype(self.dtype)
    last = self.num_layers - 1
    x = nn.Dense(self.out_dim, use_bias=False, dtype=self.dtype, name=f"linear{last}")(x)
    if self.last_bn:
      x = norm(use_bias=False, use_scale=False, name=f"bn{last}")(x)
    return x.astype(jnp.float32)


class LinearHead(nn.Module):
  """A Dense classifier f32[B, D] -> logits f32[B, num_classes] (Vi-PRoM's h1, the supervised
  classifier); ``zero_init`` starts the kernel at zero."""

  num_classes: int
  zero_init: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, train: bool = False):
    del train
    init = nn.initializers.zeros if self.zero_init else nn.initializers.lecun_normal()
    return nn.Dense(self.num_classes, kernel_init=init, dtype=self.dtype, name="fc")(
      x.astype(self.dtype)
    ).astype(jnp.float32)


class ScoreMLP(nn.Module):
  """R3M's language reward ``G([e_0; e_t; l])``: four hidden Linear + ReLU layers, then Linear to 1.

  ``__call__(e0 f32[B, D], et f32[B, D], lang f32[B, L]) -> f32[B]`` scores.
  """

  hidden: Sequence[int] = (1024, 1024, 1024, 1024)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, e0, et, lang):
    x = jnp.concatenate([e0, et, lang], axis=-1).astype(self.dtype)
    for i, h in enumerate(self.hidden):
      x = nn.relu(nn.Dense(h, dtype=self.dtype, name=f"fc{i}")(x))
    return nn.Dense(1, dtype=self.dtype, name="out")(x)[..., 0].astype(jnp.float32)


class SetOrderHead(nn.Module):
  """Vi-PRoM's frame-order head h2 over a whole shuffled clip: f32[B, N, D] -> logits f32[B, N, N]
  (row k: the original position of frame k).

  Permutation-equivariant: each frame (its feature and its deviation from the clip's mean) is
  compared with every other frame of its clip (a pairwise relation network, mean over the
  others), so shuffling the input only shuffles the output rows.
  """

  num_frames: int
  hidden: int = 256
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, f, train: bool = False):
    del train
    if f.ndim != 3 or f.shape[1] != self.num_frames:
      raise ValueError(
        f"SetOrderHead expects clip features [B, N={self.num_frames}, D], got {f.shape}"
      )
    b, n, _ = f.shape
    f = f.astype(jnp.float32)
    # Order shows in how the frames of a clip differ, a small part of each feature next to what
    # the clip's frames share: the head reads each frame's deviation from its clip's mean, scaled
    # by the clip's spread, beside the (layer-normalised) frame itself.
    dev = f - jnp.mean(f, axis=1, keepdims=True)
    dev = dev / jnp.sqrt(jnp.mean(jnp.square(dev), axis=(1, 2), keepdims=True) + 1e-6)
    x = jnp.concatenate([nn.LayerNorm(dtype=jnp.float32, name="norm")(f), dev], axis=-1)
    h = nn.Dense(self.hidden, dtype=self.dtype, name="embed")(x.astype(self.dtype))
    hk = jnp.broadcast_to(h[:, :, None, :], (b, n, n, self.hidden))
    hj = jnp.broadcast_to(h[:, None, :, :], (b, n, n, self.hidden))
    pair = jnp.concatenate([hk, hj, hk - hj], axis=-1)
    rel = nn.relu(nn.Dense(self.hidden, dtype=self.dtype, name="pair")(pair))
    others = (1.0 - jnp.eye(n, dtype=rel.dtype))[None, :, :, None]
    ctx = jnp.sum(rel * others, axis=2) / max(n - 1, 1)
    z = nn.relu(
      nn.Dense(self.hidden, dtype=self.dtype, name="mix")(
        jnp.concatenate([nn.relu(h), ctx], axis=-1)
      )
    )
    return nn.Dense(self.num_frames, dtype=self.dtype, name="out")(z).astype(jnp.float32)
