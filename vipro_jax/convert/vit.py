"""timm-layout ViT state dicts (MAE, MVP) -> `vipro_jax.models.vit.VisionTransformer` and its
variables (`load_timm_vit`).
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax.convert.checkpoint_io import to_numpy
from vipro_jax.convert.common import CheckpointMismatchError, convert_by_rules, flax_leaf_to_torch
from vipro_jax.models.vit import VIT_VARIANTS, VisionTransformer, resample_pos_embed

VIT_IGNORE = (r"^decoder", r"^mask_token$", r"^head\.", r"^head_dist\.", r".*num_batches_tracked$")


def _vit_rule(path: tuple[str, ...]) -> str:
  if path[1] == "patch_embed":
    return f"patch_embed.proj.{'weight' if path[-1] == 'kernel' else 'bias'}"
  return flax_leaf_to_torch(path)


def vit_config_from_state_dict(sd: Mapping[str, Any], where: str = "timm ViT") -> dict:
  """Infers a timm ViT's shape from its tensors.

  Args:
    sd: flat timm ``VisionTransformer.state_dict()``.
    where: name used in error messages.

  Returns:
    ``{embed_dim, depth, num_heads, patch_size, img_size, mlp_ratio}``; heads from the standard
    variants (head_dim 64, ViT-H 80), img_size the resolution the positional table was trained for.
  """
  need = ["patch_embed.proj.weight", "pos_embed", "cls_token"]
  missing = [k for k in need if k not in sd]
  if missing:
    raise CheckpointMismatchError(where, missing, [k for k in list(sd)[:20] if k not in need])
  w = sd["patch_embed.proj.weight"]
  embed_dim, patch = int(w.shape[0]), int(w.shape[-1])
  depth = 1 + max((int(k.split(".")[1]) for k in sd if k.startswith("blocks.")), default=-1)
  heads = {d: h for d, _, h in VIT_VARIANTS.values()}.get(embed_dim, max(1, embed_dim // 64))
  n = int(sd["pos_embed"].shape[1]) - 1
  grid = int(round(n**0.5))
  if grid * grid != n:
    raise CheckpointMismatchError(
      where, shape_errors=[f"pos_embed has {n} patch rows, not a square grid"]
    )
  mlp_ratio = (
    float(sd["blocks.0.mlp.fc1.weight"].shape[0]) / embed_dim
    if "blocks.0.mlp.fc1.weight" in sd
    else 4.0
  )
  return dict(
    embed_dim=embed_dim,
    depth=depth,
    num_heads=heads,
    patch_size=patch,
    img_size=grid * patch,
    mlp_ratio=mlp_ratio,
  )


def load_timm_vit(
  sd: Mapping[str, Any],
  img_size: int | None = None,
  global_pool: str = "token",
  dtype: Any = jnp.float32,
  where: str = "timm ViT",
) -> tuple[VisionTransformer, dict]:
  """Builds the ViT of a timm state dict and converts its tensors.

  Keys as timm's (``patch_embed.proj.weight``, ``cls_token``, ``pos_embed``,
  ``blocks.{i}.{norm1,attn.qkv,attn.proj,norm2,mlp.fc1,mlp.fc2}.*``, ``norm.*``). The MAE decoder
  (``decoder_*``, ``mask_token``) and classification heads (``head.*``) are ignored; any other
  unknown or missing key is a `CheckpointMismatchError` naming them.

  Args:
    sd: flat timm state dict.
    img_size: run resolution; a different one resamples the positional table bicubically.
    global_pool: ``"token"`` or ``"avg"`` (`VisionTransformer`).
    dtype: compute dtype.
    where: name used in error messages.

  Returns:
    ``(model, variables)``.
  """
  cfg = vit_config_from_state_dict(sd, where)
  native = cfg["img_size"]
  cfg["img_size"] = img_size or native
  model = VisionTransformer(global_pool=global_pool, pos_embed_init="learned", dtype=dtype, **cfg)
  sd = dict(sd)
  if cfg["img_size"] != native:
    sd["pos_embed"] = np.asarray(
      resample_pos_embed(to_numpy(sd["pos_embed"], float32=True), model.grid_size)
    )
  x = jnp.zeros((1, model.img_size, model.img_size, 3), jnp.float32)
  template = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), x))
  variables = convert_by_rules(sd, template, _vit_rule, where, ignore=VIT_IGNORE)
  return model, variables
