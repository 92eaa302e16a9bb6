"""Winograd F(2x2, 3x3) for stride-1 3x3 convolutions with padding 1 (NHWC input, HWIO kernel):
`winograd_kernel(w)` once per layer, then `winograd_conv3x3(x, u)` equals the direct convolution up
to float rounding with 16 multiply-adds per 2x2 output block and channel pair instead of 36.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# The F(2, 3) transforms (Lavin & Gray, 2016): a 2-output correlation of a 4-sample input d with a
# 3-tap filter g is AT @ ((G @ g) * (BT @ d)); in 2-D, Y = AT [(G g G^T) * (BT d B)] A per tile.
BT = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float64)
G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float64)
AT = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float64)


def winograd_kernel(w) -> np.ndarray:
  """The transformed filter ``u = G w G^T`` per channel pair, computed in float64.

  Args:
    w: a 3x3 kernel ``[3, 3, C, K]`` (HWIO).

  Returns:
    f32[4, 4, C, K]. ValueError for another kernel shape.
  """
  w = np.asarray(w, np.float64)
  if w.ndim != 4 or w.shape[:2] != (3, 3):
    raise ValueError(f"winograd_kernel: needs a [3, 3, C, K] kernel, got shape {w.shape}")
  return np.einsum("ai,ijck,bj->abck", G, w, G).astype(np.float32)


def _combine(rows, m):
  """``m @ rows`` for a small constant matrix as adds and scalings (XLA fuses them); a Python
  float keeps the rows' dtype."""
  out = []
  for coef in m:
    terms = [r if c == 1 else -r if c == -1 else float(c) * r for c, r in zip(coef, rows) if c != 0]
    acc = terms[0]
    for t in terms[1:]:
      acc = acc + t
    out.append(acc)
  return out


def winograd_conv3x3(x, u):
  """A stride-1, padding-1 3x3 convolution through F(2x2, 3x3).

  Args:
    x: f32[B, H, W, C] (any H, W >= 1).
    u: `winograd_kernel` of the HWIO kernel, f32[4, 4, C, K].

  Returns:
    f32[B, H, W, K], equal to ``lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)))`` up
    to float rounding.
  """
  b, h, w, c = x.shape
  k = u.shape[-1]
  if u.shape[:3] != (4, 4, c):
    raise ValueError(f"winograd_conv3x3: filter {u.shape} does not fit input channels {c}")
  th, tw = -(-h // 2), -(-w // 2)
  xp = jnp.pad(x, ((0, 0), (1, 1 + 2 * th - h), (1, 1 + 2 * tw - w), (0, 0)))
  # Input tile (i, j) of every 2x2 output block, as one strided view per tile position.
  d = [[xp[:, i : i + 2 * th : 2, j : j + 2 * tw : 2, :] for j in range(4)] for i in range(4)]
  cols = [_combine([d[i][j] for i in range(4)], BT) for j in range(4)]  # cols[j][a] = (BT d)[a, j]
  v = [_combine([cols[j][a] for j in range(4)], BT) for a in range(4)]  # v[a][b] = (BT d B)[a, b]
  v = jnp.stack([v[a][bb] for a in range(4) for bb in range(4)]).reshape(16, b * th * tw, c)
  # 16 independent [tiles, C] x [C, K] products: one batched matrix product.
  m = jax.lax.dot_general(v, u.reshape(16, c, k), (((2,), (1,)), ((0,), (0,))))
  m = m.reshape(4, 4, b, th, tw, k)
  t = _combine([m[i] for i in range(4)], AT)  # AT M: [2] of [4, b, th, tw, k]
  y = [_combine([r[j] for j in range(4)], AT) for r in t]  # (AT M) A: [2][2] of [b, th, tw, k]
  y = jnp.stack([jnp.stack(r, 3) for r in y], 2)  # [b, th, 2, tw, 2, k]
  return y.reshape(b, 2 * th, 2 * tw, k)[:, :h, :w]
