"""ResNet-18/34/50/101 in Flax Linen with torchvision's v1.5 layout and numerics:
ImageNet-normalised float NHWC ``[B, H, W, 3]`` -> pooled ``f32[B, num_features]`` (or logits).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

STAGE_SIZES = {
  # ResNet-10 (one basic block per stage) is not a paper model: the tiny test and quick-start
  # configs use it because compiling is most of their time on a CPU and it halves the graph.
  10: (1, 1, 1, 1),
  18: (2, 2, 2, 2),
  34: (3, 4, 6, 3),
  50: (3, 4, 6, 3),
  101: (3, 4, 23, 3),
}
BOTTLENECK = {10: False, 18: False, 34: False, 50: True, 101: True}


class PointwiseConv(nn.Module):
  """A 1x1 convolution computed as a matrix product (stride by subsampling first).

  Same parameter (``kernel [1, 1, in, out]``) and the same numbers as ``nn.Conv`` with a 1x1
  kernel, but XLA on CPU runs the product through its fast matmul path: measured 2-3x faster
  than its convolution emitter for the forward and backward of ResNet-50's 1x1 layers
  (docs/measurements.md). On GPUs both lower to the same GEMMs.
  """

  features: int
  strides: tuple[int, int] = (1, 1)
  dtype: Any = jnp.float32
  kernel_init: Callable = nn.initializers.variance_scaling(2.0, "fan_out", "normal")

  @nn.compact
  def __call__(self, x):
    kernel = self.param("kernel", self.kernel_init, (1, 1, x.shape[-1], self.features), jnp.float32)
    sh, sw = self.strides
    if (sh, sw) != (1, 1):
      x = x[:, ::sh, ::sw, :]
    b, h, w, c = x.shape
    # A 2-D product (one contracting dimension): the kernel gradient is then a plain
    # dot with lhs_contracting_dims={0}; with "bhwc,co->bhwo" XLA CPU canonicalises the
    # three contracting dimensions of that gradient by materialising a transposed copy
    # of the activation gradient, which cost ~1/3 of the ResNet-50 train step.
    y = jnp.dot(x.astype(self.dtype).reshape(b * h * w, c), kernel[0, 0].astype(self.dtype))
    return y.reshape(b, h, w, self.features)


class PatchConv(nn.Module):
  """A k x k convolution computed as im2col + one 2-D matrix product (used for the 7x7 stem).

  Same parameter (``kernel [k, k, in, out]``, HWIO) and the same numbers as ``nn.Conv`` with
  symmetric padding ``k // 2``. With 3 input channels the convolution emitters of XLA CPU
  (YNNPACK/Eigen) run the stem, and above all its kernel gradient, far below matmul speed;
  the patch matrix ``[B*H'*W', k*k*in]`` (147 columns for the stem) is a well-shaped product
  instead (docs/measurements.md).
  """

  features: int
  kernel_size: int
  strides: int = 1
  dtype: Any = jnp.float32
  kernel_init: Callable = nn.initializers.variance_scaling(2.0, "fan_out", "normal")

  @nn.compact
  def __call__(self, x):
    k, s = self.kernel_size, self.strides
    kernel = self.param("kernel", self.kernel_init, (k, k, x.shape[-1], self.features), jnp.float32)
    b, h, w, c = x.shape
    p = k // 2
    x = jnp.pad(x.astype(self.dtype), ((0, 0), (p, p), (p, p), (0, 0)))
    ho, wo = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
    # columns in (i, j, c) order, which is kernel.reshape(k * k * c, out)'s row order
    cols = jnp.concatenate(
      [
        x[:, i : i + (ho - 1) * s + 1 : s, j : j + (wo - 1) * s + 1 : s, :]
        for i in range(k)
        for j in range(k)
      ],
      axis=-1,
    )
    y = jnp.dot(
      cols.reshape(b * ho * wo, k * k * c),
      kernel.reshape(k * k * c, self.features).astype(self.dtype),
    )
    return y.reshape(b, ho, wo, self.features)


def _moments(x):
  """Per-channel mean and biased variance over all but the last axis, E[x^2] - E[x]^2 clipped
  at 0 (flax.linen.BatchNorm's ``use_fast_variance``), reduced in float32."""
  axes = tuple(range(x.ndim - 1))
  xf = x.astype(jnp.float32)
  mean = jnp.mean(xf, axes)
  var = jnp.maximum(0.0, jnp.mean(jnp.square(xf), axes) - jnp.square(mean))
  return mean, var


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _batch_norm_train(x, scale, bias, epsilon):
  """Train-mode BN ``y = (x - mean) * (scale * rsqrt(var + eps)) + bias`` -> (y, mean, var)."""
  return _batch_norm_train_fwd(x, scale, bias, epsilon)[0]


def _batch_norm_train_fwd(x, scale, bias, epsilon):
  mean, var = _moments(x)
  inv = lax.rsqrt(var + epsilon)
  y = (x.astype(jnp.float32) - mean) * (inv * scale) + bias
  return (y.astype(x.dtype), mean, var), (x, mean, inv, scale)


def _batch_norm_train_bwd(epsilon, res, cts):
  """Closed-form BN backward (Ioffe & Szegedy 2015, sec. 3) in one reduction + one elementwise pass:
  with xhat = (x - mean) * inv and N values per channel,
  dbias = sum(dy), dscale = sum(dy * xhat),
  dx = scale * inv / N * (N dy - dbias - xhat * dscale) + dmean / N + 2 dvar (x - mean) / N.
  """
  del epsilon
  x, mean, inv, scale = res
  dy, dmean, dvar = cts
  axes = tuple(range(x.ndim - 1))
  n = x.size // x.shape[-1]
  xc = x.astype(jnp.float32) - mean
  dyf = dy.astype(jnp.float32)
  dbias = jnp.sum(dyf, axes)
  dscale = jnp.sum(dyf * xc, axes) * inv
  dx = (scale * inv) * (dyf - (dbias + xc * (inv * dscale)) / n)
  dx = dx + (dmean + 2.0 * dvar * xc) / n
  return dx.astype(x.dtype), dscale, dbias


_batch_norm_train.defvjp(_batch_norm_train_fwd, _batch_norm_train_bwd)


class BatchNorm(nn.Module):
  """BatchNorm over the last axis with the same variables and numbers as ``flax.linen.BatchNorm``.

  Params ``scale``/``bias`` and batch stats ``mean``/``var`` (biased batch variance in the
  running average, ``ra = momentum * ra + (1 - momentum) * batch``) as in Flax. In train mode the
  gradient is the closed form of ``_batch_norm_train_bwd`` (one reduction and one elementwise
  pass) instead of autodiff through the statistics, which XLA CPU ran as several extra passes
  over each activation (docs/measurements.md). Single-program only: ``ResNet`` uses ``nn.BatchNorm``
  when ``bn_axis_name`` is set.
  """

  use_running_average: bool = False
  momentum: float = 0.9
  epsilon: float = 1e-5
  dtype: Any = jnp.float32
  scale_init: Callable = nn.initializers.ones
  bias_init: Callable = nn.initializers.zeros

  @nn.compact
  def __call__(self, x):
    c = x.shape[-1]
    ra_mean = self.variable("batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), (c,))
    ra_var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), (c,))
    scale = self.param("scale", self.scale_init, (c,), jnp.float32)
    bias = self.param("bias", self.bias_init, (c,), jnp.float32)
    x = x.astype(self.dtype)
    if self.use_running_average:
      y = (x.astype(jnp.float32) - ra_mean.value) * (
        lax.rsqrt(ra_var.value + self.epsilon) * scale
      ) + bias
      return y.astype(self.dtype)
    y, mean, var = _batch_norm_train(x, scale, bias, self.epsilon)
    if not self.is_initializing():
      ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
      ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
    return y


