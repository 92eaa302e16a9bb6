"""Shared checks of the MJX scene tests: a scene against its stock model, with MJX's own
candidate-pair list (`collision_driver.geom_pairs`) as the reference."""

from mujoco.mjx._src import collision_driver

from vipro_jax.envs.mjx import scene as mjx_scene


def candidate_pairs(model) -> set:
  """The geom pairs MJX will test, from MJX's own broadphase-free list.

  Args:
    model: a compiled `mujoco.MjModel`.

  Returns:
    ``{(g1, g2)}`` with g1 < g2.
  """
  return {tuple(sorted((int(a), int(b)))) for a, b, _ in collision_driver.geom_pairs(model)}


def check_only_declared_pairs(stock_model, scene, changes: dict, recipe, where: str) -> set:
  """Asserts that the scene collides only the recipe's pairs, each of them live, no visual geom,
  with the recipe's solver and cone; the stock model unchanged in geom count.

  Args:
    stock_model: the stock model, compiled.
    scene: the MJX scene, compiled.
    changes: what `mjx_scene.apply_recipe` returned on the stock spec.
    recipe: the scene's `SceneRecipe`.
    where: names the task in assertion messages.

  Returns:
    The scene's candidate pairs.
  """
  assert scene.ngeom == stock_model.ngeom, where  # geom ids are the stock model's
  declared = {
    tuple(sorted((a, b)))
    for c in changes["contacts"]
    for a in c["first_ids"]
    for b in c["second_ids"]
  }
  got = candidate_pairs(scene)
  assert got <= declared, (where, got - declared)
  for c in changes["contacts"]:  # no declared contact is dead (filtered away by body rules)
    pairs = {tuple(sorted((a, b))) for a in c["first_ids"] for b in c["second_ids"]}
    assert pairs & got, (where, c["first"], c["second"])
  visual = {
    g
    for g in range(stock_model.ngeom)
    if stock_model.geom_contype[g] == 0 and stock_model.geom_conaffinity[g] == 0
  }
  assert visual and not {g for pair in got for g in pair} & visual, where
  assert scene.opt.iterations == recipe.iterations, where
  assert scene.opt.ls_iterations == recipe.ls_iterations, where
  assert scene.opt.cone == mjx_scene.CONES[recipe.cone], where
  return got
