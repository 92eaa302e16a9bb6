"""Inference-only ResNet with each eval-mode BatchNorm folded into the convolution before it:
`fold_resnet(model, variables)` -> ``(forward(folded, x) -> f32[B, D], folded)``, equal to
``model.apply(variables, x, train=False)`` up to float rounding (optionally with Winograd 3x3s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from vipro_jax.deploy.winograd import winograd_conv3x3, winograd_kernel
from vipro_jax.models.resnet import BOTTLENECK, STAGE_SIZES, ResNet

BN_EPS = 1e-5


def fold_params(variables) -> dict:
  """``{conv path: (kernel * s, beta - mean * s)}`` with ``s = gamma / sqrt(var + eps)``.

  Args:
    variables: a torchvision-layout `vipro_jax.models.ResNet`'s ``{"params", "batch_stats"}``.

  Returns:
    The folded (kernel HWIO, bias) per convolution, as numpy float32.
  """
  p = traverse_util.flatten_dict(jax.device_get(variables["params"]), sep="/")
  s = traverse_util.flatten_dict(jax.device_get(variables["batch_stats"]), sep="/")
  out = {}
  for k, w in p.items():
    if not k.endswith("/kernel") or k.startswith("fc/"):
      continue
    prefix = k[: -len("/kernel")]
    bn = prefix.rsplit("/", 1)
    bn = "/".join([*bn[:-1], bn[-1].replace("conv", "bn")])
    scale = np.asarray(p[f"{bn}/scale"], np.float64) / np.sqrt(
      np.asarray(s[f"{bn}/var"], np.float64) + BN_EPS
    )
    kernel = (np.asarray(w, np.float64) * scale).astype(np.float32)
    bias = (np.asarray(p[f"{bn}/bias"]) - np.asarray(s[f"{bn}/mean"]) * scale).astype(np.float32)
    out[prefix] = (kernel, bias)
  return out


def _conv(x, wb, stride: int, pad: int, pointwise_matmul: bool):
  w, b = wb
  if w.shape[0] == 1 and w.shape[1] == 1 and pointwise_matmul:
    if stride != 1:
      x = x[:, ::stride, ::stride, :]
    n, h, wd, c = x.shape
    y = jnp.dot(x.reshape(n * h * wd, c), w[0, 0]).reshape(n, h, wd, -1)
  else:
    y = jax.lax.conv_general_dilated(
      x, w, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
  return y + b


def _max_pool_3x3_s2(x):
  """torchvision's stem max pool (3x3, stride 2, padding 1) as the maximum of 9 strided views:
  the same numbers as ``lax.reduce_window``, as one fused loop (that ran faster on a CPU)."""
  _, h, w, _ = x.shape
  ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
  xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
  out = None
  for i in range(3):
    for j in range(3):
      v = xp[:, i : i + 2 * ho - 1 : 2, j : j + 2 * wo - 1 : 2, :]
      out = v if out is None else jnp.maximum(out, v)
  return out


def _blocks(depth):
  """``(path prefix, stride)`` of each residual block of a ResNet, in order (torchvision v1.5:
  the first block of stages 2-4 strides)."""
  for stage, n in enumerate(STAGE_SIZES[depth]):
    for b in range(n):
      yield f"layer{stage + 1}_{b}", 2 if stage > 0 and b == 0 else 1


def _stride1_3x3(depth) -> list[str]:
  """The paths of a ResNet's stride-1 3x3 convolutions (those Winograd F(2x2, 3x3) covers)."""
  # The strided 3x3 is a bottleneck's conv2 and a basic block's conv1.
  convs = ["conv2"] if BOTTLENECK[depth] else ["conv1", "conv2"]
  return [
    f"{pre}/{c}" for pre, stride in _blocks(depth) for c in convs if stride == 1 or c != convs[0]
  ]


def can_fold(model) -> bool:
  """Whether `fold_resnet` takes ``model``: a float32 `vipro_jax.models.ResNet` without a
  classifier (the folded forward computes in float32, so a bfloat16 model keeps its own)."""
  return (
    isinstance(model, ResNet)
    and model.num_classes is None
    and jnp.dtype(model.dtype) == jnp.float32
  )


def fold_resnet(model, variables, pointwise_as_matmul: bool | None = None, winograd: bool = False):
  """A folded-BatchNorm forward of a `vipro_jax.models.ResNet` (no classifier head).

  Args:
    model: the ResNet (``depth``).
    variables: its variables.
    pointwise_as_matmul: 1x1 convolutions as 2-D matrix products; None: the model's option as
      resolved on the current backend.
    winograd: compute the stride-1 3x3 convolutions with Winograd F(2x2, 3x3)
      (`vipro_jax.deploy.winograd`; their folded kernels are then stored transformed,
      ``[4, 4, C, K]``).

  Returns:
    ``(forward, folded)``: ``forward(folded, x f32[B, H, W, 3]) -> f32[B, num_features]``.
    ValueError for a model with a classifier (``num_classes``) or a non-ResNet.
  """
  if not can_fold(model):
    raise ValueError(f"fold_resnet: needs a feature ResNet, got {type(model).__name__}")
  depth = model.depth
  mm = pointwise_as_matmul
  if mm is None:
    mm = model.performance_options()["pointwise_as_matmul"]
  folded = fold_params(variables)
  wino = set(_stride1_3x3(depth)) if winograd else set()
  for path in wino:
    kernel, bias = folded[path]
    folded[path] = (winograd_kernel(kernel), bias)

  def conv3x3(f, path, x, stride):
    if path in wino:
      u, bias = f[path]
      return winograd_conv3x3(x, u) + bias
    return _conv(x, f[path], stride, 1, mm)

  def forward(f, x):
    x = jax.nn.relu(_conv(x.astype(jnp.float32), f["conv1"], 2, 3, mm))
    x = _max_pool_3x3_s2(x)
    for pre, stride in _blocks(depth):
      idt = x
      if f"{pre}/downsample_conv" in f:
        idt = _conv(x, f[f"{pre}/downsample_conv"], stride, 0, mm)
      if BOTTLENECK[depth]:
        y = jax.nn.relu(_conv(x, f[f"{pre}/conv1"], 1, 0, mm))
        y = jax.nn.relu(conv3x3(f, f"{pre}/conv2", y, stride))
        y = _conv(y, f[f"{pre}/conv3"], 1, 0, mm)
      else:
        y = jax.nn.relu(conv3x3(f, f"{pre}/conv1", x, stride))
        y = conv3x3(f, f"{pre}/conv2", y, 1)
      x = jax.nn.relu(y + idt)
    return jnp.mean(x, axis=(1, 2))

  return forward, folded
