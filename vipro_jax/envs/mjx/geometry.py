"""Model adaptation that MJX 3.11 needs, as in-place edits of a `mujoco.MjSpec`: colliding cylinders
-> convex prisms with the same inertia, zero margins on colliding boxes/meshes (`adapt_for_mjx`).
"""

from __future__ import annotations

import mujoco
import numpy as np

PRISM_SIDES = 16


def prism_vertices(radius: float, half_height: float, sides: int = PRISM_SIDES) -> np.ndarray:
  """Vertices of a regular prism inscribed in the cylinder (axis z).

  Args:
    radius: cylinder radius.
    half_height: cylinder half-height.
    sides: N.

  Returns:
    f64[2 * sides, 3].
  """
  if sides < 3:
    raise ValueError(f"a prism needs >= 3 sides, got {sides}")
  ang = 2 * np.pi * np.arange(sides) / sides
  ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)
  top = np.concatenate([ring, np.full((sides, 1), half_height)], axis=1)
  bottom = np.concatenate([ring, np.full((sides, 1), -half_height)], axis=1)
  return np.concatenate([top, bottom])


def _colliding(g) -> bool:
  return int(g.contype) != 0 or int(g.conaffinity) != 0


def cylinders_to_prisms(spec: mujoco.MjSpec, sides: int = PRISM_SIDES) -> int:
  """Colliding cylinders -> convex prism meshes, body inertia kept.

  Each colliding cylinder geom becomes an N-gon prism of its radius and half-height in the same
  frame, and the owning bodies' inertia is pinned to the unmodified model's (MJX has no
  cylinder-box or cylinder-mesh collisions; mesh-box and mesh-mesh are supported). Visual
  cylinders (contype = conaffinity = 0) are left as they are.

  Args:
    spec: edited in place.
    sides: N.

  Returns:
    How many geoms changed.
  """
  cyl = [g for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_CYLINDER and _colliding(g)]
  if not cyl:
    return 0
  # The unmodified model's inertia of each affected body (a mesh's computed inertia differs
  # slightly from the cylinder's), compiled from a copy so `spec` is untouched until now.
  ref = spec.copy().compile()
  bodies = {}
  for k, g in enumerate(cyl):
    body = g.parent
    bodies[body.name] = body
    name = f"mjx_prism_{k}_{g.name or 'geom'}"
    spec.add_mesh(name=name, uservert=prism_vertices(g.size[0], g.size[1], sides).ravel().tolist())
    g.type = mujoco.mjtGeom.mjGEOM_MESH
    g.meshname = name
  for name, body in bodies.items():
    bid = ref.body(name).id
    body.explicitinertial = True
    body.mass = float(ref.body_mass[bid])
    body.ipos = ref.body_ipos[bid].tolist()
    body.iquat = ref.body_iquat[bid].tolist()
    body.inertia = ref.body_inertia[bid].tolist()
  return len(cyl)


def zero_convex_margins(spec: mujoco.MjSpec) -> int:
  """Margin 0 on every colliding box / mesh geom (MJX rejects a margin on box-mesh pairs).

  Args:
    spec: edited in place.

  Returns:
    How many geoms changed.
  """
  n = 0
  for g in spec.geoms:
    convex = g.type in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH)
    if convex and _colliding(g) and g.margin > 0:
      g.margin = 0.0
      n += 1
  return n


def adapt_for_mjx(spec: mujoco.MjSpec, sides: int = PRISM_SIDES) -> dict[str, int]:
  """Applies the MJX adaptation in place (the margins only when a prism was made).

  Args:
    spec: edited in place.
    sides: prism sides.

  Returns:
    ``{"prisms": n, "margins_zeroed": n}``.
  """
  prisms = cylinders_to_prisms(spec, sides)
  margins = zero_convex_margins(spec) if prisms else 0
  return {"prisms": prisms, "margins_zeroed": margins}