def cpu_tuned_default(option: bool | None) -> bool:
  """Resolves a CPU performance option: explicit True/False wins; None = on for XLA CPU only.

  The matmul and closed-form formulations were measured (faster) on XLA CPU only; they were never
  measured on an accelerator, so there the plain Flax layers, the common formulation, are used.

  Args:
    option: True, False or None (pick by backend).

  Returns:
    Whether the option is on, given ``jax.default_backend()`` at trace time.
  """
  if option is None:
    return jax.default_backend() == "cpu"
  return bool(option)


def _pad(k: int) -> tuple[tuple[int, int], tuple[int, int]]:
  p = k // 2
  return ((p, p), (p, p))


class BasicBlock(nn.Module):
  """Two 3x3 convolutions (ResNet-18/34)."""

  features: int
  strides: int
  conv: Callable[..., Any]
  norm: Callable[..., Any]
  zero_init_last_bn: bool
  expansion = 1

  @nn.compact
  def __call__(self, x):
    residual = x
    y = self.conv(
      self.features, (3, 3), (self.strides, self.strides), padding=_pad(3), name="conv1"
    )(x)
    y = nn.relu(self.norm(name="bn1")(y))
    y = self.conv(self.features, (3, 3), padding=_pad(3), name="conv2")(y)
    y = self.norm(
      name="bn2",
      scale_init=nn.initializers.zeros if self.zero_init_last_bn else nn.initializers.ones,
    )(y)
    if residual.shape != y.shape:
      residual = self.conv(
        self.features, (1, 1), (self.strides, self.strides), padding="VALID", name="downsample_conv"
      )(x)
      residual = self.norm(name="downsample_bn")(residual)
    return nn.relu(y + residual)


