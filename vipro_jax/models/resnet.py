"""ResNet-18/34/50/101 in Flax Linen, laid out as torchvision's v1.5 models.

Contract:
- ``ResNet(depth, num_classes=None, ...)``; ``model.apply(variables, x, train=False)`` with ``x`` a
  float NHWC batch already normalised with the ImageNet mean/std (``vipro_jax.models.preprocess``).
  Returns pooled features ``f32[B, model.num_features]`` (512 for 18/34, 2048 for 50/101 at the
  default width) or, with ``num_classes``, logits ``f32[B, num_classes]``.
- ``train=True`` uses batch statistics and needs ``mutable=["batch_stats"]``. Under ``jax.jit`` with
  the batch sharded over a mesh the statistics are those of the global batch (SyncBN for free);
  ``bn_axis_name`` is only for use inside ``shard_map``/``pmap``.
- Layout follows torchvision v1.5 (He et al. 2016, with the stride in the 3x3 conv of the
  bottleneck): BN eps 1e-5, momentum 0.1 (Flax 0.9), explicit symmetric padding so that strided
  convolutions match PyTorch exactly. Module names mirror torchvision's state-dict keys
  (``layer1_0/conv1``, ``downsample_conv``...), which keeps ``vipro_jax.convert.torchvision`` a
  renaming plus transposes.
- ``width`` scales every stage (64 is the real model); small widths exist for fast tests.
- ``dtype`` is the compute dtype (bfloat16 on accelerators); parameters and the outputs stay float32.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax.numpy as jnp

STAGE_SIZES = {
    18: (2, 2, 2, 2),
    34: (3, 4, 6, 3),
    50: (3, 4, 6, 3),
    101: (3, 4, 23, 3),
}
BOTTLENECK = {18: False, 34: False, 50: True, 101: True}


class PointwiseConv(nn.Module):
    """A 1x1 convolution computed as a matrix product (stride by subsampling first).

    Same parameter (``kernel [1, 1, in, out]``) and the same numbers as ``nn.Conv`` with a 1x1
    kernel, but XLA on CPU runs the product through its fast matmul path: measured 2-3x faster
    than its convolution emitter for the forward and backward of ResNet-50's 1x1 layers
    (BUILD_NOTES.md). On GPUs both lower to the same GEMMs.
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
        return jnp.einsum("bhwc,co->bhwo", x.astype(self.dtype), kernel[0, 0].astype(self.dtype))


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
        y = self.conv(self.features, (3, 3), (self.strides, self.strides), padding=_pad(3), name="conv1")(x)
        y = nn.relu(self.norm(name="bn1")(y))
        y = self.conv(self.features, (3, 3), padding=_pad(3), name="conv2")(y)
        y = self.norm(name="bn2", scale_init=nn.initializers.zeros if self.zero_init_last_bn else nn.initializers.ones)(y)
        if residual.shape != y.shape:
            residual = self.conv(self.features, (1, 1), (self.strides, self.strides), padding="VALID", name="downsample_conv")(x)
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
        y = self.conv(self.features, (3, 3), (self.strides, self.strides), padding=_pad(3), name="conv2")(y)
        y = nn.relu(self.norm(name="bn2")(y))
        y = self.conv(self.features * 4, (1, 1), padding="VALID", name="conv3")(y)
        y = self.norm(name="bn3", scale_init=nn.initializers.zeros if self.zero_init_last_bn else nn.initializers.ones)(y)
        if residual.shape != y.shape:
            residual = self.conv(self.features * 4, (1, 1), (self.strides, self.strides), padding="VALID", name="downsample_conv")(x)
            residual = self.norm(name="downsample_bn")(residual)
        return nn.relu(y + residual)


class ResNet(nn.Module):
    """torchvision-layout ResNet; see the module docstring for the contract."""

    depth: int = 50
    num_classes: int | None = None
    width: int = 64
    dtype: Any = jnp.float32
    zero_init_last_bn: bool = False
    bn_axis_name: str | None = None
    bn_momentum: float = 0.9
    pointwise_as_matmul: bool = True

    def __post_init__(self):
        if self.depth not in STAGE_SIZES:
            raise ValueError(f"ResNet depth must be one of {sorted(STAGE_SIZES)}, got {self.depth}")
        super().__post_init__()

    @property
    def num_features(self) -> int:
        expansion = 4 if BOTTLENECK[self.depth] else 1
        return self.width * 8 * expansion

    @nn.compact
    def __call__(self, x, train: bool = False):
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"ResNet expects NHWC images with 3 channels, got shape {x.shape}")
        kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
        spatial_conv = functools.partial(nn.Conv, use_bias=False, dtype=self.dtype, kernel_init=kernel_init)

        def conv(features, kernel_size, strides=(1, 1), padding="VALID", name=None):
            if tuple(kernel_size) == (1, 1) and self.pointwise_as_matmul:
                return PointwiseConv(features, tuple(strides), self.dtype, kernel_init, name=name)
            return spatial_conv(features, kernel_size, strides, padding=padding, name=name)

        norm = functools.partial(
            nn.BatchNorm, use_running_average=not train, momentum=self.bn_momentum, epsilon=1e-5,
            dtype=self.dtype, axis_name=self.bn_axis_name,
        )
        block_cls = Bottleneck if BOTTLENECK[self.depth] else BasicBlock
        x = x.astype(self.dtype)
        x = conv(self.width, (7, 7), (2, 2), padding=_pad(7), name="conv1")(x)
        x = nn.relu(norm(name="bn1")(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for stage, num_blocks in enumerate(STAGE_SIZES[self.depth]):
            for b in range(num_blocks):
                strides = 2 if stage > 0 and b == 0 else 1
                x = block_cls(
                    features=self.width * 2**stage, strides=strides, conv=conv, norm=norm,
                    zero_init_last_bn=self.zero_init_last_bn, name=f"layer{stage + 1}_{b}",
                )(x)
        x = jnp.mean(x.astype(jnp.float32), axis=(1, 2))
        if self.num_classes is not None:
            x = nn.Dense(self.num_classes, dtype=jnp.float32, name="fc")(x)
        return x


def resnet(arch: str, **kwargs) -> ResNet:
    """``resnet("resnet50", num_classes=1000)`` -> ResNet(depth=50, ...)."""
    if not arch.startswith("resnet") or not arch[6:].isdigit() or int(arch[6:]) not in STAGE_SIZES:
        raise ValueError(f"unknown ResNet arch {arch!r}; valid: {[f'resnet{d}' for d in STAGE_SIZES]}")
    return ResNet(depth=int(arch[6:]), **kwargs)


RESNET_ARCHS: Sequence[str] = tuple(f"resnet{d}" for d in STAGE_SIZES)
