"""MJX scenes: a stock model made a fast MJX scene by one declared recipe (`SceneRecipe`): only the
declared contact groups collide (contype / conaffinity bit classes), the solver is capped, and
`apply_recipe(spec, recipe)` edits the `mujoco.MjSpec` in place and returns every change it made.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Mapping

import mujoco

CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
GEOM_TYPES = {
  mujoco.mjtGeom(v).name[len("mjGEOM_") :].lower(): int(v)
  for v in (
    mujoco.mjtGeom.mjGEOM_PLANE,
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    mujoco.mjtGeom.mjGEOM_CYLINDER,
    mujoco.mjtGeom.mjGEOM_BOX,
    mujoco.mjtGeom.mjGEOM_MESH,
  )
}
# contype / conaffinity are 32-bit masks: one bit per declared contact pair.
MAX_CONTACT_PAIRS = 31


@dataclasses.dataclass(frozen=True)
class SceneRecipe:
  """How one task's MJX scene differs from its stock model.

  Attributes:
    name: "suite/task", used in errors and in the change list.
    contacts: the only contacts the scene keeps, as (selector, selector) pairs; a selector is a
      group name of `groups`, a body name (every geom of it that collides in the stock model),
      ``BODY/TYPE`` (those of one geom type: box, capsule, mesh, ...) or ``geom:NAME``.
    groups: named selector lists shared by a suite (e.g. ``gripper``: the four finger geoms).
    iterations, ls_iterations: the solver's caps (stock MetaWorld: 50 / 50).
    cone: "pyramidal" or "elliptic" friction cones.
  """

  name: str
  contacts: tuple[tuple[str, str], ...]
  groups: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
  iterations: int = 5
  ls_iterations: int = 8
  cone: str = "pyramidal"

  def __post_init__(self):
    if not self.contacts:
      raise ValueError(f"MJX scene {self.name}: a recipe needs at least one contact pair")
    if len(self.contacts) > MAX_CONTACT_PAIRS:
      raise ValueError(
        f"MJX scene {self.name}: {len(self.contacts)} contact pairs, at most "
        f"{MAX_CONTACT_PAIRS} (one contype bit each)"
      )
    if self.cone not in CONES:
      raise ValueError(f"MJX scene {self.name}: cone {self.cone!r}; valid: {sorted(CONES)}")
    if self.iterations < 1 or self.ls_iterations < 1:
      raise ValueError(
        f"MJX scene {self.name}: iterations and ls_iterations must be >= 1, got "
        f"{self.iterations}, {self.ls_iterations}"
      )


def _colliding(g) -> bool:
  return int(g.contype) != 0 or int(g.conaffinity) != 0


def geom_label(g) -> str:
  """A readable name of a spec geom: its name, else ``BODY/TYPE#k`` (k-th geom of the body).

  Args:
    g: a `mujoco.MjsGeom`.

  Returns:
    The label.
  """
  if g.name:
    return g.name
  body = g.parent
  k = list(body.geoms).index(g)
  return f"{body.name}/{mujoco.mjtGeom(g.type).name[len('mjGEOM_') :].lower()}#{k}"


def select(spec: mujoco.MjSpec, selector: str, recipe: SceneRecipe) -> list:
  """The stock-colliding geoms a selector names (group names expanded).

  Args:
    spec: the stock model's spec (before any recipe edit).
    selector: see `SceneRecipe.contacts`.
    recipe: supplies the groups and names the scene in errors.

  Returns:
    The `mujoco.MjsGeom`s, in spec order; ValueError naming the selector and what exists when it
    matches nothing.
  """
  if selector in recipe.groups:
    out = []
    for sub in recipe.groups[selector]:
      out += [g for g in select(spec, sub, recipe) if g not in out]
    return out
  geoms = [g for g in spec.geoms if _colliding(g)]
  if selector.startswith("geom:"):
    name = selector[len("geom:") :]
    found = [g for g in geoms if g.name == name]
    if not found:
      raise ValueError(
        f"MJX scene {recipe.name}: no colliding geom named {name!r}; colliding named geoms: "
        f"{sorted(g.name for g in geoms if g.name)}"
      )
    return found
  body, _, kind = selector.partition("/")
  if kind and kind not in GEOM_TYPES:
    raise ValueError(
      f"MJX scene {recipe.name}: selector {selector!r} names geom type {kind!r}; valid: "
      f"{sorted(GEOM_TYPES)}"
    )
  found = [
    g for g in geoms if g.parent.name == body and (not kind or int(g.type) == GEOM_TYPES[kind])
  ]
  if not found:
    bodies = sorted({g.parent.name for g in geoms})
    raise ValueError(
      f"MJX scene {recipe.name}: selector {selector!r} matches no geom that collides in the "
      f"stock model; groups: {sorted(recipe.groups)}; bodies with colliding geoms: {bodies}"
    )
  return found


def apply_recipe(spec: mujoco.MjSpec, recipe: SceneRecipe) -> dict[str, object]:
  """Edits `spec` in place into the recipe's MJX scene.

  Every geom stops colliding, then declared pair i sets bit i of its first side's contype and of
  its second side's conaffinity, so exactly the declared (first, second) geom pairs pass MuJoCo's
  contype/conaffinity test, with the stock geoms' own friction, condim, solref and solimp (an
  explicit ``<pair>`` would replace those). The solver caps and cone are set. Geometry, masses,
  joints and visuals are untouched.

  Args:
    spec: the stock model's `mujoco.MjSpec`.
    recipe: the scene's recipe.

  Returns:
    The change list: ``{"contacts": [{"first", "second": selectors, "first_ids", "second_ids":
    geom ids (spec order = compiled order), "first_geoms", "second_geoms": labels}],
    "non_colliding": [labels of geoms that collided in the stock model and no longer do],
    "option": {field: (stock, scene)}}``.
  """
  # MjsGeom wrappers are new objects on each access; they hash and compare by the element.
  order = {g: i for i, g in enumerate(spec.geoms)}
  sides = [(select(spec, a, recipe), select(spec, b, recipe)) for a, b in recipe.contacts]
  before = [g for g in spec.geoms if _colliding(g)]
  contacts = [
    {
      "first": a,
      "second": b,
      "first_ids": [order[g] for g in first],
      "second_ids": [order[g] for g in second],
      "first_geoms": [geom_label(g) for g in first],
      "second_geoms": [geom_label(g) for g in second],
    }
    for (a, b), (first, second) in zip(recipe.contacts, sides)
  ]
  for g in spec.geoms:
    g.contype = 0
    g.conaffinity = 0
  for bit, (first, second) in enumerate(sides):
    for g in first:
      g.contype = int(g.contype) | (1 << bit)
    for g in second:
      g.conaffinity = int(g.conaffinity) | (1 << bit)
  option = {
    "iterations": (int(spec.option.iterations), recipe.iterations),
    "ls_iterations": (int(spec.option.ls_iterations), recipe.ls_iterations),
    "cone": (mujoco.mjtCone(spec.option.cone).name[len("mjCONE_") :].lower(), recipe.cone),
  }
  spec.option.iterations = recipe.iterations
  spec.option.ls_iterations = recipe.ls_iterations
  spec.option.cone = CONES[recipe.cone]
  return {
    "contacts": contacts,
    "non_colliding": [geom_label(g) for g in before if not _colliding(g)],
    "option": option,
  }


def check_recipes(recipes: Mapping[str, SceneRecipe], tasks: Iterable[str], suite: str) -> None:
  """Every task has a recipe and every recipe a task.

  Args:
    recipes: task -> recipe.
    tasks: the suite's tasks.
    suite: names the suite in the error.
  """
  tasks = tuple(tasks)
  missing = [t for t in tasks if t not in recipes]
  extra = [t for t in recipes if t not in tasks]
  if missing or extra:
    raise ValueError(f"{suite}: MJX scene recipes missing for {missing}, unknown tasks {extra}")


def recipe_for(recipes: Mapping[str, SceneRecipe], suite: str, task: str) -> SceneRecipe:
  """The recipe of one task.

  Args:
    recipes: task -> recipe.
    suite: names the suite in the error.
    task: the task.

  Returns:
    The recipe; ValueError listing the valid tasks for an unknown one.
  """
  if task not in recipes:
    raise ValueError(f"{suite}: no MJX scene for task {task!r}; valid tasks: {sorted(recipes)}")
  return recipes[task]


def describe(changes: dict, recipe: SceneRecipe) -> list[str]:
  """The change list as lines for docs and logs.

  Args:
    changes: what `apply_recipe` returned.
    recipe: its recipe.

  Returns:
    One line per contact pair, one for the removed colliders, one per option.
  """
  lines = [f"{recipe.name}:"]
  for c in changes["contacts"]:
    lines.append(
      f"  collides: {c['first']} x {c['second']} ({len(c['first_ids'])} x "
      f"{len(c['second_ids'])} geoms)"
    )
  lines.append(f"  no longer collide: {len(changes['non_colliding'])} stock colliders")
  for k, (old, new) in changes["option"].items():
    lines.append(f"  opt.{k}: {old} -> {new}")
  return lines
