"""CLIP ModifiedResNet image towers (OpenAI ``visual.*`` / open_clip layout) -> `CLIPModifiedResNet`
and its Flax variables (`load_clip_resnet`).
"""

from __future__ import annotations

import re
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from vipro_jax.convert.checkpoint_io import strip_prefixes
from vipro_jax.convert.common import CheckpointMismatchError, convert_by_rules, flax_leaf_to_torch
from vipro_jax.models.clip_resnet import CLIPModifiedResNet


def clip_visual_state_dict(sd: Mapping[str, Any], where: str = "CLIP") -> dict:
  """The image tower's tensors, keys without ``visual.``.

  Args:
    sd: flat state dict of the whole CLIP model (a ``module.`` prefix is removed and only the
      ``visual.*`` keys are kept) or of the tower alone.
    where: name used in error messages.

  Returns:
    Flat ``{key: tensor}``; a ViT tower (``class_embedding``) is rejected with a clear error.
  """
  sd = strip_prefixes(sd, ("module.",))
  if any(k.startswith("visual.") for k in sd):
    sd = {k[len("visual.") :]: v for k, v in sd.items() if k.startswith("visual.")}
  if "class_embedding" in sd or any(k.startswith("transformer.") for k in sd):
    raise CheckpointMismatchError(
      f"{where}: this is a CLIP ViT image tower (visual.class_embedding / "
      f"visual.transformer.*); only the ModifiedResNet towers (RN50, RN101, ...) are supported"
    )
  return sd


def clip_config_from_state_dict(sd: Mapping[str, Any], where: str = "CLIP") -> dict:
  """Reads the tower's shape from its tensors.

  Args:
    sd: the tower's state dict (`clip_visual_state_dict`).
    where: name used in error messages.

  Returns:
    ``{layers, width, output_dim, heads (width * 32 // 64), image_size (32 * sqrt(len(positional
    embedding) - 1))}``.
  """
  need = ["conv1.weight", "conv3.weight", "attnpool.positional_embedding", "attnpool.c_proj.weight"]
  missing = [k for k in need if k not in sd]
  if missing:
    raise CheckpointMismatchError(where, missing, [k for k in sorted(sd)[:20]])
  layers = []
  for stage in range(1, 5):
    idx = {int(m.group(1)) for k in sd for m in [re.match(rf"layer{stage}\.(\d+)\.", k)] if m}
    if not idx:
      raise CheckpointMismatchError(where, [f"layer{stage}.0.conv1.weight"])
    layers.append(max(idx) + 1)
  width = int(sd["conv3.weight"].shape[0])
  rows = int(sd["attnpool.positional_embedding"].shape[0]) - 1
  spacial = int(round(rows**0.5))
  if spacial * spacial != rows:
    raise CheckpointMismatchError(
      where, shape_errors=[f"attnpool.positional_embedding has {rows} grid rows, not a square"]
    )
  return dict(
    layers=tuple(layers),
    width=width,
    output_dim=int(sd["attnpool.c_proj.weight"].shape[0]),
    heads=width * 32 // 64,
    image_size=32 * spacial,
  )


def load_clip_resnet(
  sd: Mapping[str, Any], pool: str = "attn", dtype: Any = jnp.float32, where: str = "CLIP"
) -> tuple[CLIPModifiedResNet, dict]:
  """Builds the CLIP ResNet of a state dict and converts its tensors.

  Args:
    sd: flat state dict of the whole CLIP model or of its image tower.
    pool: ``"attn"`` (CLIP's image embedding) or ``"avg"``.
    dtype: compute dtype.
    where: name used in error messages.

  Returns:
    ``(model, variables)``.
  """
  sd = clip_visual_state_dict(sd, where)
  cfg = clip_config_from_state_dict(sd, where)
  model = CLIPModifiedResNet(pool="attn", dtype=dtype, **cfg)
  x = jnp.zeros((1, model.image_size, model.image_size, 3), jnp.float32)
  template = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), x))
  variables = convert_by_rules(sd, template, flax_leaf_to_torch, where)
  return model.clone(pool=pool), variables
