"""A smoke run must be able to succeed: the scripted expert, run through the evaluation's own
rollout code (`rollout.run_episodes` at the horizon a cell of the config uses), succeeds in every
task of the tiny BC config, so a tiny cell's 0.0 means the pipeline, not the episode cap."""

import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import eval_bc
from vipro_jax import protocol
from vipro_jax.envs import experts
from vipro_jax.evaluation import cells, rollout


def _tasks(config):
  for suite, s in config.suites.items():
    for task in s.tasks:
      yield suite, task, s.cameras[0]


@pytest.mark.parametrize("suite, task, camera", list(_tasks(eval_bc.get_config("tiny"))))
def test_the_expert_succeeds_within_the_tiny_horizon(suite, task, camera):
  config = eval_bc.get_config("tiny")
  config.eval.pipeline = False  # one env group: one expert drives it
  cell = protocol.Cell("bc", "expert", suite, task, camera, 5, config.seeds[0])
  envs = cells.make_env_groups(cell, config, 2, render=False)
  try:
    expert = experts.make_expert(suite, task, envs[0])
    calls = []

    def actor(obs, slot_cell, key):
      if not calls:  # the round's reset observation
        expert.reset(obs)
      calls.append(1)
      return {"action": jnp.asarray(expert(obs))}

    horizon = cells._horizon(envs, config)  # what the tiny cell's evaluation runs
    seeds = rollout.rollout_seeds(cell.seed, 0, 2)
    res = rollout.run_episodes(envs, actor, seeds, horizon=horizon)
  finally:
    for e in envs:
      e.close()
  assert np.all(res.success), (suite, task, horizon, res.success, res.lengths)
