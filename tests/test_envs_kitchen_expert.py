"""Scripted kitchen expert (vipro_jax.envs.kitchen.expert): it solves its tasks from fixed seeds
(native MuJoCo, no rendering; a 50-step episode = 2000 mj_steps), is deterministic, and its
actions are valid for KitchenTask.set_action. The success rates over 50 starts are measured by
``python -m vipro_jax.envs.kitchen.expert --task=all --episodes=50`` (BUILD_NOTES.md)."""

import dataclasses

import mujoco
import numpy as np
import pytest

from vipro_jax.envs.kitchen import core as K
from vipro_jax.envs.kitchen import expert as E

# tasks the expert solves at >= 90 % over 50 starts, with two seeds each
SOLVED = [
  ("light_on", 1),
  ("light_on", 2),
  ("sdoor_open", 0),
  ("sdoor_open", 1),
  ("ldoor_open", 0),
  ("ldoor_open", 1),
  ("knob1_on", 1),
  ("knob1_on", 2),
  ("micro_open", 2),
  ("micro_open", 4),
]


@pytest.fixture(scope="module")
def models():
  return {}


def _model(models, task):
  if task not in models:
    core = K.KitchenTask(task)
    model = core.build_spec().compile()
    models[task] = (core, model, mujoco.MjData(model))
  return models[task]


@pytest.mark.parametrize("task,seed", SOLVED)
def test_expert_solves(task, seed, models):
  core, model, data = _model(models, task)
  success, solved, q = E.run_episode(task, seed, core, model, data)
  assert success, (task, seed, q, solved.sum())
  goal = K.TASK_SPECS[task].goal
  assert abs(q - goal) <= 0.15 * core.tracked_range[core.task_index]


def test_expert_actions_valid_and_deterministic(models):
  core, model, data = _model(models, "light_on")
  runs = []
  for _ in range(2):
    core.reset(model, data, 5)
    ex = E.make_kitchen_expert("light_on")
    ex.reset(model, data, 5)
    acts = []
    for _ in range(8):
      a = ex.act(model, data)
      assert a.shape == (9,) and a.dtype == np.float32
      assert np.all(np.abs(a) <= 1.0)
      core.set_action(model, data, a)
      mujoco.mj_step(model, data, nstep=core.frame_skip)
      acts.append(a)
    runs.append(np.stack(acts))
  np.testing.assert_array_equal(runs[0], runs[1])


def test_microwave_planner_replays_its_simulated_episode(models):
  # seed 4 (desk far left) fails with the base Stage alone; the planner picks a variant whose
  # simulated episode succeeds, and the real episode from the same state then succeeds the same
  core, model, data = _model(models, "micro_open")
  base = E.KitchenExpert("micro_open", plan=False)
  ok_base, _, q_base = E.run_episode("micro_open", 4, core, model, data, base)
  assert not ok_base
  planner = E.make_kitchen_expert("micro_open")
  ok, solved, q = E.run_episode("micro_open", 4, core, model, data, planner)
  assert ok and planner.chosen_variant > 0
  stage = dataclasses.replace(
    E.PLANS["micro_open"], **E.VARIANTS["micro_open"][planner.chosen_variant]
  )
  ok2, solved2, q2 = E.run_episode(
    "micro_open", 4, core, model, data, E.KitchenExpert("micro_open", plan=False, stage=stage)
  )
  assert ok2 and q2 == q
  np.testing.assert_array_equal(solved, solved2)


def test_microwave_start_pose_is_clear_of_the_kitchen(models):
  core, model, data = _model(models, "micro_open")
  for seed in range(10):
    core.reset(model, data, seed)
    np.testing.assert_allclose(
      data.qpos[:7], K.START_ARM_QPOS_BY_TASK["micro_open"], atol=K.ROBOT_JOINT_NOISE + 1e-9
    )
    robot = [
      c
      for c in data.contact[: data.ncon]
      if "panda"
      in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[c.geom1]) or "")
      + (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[c.geom2]) or "")
    ]
    assert not robot, seed


def test_expert_errors():
  with pytest.raises(ValueError, match="valid tasks"):
    E.make_kitchen_expert("open_fridge")
