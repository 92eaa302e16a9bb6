"""MetaWorld's MJX scene recipes (`MJX_RECIPES`, one `vipro_jax.envs.mjx.scene.SceneRecipe` per
task); `core.build_spec(task, for_mjx=True)` applies them."""

from __future__ import annotations

from vipro_jax.envs.mjx import scene as mjx_scene

# The MJX scenes (docs/protocol.md, MJX backend): the stock model with only the contacts each task
# needs, read off the stock model's contacts along the experts' episodes, and the solver capped
# at 5 / 8 iterations with pyramidal cones (elliptic, the stock cone, where the expert needs it:
# pressing the button with pyramidal cones, it slips off after ~60 solved steps). The native
# backend keeps the stock model.
MJX_GROUPS = {"gripper": ("rightclaw", "rightpad", "leftclaw", "leftpad")}
MJX_CONTACTS = {
  "assembly": (
    ("gripper", "asmbly_peg"),
    ("asmbly_peg", "tablelink"),
    ("gripper", "tablelink"),
  ),
  "bin-picking": (
    ("gripper", "objA"),
    ("objA", "binA"),
    ("objA", "binB"),
  ),
  "button-press-topdown": (
    ("gripper", "button"),
    ("button", "buttonbox"),
    ("gripper", "buttonbox"),
  ),
  "drawer-open": (("gripper", "drawer_link/capsule"),),
  "hammer": (
    ("gripper", "hammer"),
    ("hammer", "nail_link"),
    ("hammerblock", "nail_link"),
    ("hammer", "tablelink"),
  ),
}
MJX_CONES = {"button-press-topdown": "elliptic"}
MJX_RECIPES = {
  task: mjx_scene.SceneRecipe(
    name=f"metaworld/{task}",
    contacts=pairs,
    groups=MJX_GROUPS,
    cone=MJX_CONES.get(task, "pyramidal"),
  )
  for task, pairs in MJX_CONTACTS.items()
}
