"""Image preprocessing shared by training and evaluation, in ``jax.image`` so it runs inside jitted
embed functions: ImageNet `normalize` and R3M's `resize_center_crop` (256 -> 224).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize(images, mean=IMAGENET_MEAN, std=IMAGENET_STD, value_range: float = 255.0):
  """Scale ``images`` (values in [0, value_range]) to [0, 1] then standardise per channel.

  Args:
    images: [..., 3] array.
    mean, std: per-channel statistics.
    value_range: the pixel scale (255 for uint8).

  Returns:
    float32, same shape.
  """
  x = jnp.asarray(images).astype(jnp.float32) / value_range
  return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


def resize_center_crop(images, resize: int = 256, crop: int = 224):
  """Resize the shorter side to ``resize`` keeping aspect, then centre-crop ``crop`` x ``crop``.

  Args:
    images: [B, H, W, C].
    resize: target short side (bilinear, antialiased).
    crop: output side.

  Returns:
    float32 [B, crop, crop, C].
  """
  x = jnp.asarray(images).astype(jnp.float32)
  b, h, w, c = x.shape
  scale = resize / min(h, w)
  nh, nw = max(crop, round(h * scale)), max(crop, round(w * scale))
  if (nh, nw) != (h, w):
    x = jax.image.resize(x, (b, nh, nw, c), method="bilinear", antialias=True)
  top, left = (nh - crop) // 2, (nw - crop) // 2
  return x[:, top : top + crop, left : left + crop, :]
