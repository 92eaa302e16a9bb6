"""Encoders and heads. ``get_model(arch, **kwargs)`` builds any encoder of ``MODELS`` by name.

``MODELS`` maps each architecture to its family builder ``"module:fn"`` (``fn(arch, **kwargs)``),
imported on first use so that importing vipro_jax.models stays cheap.
"""

from __future__ import annotations

from vipro_jax.models.resnet import RESNET_ARCHS, ResNet, resnet
from vipro_jax.registry import Registry

_VIT_ARCHS = (
  "vit_tiny_patch16",
  "vit_small_patch16",
  "vit_base_patch16",
  "vit_large_patch16",
  "vit_huge_patch14",
)
_CLIP_ARCHS = ("clip_rn50", "clip_rn101", "clip_rn50x4")

MODELS = Registry(
  "encoder arch",
  {
    **{a: "vipro_jax.models.resnet:resnet" for a in RESNET_ARCHS},
    **{a: "vipro_jax.models.vit:vit" for a in _VIT_ARCHS},
    **{a: "vipro_jax.models.clip_resnet:clip_resnet" for a in _CLIP_ARCHS},
  },
)


def get_model(arch: str, **kwargs):
  """Builds an encoder by name.

  Args:
    arch: a name of ``MODELS`` (``resnet18|34|50|101``, ``vit_small|base|large_patch16``,
      ``clip_rn50``, ...).
    **kwargs: passed to the family's builder (e.g. ``num_classes``, ``width``, ``img_size``).

  Returns:
    The Flax module. ValueError listing the valid names for an unknown arch.
  """
  return MODELS.get(arch)(arch, **kwargs)


def list_models() -> list[str]:
  """Every registered architecture, sorted.

  Returns:
    The names.
  """
  return MODELS.names()


__all__ = ["MODELS", "ResNet", "resnet", "get_model", "list_models"]
