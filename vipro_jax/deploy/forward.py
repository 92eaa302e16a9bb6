"""The frozen encoder forward that deployment and evaluation share: `choose_forward` picks it by one
rule (BatchNorm folded for feature ResNets; on a CPU XLA's own kernels and Winograd 3x3s), and
`frozen_embed_fn` returns ``embed(uint8[B, H, W, 3]) -> f32[B, D]`` compiled that way.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

# XLA CPU compiler options by kernel choice. jaxlib 0.10 compiles convolutions as YNNPACK
# (XNNPACK) kernels by default; at batch 1 those kept 1.5-1.7 of 2 cores busy, XLA's own (Eigen)
# kernels 1.8-1.9, and the policy ran 1.1-1.4x faster with XLA's (docs/deploy.md). An empty
# fusion-type list turns YNNPACK off for the one function compiled with it; nothing else in the
# process changes.
CPU_KERNELS = {
  "xla": {"xla_cpu_experimental_ynn_fusion_type": ""},
  "ynnpack": {
    "xla_cpu_experimental_ynn_fusion_type": (
      "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION,LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
    )
  },
  "default": {},
}


@dataclasses.dataclass(frozen=True)
class ForwardChoice:
  """How a frozen encoder is computed: folded BatchNorm, Winograd 3x3s, XLA compiler options."""

  folded: bool
  winograd: bool
  cpu_kernels: str
  compiler_options: tuple  # ((option, value), ...) passed to jax.jit on a CPU; () elsewhere

  @property
  def tag(self) -> str:
    """Returns: a short name (``"folded+winograd/xla"``, ``"plain/default"``) for results."""
    kind = ("folded+winograd" if self.winograd else "folded") if self.folded else "plain"
    return f"{kind}/{self.cpu_kernels if self.compiler_options else 'default'}"


PLAIN = ForwardChoice(folded=False, winograd=False, cpu_kernels="default", compiler_options=())


def choose_forward(
  model,
  fold_batchnorm: bool | None = None,
  cpu_kernels: str = "xla",
  winograd: bool | None = None,
  backend: str | None = None,
) -> ForwardChoice:
  """The deployed forward's rule, for `vipro_jax.deploy.Policy` and the protocol's encoders.

  Args:
    model: the Flax encoder.
    fold_batchnorm: fold each eval-mode BatchNorm into its convolution; None: when the model is a
      float32 feature ResNet (`vipro_jax.deploy.fold.can_fold`); True for another model raises.
    cpu_kernels: on a CPU backend, ``"xla"`` (XLA's own kernels), ``"ynnpack"`` or ``"default"``
      (jaxlib's choice); ignored elsewhere.
    winograd: Winograd F(2x2, 3x3) for the folded forward's stride-1 3x3s; None: folded, on a
      CPU with XLA's kernels.
    backend: the JAX backend (default ``jax.default_backend()``).

  Returns:
    The `ForwardChoice`; ValueError on an unknown kernel choice, Winograd without folding, or
    folding a model that does not fold.
  """
  from vipro_jax.deploy.fold import can_fold

  if cpu_kernels not in CPU_KERNELS:
    raise ValueError(f"cpu_kernels={cpu_kernels!r}, expected one of {list(CPU_KERNELS)}")
  if backend is None:
    import jax

    backend = jax.default_backend()
  on_cpu = backend == "cpu"
  folds = can_fold(model)
  if fold_batchnorm is None:
    fold_batchnorm = folds
  if fold_batchnorm and not folds:
    raise ValueError(
      f"fold_batchnorm=True: {type(model).__name__} does not fold (a float32 feature ResNet does)"
    )
  xla_cpu = on_cpu and cpu_kernels == "xla"
  if winograd is None:
    winograd = bool(fold_batchnorm) and xla_cpu
  if winograd and not fold_batchnorm:
    raise ValueError("winograd=True needs the folded ResNet forward (fold_batchnorm)")
  options = tuple(sorted(CPU_KERNELS[cpu_kernels].items())) if on_cpu else ()
  return ForwardChoice(bool(fold_batchnorm), bool(winograd), cpu_kernels, options)


def encoder_forward(model, variables, choice: ForwardChoice) -> tuple[Callable, object]:
  """The encoder as ``encode(variables', x) -> f32[B, D]`` on preprocessed float input.

  Args:
    model: the Flax encoder.
    variables: its variables.
    choice: `choose_forward`'s result.

  Returns:
    ``(encode, variables')``: the folded kernels and biases when folded, else ``variables``.
  """
  import jax.numpy as jnp

  from vipro_jax.deploy.fold import fold_resnet

  if not choice.folded:
    return (lambda v, x: model.apply(v, x, train=False).astype(jnp.float32)), variables
  # With XLA's own CPU kernels 1x1 convolutions ran faster as convolutions than as the 2-D
  # matrix products of the models' CPU option (which was tuned for training under YNNPACK).
  xla_cpu = bool(choice.compiler_options) and choice.cpu_kernels == "xla"
  pointwise = False if xla_cpu else None
  return fold_resnet(model, variables, pointwise, winograd=choice.winograd)


def frozen_embed_fn(model, variables, preprocess, choice: ForwardChoice | None = None) -> Callable:
  """Preprocess + frozen forward as one function, jitted once per input shape.

  Args:
    model: the Flax encoder.
    variables: its variables.
    preprocess: its `vipro_jax.convert.Preprocess` (uint8 frames -> model input).
    choice: how to compute it (default `choose_forward(model)`, the deployed policy's rule;
      `PLAIN` is the model's own forward with jaxlib's kernels).

  Returns:
    ``embed(uint8[B, H, W, 3]) -> f32[B, D]``, with ``embed.choice`` the `ForwardChoice`.
  """
  import jax

  choice = choose_forward(model) if choice is None else choice
  encode, params = encoder_forward(model, variables, choice)
  options = dict(choice.compiler_options) or None
  f = jax.jit(lambda v, images: encode(v, preprocess(images)), compiler_options=options)
  params = jax.device_put(params)

  def embed(images):
    return f(params, images)

  embed.choice = choice
  return embed
