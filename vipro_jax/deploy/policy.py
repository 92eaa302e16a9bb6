"""A deployable BC policy: `Policy.load(path)` rebuilds the frozen encoder and the BC head of a
saved policy file; ``act`` maps raw uint8 camera frames + proprio to one clipped action through one
jitted function (compiled at load). Imports no simulator.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from vipro_jax.deploy import forward as forward_lib
from vipro_jax.deploy import policy_file

# The kernel choices (`vipro_jax.deploy.forward`), kept importable from here.
CPU_KERNELS = forward_lib.CPU_KERNELS


class Policy:
  """A frozen encoder + BC head + clipping, as one jitted function of raw frames.

  ``act(images {camera: uint8[H, W, 3]}, proprio f32[P]) -> f32[A]``; ``act_batch`` takes
  ``uint8[B, H, W, 3]`` per camera and ``f32[B, P]``. Frames of any size are resized and cropped
  by the encoder's preprocessing exactly as in the protocol; each new frame shape compiles once.
  """

  def __init__(
    self,
    model,
    encoder_variables,
    preprocess,
    head_variables,
    *,
    cameras: Sequence[str],
    proprio_dim: int,
    action_low,
    action_high,
    head_hidden: Sequence[int],
    image_size: int,
    meta: dict | None = None,
    bn_eps: float = 1e-5,
    warmup: bool = True,
    warmup_shapes: Mapping[str, tuple[int, int]] | None = None,
    fold_batchnorm: bool | None = None,
    cpu_kernels: str = "xla",
    winograd: bool | None = None,
  ):
    """Builds the jitted function (see `Policy.load` for the usual entry).

    Args:
      model: the Flax encoder (``apply(v, x, train=False) -> f32[B, D]``).
      encoder_variables: its variables.
      preprocess: a `vipro_jax.convert.Preprocess`.
      head_variables: ``{"params", "batch_stats"}`` of the `BCPolicy` head.
      cameras: the cameras whose features are concatenated, in order.
      proprio_dim: P.
      action_low, action_high: per-dimension (or scalar) clipping bounds.
      head_hidden: the head's hidden widths.
      image_size: the frame side the protocol rendered (the warm-up shape).
      meta: the file's description (kept as ``policy.meta``).
      bn_eps: the head's BatchNorm epsilon.
      warmup: compile and run once at construction.
      warmup_shapes: ``{camera: (H, W)}`` frame shapes to compile at load (default the rendered
        ``image_size`` square).
      fold_batchnorm: fold each eval-mode BatchNorm into its convolution
        (`vipro_jax.deploy.fold`; equal up to float rounding; ResNets only). None (default): fold
        when the encoder is a feature ResNet (6-15 % faster at batch 1 on a 2-core CPU).
      cpu_kernels: on a CPU backend, which kernels run the convolutions and matrix products
        (`CPU_KERNELS`): ``"xla"`` XLA's own (the fastest at batch 1 here), ``"ynnpack"`` YNNPACK
        for both, ``"default"`` jaxlib's defaults; ignored on other backends.
      winograd: with BatchNorm folded, compute the stride-1 3x3 convolutions with Winograd
        F(2x2, 3x3) (`vipro_jax.deploy.winograd`; equal up to float rounding). None (default): on
        a CPU with XLA's kernels (1.08-1.24x faster at batch 1 on a 2-core CPU, docs/deploy.md).
    """
    import jax
    import jax.numpy as jnp

    from vipro_jax.policies import bc as bc_lib

    try:
      # The same rule as the protocol's encoders (`vipro_jax.evaluation` calls it too).
      choice = forward_lib.choose_forward(model, fold_batchnorm, cpu_kernels, winograd)
    except ValueError as e:
      raise ValueError(f"Policy: {e}") from e
    self.cameras = tuple(cameras)
    if not self.cameras:
      raise ValueError("Policy: no cameras (a state-input policy cannot be deployed on images)")
    self.proprio_dim = int(proprio_dim)
    self.image_size = int(image_size)
    self.meta = dict(meta or {})
    self.preprocess = preprocess
    kernel = head_variables["params"]["dense_0_kernel"]
    last = [k for k in head_variables["params"] if k.endswith("_kernel")]
    self.action_dim = int(head_variables["params"][sorted(last)[-1]].shape[-1])
    self.input_dim = int(kernel.shape[0])
    feat_dim = self.input_dim - self.proprio_dim
    if feat_dim <= 0:
      raise ValueError(
        f"Policy: head input {self.input_dim} leaves no room for proprio {self.proprio_dim}"
      )
    low = np.broadcast_to(np.asarray(action_low, np.float32), (self.action_dim,))
    high = np.broadcast_to(np.asarray(action_high, np.float32), (self.action_dim,))
    self.action_low, self.action_high = low.copy(), high.copy()
    head = bc_lib.BCPolicy(
      action_dim=self.action_dim, hidden=tuple(int(h) for h in head_hidden), bn_eps=bn_eps
    )
    act_head = bc_lib.make_act_fn(head)

    self.folded = choice.folded
    self.winograd = choice.winograd
    self.choice = choice
    encode, encoder_variables = forward_lib.encoder_forward(model, encoder_variables, choice)

    def forward(enc_vars, head_vars, images, proprio):
      feats = [encode(enc_vars, preprocess(im)).astype(jnp.float32) for im in images]
      x = bc_lib.policy_inputs(jnp.concatenate(feats, -1), proprio)
      a = act_head(head_vars["params"], head_vars["batch_stats"], x)
      return jnp.clip(a, low, high)

    self.compiler_options = dict(choice.compiler_options)
    self._forward = jax.jit(forward, compiler_options=self.compiler_options or None)
    self._enc = jax.device_put(encoder_variables)
    self._head = jax.device_put(
      {"params": head_variables["params"], "batch_stats": head_variables["batch_stats"]}
    )
    if warmup:
      shapes = dict(warmup_shapes or {})
      frames = {
        c: np.zeros((*shapes.get(c, (self.image_size, self.image_size)), 3), np.uint8)
        for c in self.cameras
      }
      self.act(frames, np.zeros(self.proprio_dim, np.float32))

  # ---------------------------------------------------------------------------------- loading
  @classmethod
  def load(
    cls,
    path: str,
    *,
    warmup: bool = True,
    warmup_shapes: Mapping[str, tuple[int, int]] | None = None,
    fold_batchnorm: bool | None = None,
    cpu_kernels: str = "xla",
    winograd: bool | None = None,
    **model_overrides,
  ) -> "Policy":
    """Loads a policy file written by ``experiments.evaluate --save_policy``.

    Args:
      path: the ``*.policy.msgpack`` file.
      warmup: compile at load so the first ``act`` is not a compile.
      warmup_shapes: ``{camera: (H, W)}`` of the robot's frames (default the rendered size).
      fold_batchnorm: fold the encoder's BatchNorms into its convolutions (ResNets only; None:
        whenever the encoder is a feature ResNet).
      cpu_kernels: on a CPU, ``"xla"``, ``"ynnpack"`` or ``"default"`` kernels (see `Policy`).
      winograd: Winograd F(2x2, 3x3) for the stride-1 3x3 convolutions (see `Policy`).
      **model_overrides: encoder fields to replace (e.g. ``fused_batchnorm=False``).

    Returns:
      The `Policy`. ValueError when the file is not a policy or its encoder weights do not match
      the digest recorded beside them.
    """
    from vipro_jax.convert.spec import Preprocess

    meta, head, enc = policy_file.read_policy(path)
    digest = policy_file.encoder_variables_digest(enc)
    if digest != meta["encoder"]["variables_sha256"]:
      raise ValueError(f"{path}: encoder weights do not match their recorded sha256 (corrupt file)")
    model = policy_file.build_model(meta["encoder"]["model"], **model_overrides)
    pre = meta["preprocess"]
    pre = Preprocess(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in pre.items()})
    return cls(
      model,
      enc,
      pre,
      head,
      cameras=meta["cameras"],
      proprio_dim=meta["proprio_dim"],
      action_low=meta["action_low"],
      action_high=meta["action_high"],
      head_hidden=meta["head"]["hidden"],
      bn_eps=meta["head"]["bn_eps"],
      image_size=meta["image_size"],
      meta=meta,
      warmup=warmup,
      warmup_shapes=warmup_shapes,
      fold_batchnorm=fold_batchnorm,
      cpu_kernels=cpu_kernels,
      winograd=winograd,
    )

  # ------------------------------------------------------------------------------------ acting
  def _check(self, images, proprio, batched: bool):
    what = "act_batch" if batched else "act"
    if not isinstance(images, Mapping):
      raise ValueError(
        f"Policy.{what}: images must be a dict {{camera: frames}}, got {type(images)}"
      )
    got = set(images)
    if got != set(self.cameras):
      raise ValueError(
        f"Policy.{what}: cameras {sorted(got)} given, the policy reads {list(self.cameras)}"
        + (f" (missing {sorted(set(self.cameras) - got)})" if set(self.cameras) - got else "")
        + (f" (unexpected {sorted(got - set(self.cameras))})" if got - set(self.cameras) else "")
      )
    want_nd = 4 if batched else 3
    form = "uint8[B, H, W, 3]" if batched else "uint8[H, W, 3]"
    frames = []
    batch = None
    for c in self.cameras:
      im = np.asarray(images[c])
      if im.ndim != want_nd or im.shape[-1] != 3 or min(im.shape[-3:-1], default=0) < 1:
        raise ValueError(
          f"Policy.{what}: camera {c!r} frames have shape {im.shape}, expected {form}"
        )
      if im.dtype != np.uint8:
        raise ValueError(f"Policy.{what}: camera {c!r} frames are {im.dtype}, expected {form}")
      if batched:
        if batch is None:
          batch = im.shape[0]
        elif im.shape[0] != batch:
          raise ValueError(
            f"Policy.act_batch: camera {c!r} has {im.shape[0]} frames, another has {batch}"
          )
      frames.append(im if batched else im[None])
    p = np.asarray(proprio, np.float32)
    want = (batch, self.proprio_dim) if batched else (self.proprio_dim,)
    if p.shape != want:
      raise ValueError(
        f"Policy.{what}: proprio has shape {p.shape}, expected {want} (proprio size "
        f"{self.proprio_dim})"
      )
    return tuple(frames), (p if batched else p[None])

  def act(self, images: Mapping[str, np.ndarray], proprio) -> np.ndarray:
    """One action from one observation.

    Args:
      images: ``{camera: uint8[H, W, 3]}`` for exactly the policy's cameras.
      proprio: f32[P].

    Returns:
      f32[A], clipped to the action bounds.
    """
    frames, p = self._check(images, proprio, batched=False)
    return np.asarray(self._forward(self._enc, self._head, frames, p))[0]

  def act_batch(self, images: Mapping[str, np.ndarray], proprio) -> np.ndarray:
    """Actions for B observations (several robots); each batch size compiles once.

    Args:
      images: ``{camera: uint8[B, H, W, 3]}``.
      proprio: f32[B, P].

    Returns:
      f32[B, A], clipped.
    """
    frames, p = self._check(images, proprio, batched=True)
    return np.asarray(self._forward(self._enc, self._head, frames, p))
