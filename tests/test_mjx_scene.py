"""MJX scene recipes: only the declared contacts collide (MJX's own candidate-pair list is the
reference), visual geoms never do, bad selectors fail naming what exists, every deviation is listed
in docs/protocol.md."""

import os

import mujoco
import pytest

from tests import scene_checks
from vipro_jax.envs.metaworld import core as mw
from vipro_jax.envs.metaworld import scene as mw_scene
from vipro_jax.envs.mjx import scene as mjx_scene

DOCS = os.path.join(os.path.dirname(__file__), "..", "docs", "protocol.md")


@pytest.mark.parametrize("task", mw.TASKS)
def test_metaworld_scene_collides_only_declared_pairs(task):
  stock = mw.build_spec(task)
  stock_model = mw.build_spec(task).compile()
  changes = mjx_scene.apply_recipe(stock, mw_scene.MJX_RECIPES[task])
  scene = mw.build_spec(task, for_mjx=True).compile()
  got = scene_checks.check_only_declared_pairs(
    stock_model, scene, changes, mw_scene.MJX_RECIPES[task], task
  )
  # The stock model is what the native backend and the protocol keep.
  assert stock_model.opt.iterations == 50
  assert len(scene_checks.candidate_pairs(stock_model)) > 2 * len(got)


def test_recipe_errors_name_what_and_where():
  spec = mw.build_spec("drawer-open")
  bad = mjx_scene.SceneRecipe(
    name="metaworld/drawer-open", contacts=(("gripper", "drawer_lnk"),), groups=mw_scene.MJX_GROUPS
  )
  with pytest.raises(ValueError, match=r"drawer_lnk.*drawer_link"):
    mjx_scene.apply_recipe(spec, bad)
  bad = mjx_scene.SceneRecipe(name="x/y", contacts=(("drawer_link/cylindre", "tablelink"),))
  with pytest.raises(ValueError, match=r"cylindre.*capsule"):
    mjx_scene.apply_recipe(spec, bad)
  with pytest.raises(ValueError, match=r"no colliding geom named 'nope'"):
    mjx_scene.apply_recipe(
      spec, mjx_scene.SceneRecipe(name="x/y", contacts=(("geom:nope", "hand"),))
    )
  with pytest.raises(ValueError, match="at least one contact"):
    mjx_scene.SceneRecipe(name="x/y", contacts=())
  with pytest.raises(ValueError, match="cone"):
    mjx_scene.SceneRecipe(name="x/y", contacts=(("a", "b"),), cone="round")
  with pytest.raises(ValueError, match="valid tasks"):
    mjx_scene.recipe_for(mw_scene.MJX_RECIPES, "metaworld", "drawer-close")
  with pytest.raises(ValueError, match="missing"):
    mjx_scene.check_recipes({}, ["drawer-open"], "metaworld")


def test_visual_geoms_cannot_be_selected():
  spec = mw.build_spec("drawer-open")
  # right_l6's neighbours are visual meshes only: a body with no colliding geom is refused.
  visual_only = [
    b.name
    for b in spec.bodies
    if b.name and list(b.geoms) and all(g.contype == 0 and g.conaffinity == 0 for g in b.geoms)
  ]
  assert visual_only
  recipe = mjx_scene.SceneRecipe(name="x/y", contacts=((visual_only[0], "tablelink"),))
  with pytest.raises(ValueError, match="matches no geom that collides"):
    mjx_scene.apply_recipe(spec, recipe)


def test_every_metaworld_deviation_is_listed_in_the_docs():
  with open(DOCS) as f:
    doc = f.read()
  for task, recipe in mw_scene.MJX_RECIPES.items():
    for a, b in recipe.contacts:
      assert f"`{a}` x `{b}`" in doc, (task, a, b)
    assert f"| {task} |" in doc
  for name, members in mw_scene.MJX_GROUPS.items():
    assert f"`{name}`" in doc and all(m in doc for m in members)
  assert mujoco.mjtCone.mjCONE_PYRAMIDAL == mjx_scene.CONES["pyramidal"]
