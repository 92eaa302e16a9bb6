"""Variants of a MetaWorld task's MJX scene that put back one stock setting each, or try one of
mujoco_playground's ("noeulerdamp": implicit joint damping off), as `VARIANTS` and
`patch_variant`, shared by the investigations that measure them (no flags defined here).
"""

from __future__ import annotations

import dataclasses

VARIANTS = (
  "scene",
  "stock",
  "iters50",
  "elliptic",
  "condim3",
  "arm_meshes",
  "all_colliders",
  "noeulerdamp",
)


def patch_variant(task: str, variant: str) -> None:
  """Makes `metaworld.build_spec(task, for_mjx=True)` build the variant (in this process).

  Args:
    task: the MetaWorld task.
    variant: one of `VARIANTS`.
  """
  import mujoco  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs.metaworld import core as mw  # pylint: disable=import-outside-toplevel
  from vipro_jax.envs.metaworld import scene as mw_scene  # pylint: disable=import-outside-toplevel
  from vipro_jax.envs.mjx import geometry as mjx_geometry  # pylint: disable=import-outside-toplevel

  if variant not in VARIANTS:
    raise ValueError(f"unknown variant {variant!r}; valid: {list(VARIANTS)}")
  recipe = mw_scene.MJX_RECIPES[task]
  original = mw.build_spec

  def build(t, for_mjx=False):
    if not for_mjx or t != task or variant == "scene":
      return original(t, for_mjx)
    spec = original(t, False)
    if variant == "stock":
      mjx_geometry.adapt_for_mjx(spec)
      return spec
    r = recipe
    if variant == "iters50":
      r = dataclasses.replace(recipe, iterations=50, ls_iterations=50)
    elif variant == "elliptic":
      r = dataclasses.replace(recipe, cone="elliptic")
    elif variant == "arm_meshes":
      r = dataclasses.replace(
        recipe, contacts=recipe.contacts + (("right_l6", "tablelink"), ("right_hand", "tablelink"))
      )
    if variant == "all_colliders":
      mjx_geometry.adapt_for_mjx(spec)
      spec.option.iterations, spec.option.ls_iterations = recipe.iterations, recipe.ls_iterations
      spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
      return spec
    from vipro_jax.envs.mjx import scene as mjx_scene  # pylint: disable=import-outside-toplevel

    mjx_scene.apply_recipe(spec, r)
    if variant == "noeulerdamp":
      spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    if variant == "condim3":
      for g in spec.geoms:
        if g.contype or g.conaffinity:
          g.condim = 3
    mjx_geometry.adapt_for_mjx(spec)
    return spec

  mw.build_spec = build
  mw._patched_class.cache_clear()  # pylint: disable=protected-access