class Bottleneck(nn.Module):
  """1x1 -> 3x3 (strided, v1.5) -> 1x1 x4 (ResNet-50/101)."""

  features: int
  strides: int
  conv: Callable[..., Any]
  norm: Callable[..., Any]
  zero_init_last_bn: bool
  expansion = 4

  @nn.compact
  def __call__(self, x):
    residual = x
    y = self.conv(self.features, (1, 1), padding="VALID", name="conv1")(x)
    y = nn.relu(self.norm(name="bn1")(y))
    y = self.conv(
      self.features, (3, 3), (self.strides, self.strides), padding=_pad(3), name="conv2"
    )(y)
    y = nn.relu(self.norm(name="bn2")(y))
    y = self.conv(self.features * 4, (1, 1), padding="VALID", name="conv3")(y)
    y = self.norm(
      name="bn3",
      scale_init=nn.initializers.zeros if self.zero_init_last_bn else nn.initializers.ones,
    )(y)
    if residual.shape != y.shape:
      residual = self.conv(
        self.features * 4,
        (1, 1),
        (self.strides, self.strides),
        padding="VALID",
        name="downsample_conv",
      )(x)
      residual = self.norm(name="downsample_bn")(residual)
    return nn.relu(y + residual)


class ResNet(nn.Module):
  """torchvision-layout ResNet (v1.5: the stride in the bottleneck's 3x3 conv).

  ``model.apply(variables, x, train=False)``: ``x`` float NHWC normalised with the ImageNet mean/std
  (`vipro_jax.models.preprocess`) -> pooled ``f32[B, num_features]`` (512 for 18/34, 2048 for
  50/101 at width 64) or, with ``num_classes``, logits ``f32[B, num_classes]``.

  ``train=True`` uses batch statistics and needs ``mutable=["batch_stats"]``; under ``jax.jit``
  with the batch sharded over a mesh they are the global batch's (``bn_axis_name`` is only for
  ``shard_map`` / ``pmap``). BN eps 1e-5, momentum 0.1; explicit symmetric padding so strided convs
  match PyTorch. Module names mirror torchvision's state-dict keys (`vipro_jax.convert.torchvision`
  is a renaming plus transposes). ``width`` scales every stage (64 is the real model). ``dtype`` is
  the compute dtype; parameters and outputs stay f32. ``pointwise_as_matmul``, ``stem_as_matmul``
  and ``fused_batchnorm`` are CPU performance options with the same variables and numbers
  (`cpu_tuned_default`: None = on for XLA CPU only).
  """

  depth: int = 50
  num_classes: int | None = None
  width: int = 64
  dtype: Any = jnp.float32
  zero_init_last_bn: bool = False
  bn_axis_name: str | None = None
  bn_momentum: float = 0.9
  pointwise_as_matmul: bool | None = None
  stem_as_matmul: bool | None = None
  fused_batchnorm: bool | None = None

  def __post_init__(self):
    if self.depth not in STAGE_SIZES:
      raise ValueError(f"ResNet depth must be one of {sorted(STAGE_SIZES)}, got {self.depth}")
    super().__post_init__()

  @property
  def num_features(self) -> int:
    """Returns: D of the pooled features f32[B, D] (8 x width, x 4 with bottleneck blocks)."""
    expansion = 4 if BOTTLENECK[self.depth] else 1
    return self.width * 8 * expansion

  def performance_options(self) -> dict[str, bool]:
    """The CPU performance options as they apply on the current backend.

    Returns:
      {"pointwise_as_matmul", "stem_as_matmul", "fused_batchnorm"} -> bool: an explicit value as
      given, ``None`` resolved by `cpu_tuned_default`.
    """
    return {
      "pointwise_as_matmul": cpu_tuned_default(self.pointwise_as_matmul),
      "stem_as_matmul": cpu_tuned_default(self.stem_as_matmul),
      "fused_batchnorm": cpu_tuned_default(self.fused_batchnorm),
    }

  @nn.compact
  def __call__(self, x, train: bool = False):
    if x.ndim != 4 or x.shape[-1] != 3:
      raise ValueError(f"ResNet expects NHWC images with 3 channels, got shape {x.shape}")
    kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
    spatial_conv = functools.partial(
      nn.Conv, use_bias=False, dtype=self.dtype, kernel_init=kernel_init
    )

    opts = self.performance_options()

    def conv(features, kernel_size, strides=(1, 1), padding="VALID", name=None):
      if tuple(kernel_size) == (1, 1) and opts["pointwise_as_matmul"]:
        return PointwiseConv(features, tuple(strides), self.dtype, kernel_init, name=name)
      return spatial_conv(features, kernel_size, strides, padding=padding, name=name)

    if opts["fused_batchnorm"] and self.bn_axis_name is None:
      norm = functools.partial(
        BatchNorm,
        use_running_average=not train,
        momentum=self.bn_momentum,
        epsilon=1e-5,
        dtype=self.dtype,
      )
    else:
      norm = functools.partial(
        nn.BatchNorm,
        use_running_average=not train,
        momentum=self.bn_momentum,
        epsilon=1e-5,
        dtype=self.dtype,
        axis_name=self.bn_axis_name,
      )
    block_cls = Bottleneck if BOTTLENECK[self.depth] else BasicBlock
    x = x.astype(self.dtype)
    if opts["stem_as_matmul"]:
      x = PatchConv(self.width, 7, 2, self.dtype, kernel_init, name="conv1")(x)
    else:
      x = conv(self.width, (7, 7), (2, 2), padding=_pad(7), name="conv1")(x)
    x = nn.relu(norm(name="bn1")(x))
    x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    for stage, num_blocks in enumerate(STAGE_SIZES[self.depth]):
      for b in range(num_blocks):
        strides = 2 if stage > 0 and b == 0 else 1
        x = block_cls(
          features=self.width * 2**stage,
          strides=strides,
          conv=conv,
          norm=norm,
          zero_init_last_bn=self.zero_init_last_bn,
          name=f"layer{stage + 1}_{b}",
        )(x)
    x = jnp.mean(x.astype(jnp.float32), axis=(1, 2))
    if self.num_classes is not None:
      x = nn.Dense(self.num_classes, dtype=jnp.float32, name="fc")(x)
    return x


def resnet(arch: str, **kwargs) -> ResNet:
  """``resnet("resnet50", num_classes=1000)`` -> ResNet(depth=50, ...).

  Args:
    arch: ``resnet10`` / ``resnet18`` / ``resnet34`` / ``resnet50`` / ``resnet101``.
    **kwargs: further `ResNet` fields.

  Returns:
    The (uninitialised) `ResNet`.
  """
  if not arch.startswith("resnet") or not arch[6:].isdigit() or int(arch[6:]) not in STAGE_SIZES:
    raise ValueError(f"unknown ResNet arch {arch!r}; valid: {[f'resnet{d}' for d in STAGE_SIZES]}")
  return ResNet(depth=int(arch[6:]), **kwargs)


RESNET_ARCHS: Sequence[str] = tuple(f"resnet{d}" for d in STAGE_SIZES)
