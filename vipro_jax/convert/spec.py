"""One encoder spec (``--encoder=SPEC``) for every entry point: `load_encoder(spec)` ->
``(model, variables, preprocess)`` with ``model.apply(variables, preprocess(uint8 NHWC),
train=False) -> f32[B, D]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import re
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import models
from vipro_jax.convert import checkpoint_io
from vipro_jax.convert import torchvision as tv
from vipro_jax.convert.checkpoint_io import select_prefix, strip_prefixes
from vipro_jax.convert.clip import load_clip_resnet
from vipro_jax.convert.common import CheckpointMismatchError, read_checkpoint
from vipro_jax.convert.vit import load_timm_vit
from vipro_jax.models.clip_resnet import CLIP_MEAN, CLIP_STD
from vipro_jax.models.resnet import RESNET_ARCHS
from vipro_jax.registry import Registry
from vipro_jax.train.export import load_exported_encoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

SPEC_FORMS = (
  "scratch:ARCH",
  "vipro:DIR",
  "torchvision:ARCH:FILE",
  "mocov3:FILE",
  "r3m:FILE",
  "mae:FILE",
  "mvp:FILE",
  "clip:FILE",
)


@dataclasses.dataclass(frozen=True)
class Preprocess:
  """uint8 NHWC frames -> the float input a checkpoint expects.

  The protocol's frame transform (resize 256, centre-crop 224) scaled to the checkpoint's native
  resolution (``resize = round(size * 256 / 224)``), then ``(x / value_range - mean) / std`` with
  the checkpoint's statistics: ImageNet's for torchvision/MDETR/moco-v3/MAE/MVP/Scratch and R3M
  (R3M's preprocess takes the raw uint8 frame, as R3M normalises inside its forward); CLIP's own
  mean/std with bicubic resizing.

  ``value_range``: the pixel scale (255 for uint8) divided out before ``(x - mean) / std``.
  ``resize_size``: the shorter side is resized to it (antialiased ``interpolation``), then the
  centre ``image_size`` square is cropped.
  """

  image_size: int = 224
  resize_size: int = 256
  mean: tuple[float, ...] = IMAGENET_MEAN
  std: tuple[float, ...] = IMAGENET_STD
  value_range: float = 255.0
  interpolation: str = "bilinear"

  def __post_init__(self):
    object.__setattr__(self, "mean", tuple(float(m) for m in self.mean))
    object.__setattr__(self, "std", tuple(float(s) for s in self.std))
    if self.resize_size < self.image_size:
      raise ValueError(f"Preprocess: resize_size {self.resize_size} < image_size {self.image_size}")
    if self.interpolation not in ("bilinear", "bicubic"):
      raise ValueError(
        f"Preprocess.interpolation must be 'bilinear' or 'bicubic', got {self.interpolation!r}"
      )

  @classmethod
  def for_size(cls, image_size: int, **kw) -> "Preprocess":
    """The protocol's 256 -> 224 transform scaled to ``image_size``.

    Args:
      image_size: crop side.
      **kw: other fields (mean, std, value_range, interpolation).

    Returns:
      The `Preprocess` with ``resize_size = round(image_size * 256 / 224)``.
    """
    return cls(image_size=image_size, resize_size=int(round(image_size * 256 / 224)), **kw)

  def to_dict(self) -> dict:
    """The fields as a plain dict (what exports store).

    Returns:
      ``dataclasses.asdict(self)``: ``{field name: value}``.
    """
    return dataclasses.asdict(self)

  def normalize(self, images):
    """``(x / value_range - mean) / std`` only (no resize or crop).

    Args:
      images: [..., 3] pixels in [0, value_range].

    Returns:
      float32, same shape.
    """
    x = jnp.asarray(images).astype(jnp.float32)
    return (x / self.value_range - jnp.asarray(self.mean, jnp.float32)) / jnp.asarray(
      self.std, jnp.float32
    )

  def __call__(self, images):
    """Resize the shorter side to ``resize_size`` (torchvision ``Resize``: the longer side
    ``int(resize * long / short)``), centre-crop ``image_size`` (torchvision ``CenterCrop``
    offsets ``int(round((n - crop) / 2))``), normalise."""
    x = jnp.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3:
      raise ValueError(f"Preprocess expects NHWC images with 3 channels, got shape {x.shape}")
    x = x.astype(jnp.float32)
    b, h, w, c = x.shape
    r = self.resize_size
    nh, nw = (r, int(r * w / h)) if h <= w else (int(r * h / w), r)
    if (nh, nw) != (h, w):
      x = jax.image.resize(x, (b, nh, nw, c), method=self.interpolation, antialias=True)
      if (
        self.interpolation == "bicubic"
      ):  # bicubic overshoots; PIL/torchvision clamp to the pixel range
        x = jnp.clip(x, 0.0, self.value_range)
    top, left = int(round((nh - self.image_size) / 2.0)), int(round((nw - self.image_size) / 2.0))
    x = x[:, top : top + self.image_size, left : left + self.image_size, :]
    return self.normalize(x)


def make_embed_fn(model, variables, preprocess: Preprocess) -> Callable:
  """Preprocess + frozen forward as one function, jitted once per input shape.

  Args:
    model: a Flax module applied as ``model.apply(variables, x, train=False)``.
    variables: its variables.
    preprocess: the checkpoint's `Preprocess`.

  Returns:
    ``f(uint8[B, H, W, 3]) -> f32[B, D]``.
  """

  @jax.jit
  def _embed(v, images):
    return model.apply(v, preprocess(images), train=False).astype(jnp.float32)

  variables = jax.device_put(variables)

  def embed(images):
    return _embed(variables, images)

  return embed


# ----------------------------------------------------------------------------------------------
# loaders
# ----------------------------------------------------------------------------------------------

# Training checkpoints of MAE, DETR/MDETR and friends pickle their argparse namespace under "args";
# a Namespace is a plain attribute bag, safe to rebuild, so it is allowed next to tensors.
_SAFE_GLOBALS = [argparse.Namespace]


def _read(path: str, unwrap, allow_torchscript: bool, where: str, layout: str) -> dict:
  """The flat state dict of ``path`` nested under the first of ``unwrap``; ``layout`` describes
  the expected file for the error message."""
  import torch

  with torch.serialization.safe_globals(_SAFE_GLOBALS):
    obj = read_checkpoint(path, allow_torchscript)
  try:
    return checkpoint_io.to_state_dict(obj, tuple(unwrap))
  except ValueError as e:
    top = sorted(map(str, obj))[:12] if isinstance(obj, dict) else type(obj).__name__
    raise CheckpointMismatchError(
      f"{where}: expected {layout}; the file's top level is {top} ({e})"
    ) from e


def _resnet_arch_from_keys(sd: dict, where: str) -> str:
  blocks = [
    1
    + max(
      (int(m.group(1)) for k in sd for m in [re.match(rf"layer{s}\.(\d+)\.", k)] if m), default=-1
    )
    for s in range(1, 5)
  ]
  bottleneck = any(k.endswith("conv3.weight") and k.startswith("layer") for k in sd)
  table = {
    (2, 2, 2, 2, False): 18,
    (3, 4, 6, 3, False): 34,
    (3, 4, 6, 3, True): 50,
    (3, 4, 23, 3, True): 101,
  }
  depth = table.get((*blocks, bottleneck))
  if depth is None:
    raise CheckpointMismatchError(
      f"{where}: not a ResNet-18/34/50/101 (blocks per stage {blocks}, bottleneck={bottleneck}; "
      f"first keys {sorted(sd)[:8]})"
    )
  return f"resnet{depth}"


def _load_resnet(
  sd: dict, arch: str, where: str, dtype: Any = jnp.float32, num_classes: int | None = None
):
  try:
    model, variables = tv.load_resnet(
      sd, arch=arch, num_classes=num_classes, prefixes=(), dtype=dtype
    )
  except CheckpointMismatchError:
    raise
  except ValueError as e:  # the torchvision importer names missing/unexpected keys; say which spec
    raise CheckpointMismatchError(f"{where}: {e}") from e
  return model, variables


def _take_prefix(sd: dict, prefixes, where: str, what: str) -> dict:
  for p in prefixes:
    if any(k.startswith(p) for k in sd):
      return select_prefix(sd, p)
  raise CheckpointMismatchError(
    f"{where}: no {what} under any of the prefixes {list(prefixes)} (first keys: {sorted(sd)[:8]})"
  )


MDETR_PREFIXES = ("backbone.0.body.", "module.backbone.0.body.", "detr.backbone.0.body.")


def _torchvision(
  arch: str,
  path: str,
  allow_torchscript: bool,
  dtype: Any = jnp.float32,
  num_classes: int | None = None,
  **_,
):
  where = f"torchvision:{arch}:{path}"
  sd = _read(
    path,
    ("state_dict", "model", "model_state_dict"),
    allow_torchscript,
    where,
    "a torchvision ResNet state dict (or DETR/MDETR's {'model': {'backbone.0.body.*': ...}})",
  )
  for p in MDETR_PREFIXES:  # DETR-family checkpoint: keep the ResNet body only
    if any(k.startswith(p) for k in sd):
      sd = select_prefix(sd, p)
      break
  sd = strip_prefixes(sd, ("module.", "encoder."))
  model, variables = _load_resnet(sd, arch, where, dtype, num_classes)
  return model, variables, Preprocess()


def _mocov3(
  path: str, allow_torchscript: bool, image_size: int | None = None, dtype: Any = jnp.float32, **_
):
  where = f"mocov3:{path}"
  sd = _read(
    path,
    ("state_dict",),
    allow_torchscript,
    where,
    "moco-v3's {'state_dict': {'module.base_encoder.*': ...}} (main_moco.py checkpoint)",
  )
  sd = _take_prefix(sd, ("module.base_encoder.", "base_encoder."), where, "moco-v3 base encoder")
  if "patch_embed.proj.weight" in sd:  # moco-v3 ViT: timm layout, projector under head.*
    model, variables = load_timm_vit(sd, img_size=image_size, dtype=dtype, where=where)
    return model, variables, Preprocess.for_size(model.img_size)
  sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}  # the projector MLP
  model, variables = _load_resnet(sd, _resnet_arch_from_keys(sd, where), where, dtype)
  return model, variables, Preprocess()


def _r3m(path: str, allow_torchscript: bool, dtype: Any = jnp.float32, **_):
  where = f"r3m:{path}"
  sd = _read(
    path,
    ("r3m", "state_dict"),
    allow_torchscript,
    where,
    "R3M's {'r3m': {'module.convnet.*': ...}} (model.pt)",
  )
  sd = {k: v for k, v in sd.items() if "lang_enc" not in k and "lang_rew" not in k}
  sd = _take_prefix(sd, ("module.convnet.", "convnet."), where, "R3M convnet")
  model, variables = _load_resnet(sd, _resnet_arch_from_keys(sd, where), where, dtype)
  # R3M's forward: obs / 255 -> Normalize(ImageNet mean/std) -> convnet; the same numbers here.
  return model, variables, Preprocess(value_range=255.0, mean=IMAGENET_MEAN, std=IMAGENET_STD)


def _vit(kind: str):
  def load(
    path: str,
    allow_torchscript: bool,
    image_size: int | None = None,
    global_pool: str = "token",
    dtype: Any = jnp.float32,
    **_,
  ):
    where = f"{kind}:{path}"
    sd = _read(
      path,
      ("model", "state_dict"),
      allow_torchscript,
      where,
      "a timm ViT state dict under 'model' (MAE/MVP release)",
    )
    sd = strip_prefixes(sd, ("module.", "encoder."))
    model, variables = load_timm_vit(
      sd, img_size=image_size, global_pool=global_pool, dtype=dtype, where=where
    )
    return model, variables, Preprocess.for_size(model.img_size)

  return load


def _clip(path: str, allow_torchscript: bool, pool: str = "attn", dtype: Any = jnp.float32, **_):
  where = f"clip:{path}"
  sd = _read(
    path,
    ("state_dict", "model"),
    allow_torchscript,
    where,
    "a CLIP state dict with visual.* keys (OpenAI / open_clip)",
  )
  model, variables = load_clip_resnet(sd, pool=pool, dtype=dtype, where=where)
  return (
    model,
    variables,
    Preprocess.for_size(model.image_size, mean=CLIP_MEAN, std=CLIP_STD, interpolation="bicubic"),
  )


@functools.lru_cache(maxsize=16)
def _jitted_init(model, size: int):
  return jax.jit(
    lambda key: model.init(key, jnp.zeros((1, size, size, 3), jnp.float32), train=False)
  )


def _parse_model_options(spec: str, text: str) -> dict:
  """``"width=16,image_size=48"`` -> ``{"width": 16, "image_size": 48}`` (ints and floats parsed)."""
  out = {}
  for item in filter(None, text.split(",")):
    key, eq, value = item.partition("=")
    if not eq or not key:
      raise _bad_spec(spec, f"scratch options must be KEY=VALUE, got {item!r}")
    for cast in (int, float):
      try:
        value = cast(value)
        break
      except ValueError:
        pass
    out[key.strip()] = value
  return out


def _scratch(arch: str, seed: int, **kw):
  size_opt = kw.pop("image_size", None)
  model_kwargs = {
    k: v for k, v in kw.items() if k not in ("dtype", "global_pool", "pool") and v is not None
  }
  if arch.startswith("vit") and size_opt is not None:
    model_kwargs["img_size"] = size_opt
  if kw.get("dtype") is not None:
    model_kwargs["dtype"] = kw["dtype"]
  model = models.get_model(arch, **model_kwargs)
  size = getattr(model, "img_size", None) or getattr(model, "image_size", None) or size_opt or 224
  variables = _jitted_init(model, size)(jax.random.PRNGKey(seed))
  variables = jax.tree_util.tree_map(np.asarray, dict(variables))
  if arch.startswith("clip_"):
    return (
      model,
      variables,
      Preprocess.for_size(size, mean=CLIP_MEAN, std=CLIP_STD, interpolation="bicubic"),
    )
  return model, variables, Preprocess.for_size(size)


def _vipro(directory: str, **_):
  model, variables, meta = load_exported_encoder(directory)
  pre = meta.get("preprocess") or {}
  fields = {f.name for f in dataclasses.fields(Preprocess)}
  return (
    model,
    variables,
    Preprocess(
      **{k: (tuple(v) if isinstance(v, list) else v) for k, v in pre.items() if k in fields}
    ),
  )


_mae = _vit("mae")
_mvp = _vit("mvp")

# Spec kinds whose argument is one checkpoint file: kind -> loader(path, allow_torchscript, **opts).
_FILE_LOADERS = Registry(
  "encoder spec kind",
  {kind: f"vipro_jax.convert.spec:_{kind}" for kind in ("mocov3", "r3m", "mae", "mvp", "clip")},
)


def _bad_spec(spec: str, why: str) -> ValueError:
  return ValueError(f"encoder spec {spec!r}: {why}. Valid forms: {', '.join(SPEC_FORMS)}")


def parse_spec(spec: str) -> tuple[str, tuple[str, ...]]:
  """Splits a spec into its kind and arguments, e.g. ``"torchvision:resnet50:/x.pth"`` ->
  ``("torchvision", ("resnet50", "/x.pth"))``.

  Args:
    spec: an encoder spec (see `load_encoder`).

  Returns:
    ``(kind, args)``; raises ``ValueError`` listing the valid forms for a malformed spec.
  """
  if not isinstance(spec, str) or ":" not in spec:
    raise _bad_spec(str(spec), "expected KIND:...")
  kind, rest = spec.split(":", 1)
  if kind == "torchvision":
    if ":" not in rest:
      raise _bad_spec(spec, "torchvision needs an arch and a file")
    arch, path = rest.split(":", 1)
    if not arch or not path:
      raise _bad_spec(spec, "torchvision needs an arch and a file")
    if arch not in RESNET_ARCHS:  # before the file is read: a name check costs nothing
      raise _bad_spec(spec, f"unknown torchvision arch {arch!r} (valid: {', '.join(RESNET_ARCHS)})")
    return kind, (arch, path)
  if kind == "scratch":
    arch, _, opts = rest.partition(":")
    if not arch:
      raise _bad_spec(spec, "scratch: needs an arch")
    return kind, (arch, opts)
  if kind in ("vipro", *_FILE_LOADERS):
    if not rest:
      raise _bad_spec(spec, f"{kind}: needs an argument")
    return kind, (rest,)
  raise _bad_spec(spec, f"unknown kind {kind!r}")


def load_encoder(spec: str, *, seed: int = 0, allow_torchscript: bool = False, **options: Any):
  """Resolves an encoder spec to a frozen model, its variables and its preprocessing.

  Specs:

  * ``scratch:ARCH[:K=V,...]``: random initialisation from ``PRNGKey(seed)`` of any registered arch
    (``resnet50``, ``vit_base_patch16``, ``clip_rn50``...); optional model keywords, e.g.
    ``scratch:resnet18:width=16,image_size=48`` (``image_size`` sets the preprocessing).
  * ``vipro:DIR``: this project's export (`vipro_jax.train.export`), any method.
  * ``torchvision:ARCH:FILE``: torchvision ResNet state dict. A DETR/MDETR checkpoint
    (``{"model": ...}``, backbone under ``backbone.0.body.``) is recognised by that prefix and only
    its ResNet body is read.
  * ``mocov3:FILE``: moco-v3 ``r-50-*.pth.tar`` (``state_dict`` -> ``module.base_encoder.``;
    projector, momentum encoder and predictor ignored); moco-v3 ViT files load as ViT.
  * ``r3m:FILE``: R3M ``model.pt`` (``{"r3m": ...}`` -> ``module.convnet.``, ResNet-18/34/50).
  * ``mae:FILE`` / ``mvp:FILE``: timm ViT under ``model``; the class token after the final norm.
  * ``clip:FILE``: CLIP ModifiedResNet tower (``visual.*``); the attention-pooled embedding.

  Depth is read from the tensors. A ViT's native resolution is read from its positional table;
  ``image_size=224`` resamples the table instead.

  Args:
    spec: one of the forms above.
    seed: initialisation seed for ``scratch:``.
    allow_torchscript: accept a TorchScript file (it executes code).
    **options: all optional: ``image_size`` (ViT: resample the positional table; Scratch: build
      size), ``global_pool`` ("token"/"avg", ViT), ``pool`` ("attn"/"avg", CLIP), ``dtype``
      (compute dtype of file-loaded models, e.g. ``jnp.bfloat16``; parameters stay float32),
      ``num_classes`` (torchvision only: keep the ``fc`` classifier, the model then returns
      logits). Unknown options raise ``TypeError``.

  Returns:
    ``(model, variables, preprocess)``. A file that does not match its spec raises
    ``CheckpointMismatchError`` naming the missing and unexpected keys; an unknown spec raises
    ``ValueError`` listing the valid forms.
  """
  kind, args = parse_spec(spec)
  unknown = set(options) - {"image_size", "global_pool", "pool", "dtype", "num_classes"}
  if unknown:
    raise TypeError(
      f"load_encoder({spec!r}): unknown options {sorted(unknown)}; "
      f"valid: image_size, global_pool, pool, dtype, num_classes"
    )
  if options.get("num_classes") is not None and kind != "torchvision":
    raise ValueError(
      f"load_encoder({spec!r}): num_classes (a classifier head) is only read from torchvision files"
    )
  if kind == "scratch":
    extra = _parse_model_options(spec, args[1])
    return _scratch(args[0], seed, **{**options, **extra})
  if kind == "vipro":
    if not os.path.isdir(args[0]):
      raise FileNotFoundError(f"encoder spec {spec!r}: {args[0]!r} is not a directory")
    return _vipro(args[0])
  if kind == "torchvision":
    return _torchvision(args[0], args[1], allow_torchscript, **options)
  return _FILE_LOADERS.get(kind)(args[0], allow_torchscript, **options)
