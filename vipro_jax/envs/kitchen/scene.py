"""The kitchen's MJX scene: the recipes (`MJX_RECIPES`, one `vipro_jax.envs.mjx.scene.SceneRecipe`
per task) and the geometry edits MJX needs (`adapt_geometry_for_mjx`, applied on both backends by
default); `core.KitchenTask` applies them."""

from __future__ import annotations

import mujoco
import numpy as np

from vipro_jax.envs.mjx import scene as mjx_scene

# The MJX scenes (docs/protocol.md, MJX scenes): the stock (adapted) model with only the contacts
# each task needs, read off the stock model's contacts along the expert's episodes
# (experiments/investigations/kitchen_mjx_contacts.py), and the solver capped. Every task keeps the
# kettle standing on the oven (it is a free body: without that contact it falls for the whole
# episode and its qpos / qvel, part of the state, run away). Dropped: the arm links' meshes, the
# neighbouring knob and door the fingers brush, and every other body. The native backend keeps
# the stock model unless ``KitchenTask(task, for_mjx=True)``.
MJX_GROUPS = {"fingers": ("panda0_leftfinger", "panda0_rightfinger")}
MJX_KETTLE = ("kettleroot/box", "ovenroot/box")
MJX_CONTACTS = {
  "knob1_on": (("fingers", "knob 1/box"), MJX_KETTLE),
  "light_on": (("fingers", "lightswitchroot"), MJX_KETTLE),
  "sdoor_open": (("fingers", "slidelink/capsule"), MJX_KETTLE),
  "ldoor_open": (("fingers", "hingeleftdoor/capsule"), MJX_KETTLE),
  "micro_open": (("fingers", "microdoorroot/capsule"), MJX_KETTLE),
}
# task -> (iterations, ls_iterations, cone) where the default fails the expert; 5 / 8 / pyramidal
# keeps every task's success (docs/protocol.md, the table of kitchen scenes).
MJX_SOLVER: dict[str, tuple[int, int, str]] = {}
MJX_SOLVER_DEFAULT = (5, 8, "pyramidal")
MJX_RECIPES = {
  task: mjx_scene.SceneRecipe(
    name=f"kitchen/{task}",
    contacts=pairs,
    groups=MJX_GROUPS,
    iterations=MJX_SOLVER.get(task, MJX_SOLVER_DEFAULT)[0],
    ls_iterations=MJX_SOLVER.get(task, MJX_SOLVER_DEFAULT)[1],
    cone=MJX_SOLVER.get(task, MJX_SOLVER_DEFAULT)[2],
  )
  for task, pairs in MJX_CONTACTS.items()
}


def adapt_geometry_for_mjx(spec: mujoco.MjSpec) -> dict[str, int]:
  """Edits `spec` in place so MJX 3.11 can collide it (applied on both backends by default).

  Every collidable cylinder with half-height h >= radius r becomes a capsule of radius r and
  half-length h - r (same axial extent); every collidable flat cylinder (h < r) becomes a box with
  half-sizes (0.886 r, 0.886 r, h) (same face area and thickness); every geom's ``margin`` and
  ``gap`` are set to 0. Visual-only geoms (contype = conaffinity = 0) keep their type.

  Args:
    spec: the kitchen `mujoco.MjSpec`, edited in place.

  Returns:
    Counts ``{"cylinder_to_capsule", "cylinder_to_box", "margin_gap_zeroed"}``.
  """
  counts = {"cylinder_to_capsule": 0, "cylinder_to_box": 0, "margin_gap_zeroed": 0}
  for g in spec.geoms:
    collidable = g.contype != 0 or g.conaffinity != 0
    if collidable and g.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
      r, h = float(g.size[0]), float(g.size[1])
      if h >= r:
        g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        g.size = [r, max(h - r, 1e-4), 0.0]
        counts["cylinder_to_capsule"] += 1
      else:
        half = r * np.sqrt(np.pi) / 2.0  # square of the disc's area
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [half, half, h]
        counts["cylinder_to_box"] += 1
    if g.margin != 0.0 or g.gap != 0.0:
      counts["margin_gap_zeroed"] += 1
    g.margin = 0.0
    g.gap = 0.0
  return counts
