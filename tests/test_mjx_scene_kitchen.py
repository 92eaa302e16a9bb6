"""Kitchen MJX scenes: only the declared contacts collide (MJX's own candidate-pair list is the
reference), visual geoms never do, the scene reaches both backends through ``for_mjx``, the
kitchen expert still succeeds on it natively, every deviation is listed in docs/protocol.md."""

import os

import mujoco
import numpy as np
import pytest

from tests import scene_checks
from vipro_jax.envs.kitchen import core as K
from vipro_jax.envs.kitchen import expert as kitchen_expert
from vipro_jax.envs.kitchen import scene as kitchen_scene
from vipro_jax.envs.mjx import scene as mjx_scene

DOCS = os.path.join(os.path.dirname(__file__), "..", "docs", "protocol.md")
SEEDS = range(20)


@pytest.mark.parametrize("task", K.TASKS)
def test_kitchen_scene_collides_only_declared_pairs(task):
  stock_spec = K.KitchenTask(task).build_spec()
  stock_model = K.KitchenTask(task).build_spec().compile()
  changes = mjx_scene.apply_recipe(stock_spec, kitchen_scene.MJX_RECIPES[task])
  scene = K.KitchenTask(task, for_mjx=True).build_spec().compile()
  got = scene_checks.check_only_declared_pairs(
    stock_model, scene, changes, kitchen_scene.MJX_RECIPES[task], task
  )
  visual = [g for g in range(stock_model.ngeom) if not stock_model.geom_contype[g]]
  assert len(visual) > 100  # the kitchen's look: most of its geoms
  # no arm mesh collides in any scene
  assert all(scene.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH for pair in got for g in pair)
  # The stock model is what the native backend and the protocol keep.
  assert stock_model.opt.iterations == 100
  assert len(scene_checks.candidate_pairs(stock_model)) > 20 * len(got)


def test_scene_reaches_both_backends():
  import vipro_jax.envs as E
  from vipro_jax.envs.kitchen import jax_core as kitchen_jax

  core = K.KitchenTask("light_on", for_mjx=True)
  assert (
    core.build_spec().compile().opt.iterations == kitchen_scene.MJX_RECIPES["light_on"].iterations
  )
  assert core.build_spec(for_mjx=False).compile().opt.iterations == 100
  assert K.KitchenTask("light_on").build_spec().compile().opt.iterations == 100
  nat = E.make("kitchen", "light_on", num_envs=1, render=False, core_kwargs={"for_mjx": True})
  assert nat.model.opt.iterations == kitchen_scene.MJX_RECIPES["light_on"].iterations
  nat.close()
  nat = E.make("kitchen", "light_on", num_envs=1, render=False)
  assert nat.model.opt.iterations == 100  # the native default stays the stock model
  nat.close()
  jt = kitchen_jax.KitchenJaxTask("light_on")
  assert scene_checks.candidate_pairs(jt.mj_model()) == scene_checks.candidate_pairs(
    core.build_spec().compile()
  )
  with pytest.raises(ValueError, match="adapted geometry"):
    K.KitchenTask("light_on", adapt_geometry=False, for_mjx=True)


def test_recipe_errors_name_what_and_where():
  spec = K.KitchenTask("knob1_on").build_spec()
  bad = mjx_scene.SceneRecipe(
    name="kitchen/knob1_on", contacts=(("fingers", "knob1"),), groups=kitchen_scene.MJX_GROUPS
  )
  with pytest.raises(ValueError, match=r"knob1.*knob 1"):
    mjx_scene.apply_recipe(spec, bad)
  with pytest.raises(ValueError, match="valid tasks"):
    mjx_scene.recipe_for(kitchen_scene.MJX_RECIPES, "kitchen", "kettle_move")
  # the desk's look is visual only: it cannot be selected
  bad = mjx_scene.SceneRecipe(
    name="kitchen/x", contacts=(("fingers", "desk"),), groups=kitchen_scene.MJX_GROUPS
  )
  with pytest.raises(ValueError, match="matches no geom that collides"):
    mjx_scene.apply_recipe(spec, bad)


def test_every_kitchen_deviation_is_listed_in_the_docs():
  with open(DOCS) as f:
    doc = f.read()
  section = doc[doc.index("## MJX scenes") :]
  section = section[: section.index("\n## ", 1)]
  for task, recipe in kitchen_scene.MJX_RECIPES.items():
    row = next((line for line in section.splitlines() if line.startswith(f"| {task} |")), None)
    assert row is not None, task
    for a, b in recipe.contacts:
      assert f"`{a}` x `{b}`" in row, (task, a, b)
    assert f"{recipe.iterations} / {recipe.ls_iterations}" in row and recipe.cone in row, row
  for name, members in kitchen_scene.MJX_GROUPS.items():
    assert f"`{name}`" in section and all(m in section for m in members)


def _episode(task, seed, for_mjx, steps=K.HORIZON):
  core = K.KitchenTask(task, for_mjx=for_mjx)
  model = core.build_spec().compile()
  data = mujoco.MjData(model)
  expert = kitchen_expert.make_kitchen_expert(task)
  core.reset(model, data, seed)
  expert.reset(model, data, seed)
  qpos, solved = [], []
  for _ in range(steps):
    core.set_action(model, data, expert.act(model, data))
    mujoco.mj_step(model, data, nstep=core.frame_skip)
    qpos.append(data.qpos.copy())
    solved.append(core.solved(model, data))
  return np.array(qpos), core.episode_success(solved)


def test_expert_on_scene_short():
  """The arm's free-space reach is the stock model's; one whole episode succeeds on the scene."""
  q_stock, _ = _episode("sdoor_open", 0, False, steps=8)
  q_scene, _ = _episode("sdoor_open", 0, True, steps=8)
  np.testing.assert_allclose(q_scene[:, :9], q_stock[:, :9], atol=1e-4)
  _, ok = _episode("light_on", 1, True)
  assert ok


@pytest.mark.slow
@pytest.mark.parametrize("task", K.TASKS)
def test_expert_succeeds_on_scene(task):
  """The kitchen expert natively on the MJX scene: >= 0.9 of its stock-model rate, 20 seeds."""
  rates = {}
  for for_mjx in (False, True):
    core = K.KitchenTask(task, for_mjx=for_mjx)
    model = core.build_spec().compile()
    data = mujoco.MjData(model)
    expert = kitchen_expert.make_kitchen_expert(task)
    ok = [kitchen_expert.run_episode(task, s, core, model, data, expert)[0] for s in SEEDS]
    rates[for_mjx] = float(np.mean(ok))
  print(
    f"kitchen {task} expert success over {len(SEEDS)} seeds: stock {rates[False]:.2f}, "
    f"scene {rates[True]:.2f}"
  )
  assert rates[True] >= 0.9 * rates[False], rates


@pytest.mark.slow
@pytest.mark.parametrize("task", K.TASKS)
def test_mjx_replays_the_expert_on_the_scene(task):
  """20 seeds: the kitchen expert's native actions on the scene, replayed open loop on MJX, keep
  the final success flags and track the native rewards (Pearson r >= 0.98)."""
  from experiments.investigations import mjx_scene_parity

  res = mjx_scene_parity.task_parity("kitchen", task, 20)
  assert res["scene_over_stock"] >= 0.9, res
  assert res["final_flags_equal"] >= 0.9, res
  assert res["reward_r_pooled"] >= 0.98, res
