"""brax PPO on MJX (state observation): ``python -m experiments.train_ppo_mjx --config=experiments/configs/ppo_mjx.py:tiny|cpu|paper --workdir=DIR``.

Flags override config values (``--config.task=hammer``, ``--config.ppo.num_envs=2048``). Writes
DIR/config.json, DIR/progress.jsonl, DIR/checkpoints/ and DIR/results/<cell>.json, which
``python -m experiments.tables --results=DIR`` lists in its own "PPO_MJX" column
(vipro_jax/policies/brax_ppo.py).
"""

from __future__ import annotations

import json

from absl import flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
  "config", None, "experiments/configs/ppo_mjx.py:VARIANT", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Output directory.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  """Trains and evaluates brax PPO on MJX (``--config``, ``--workdir``); prints a JSON summary.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  from vipro_jax.envs import suites
  from vipro_jax.envs.mjx import compile as mjx_compile

  config = _CONFIG.value
  # The cheap checks before any compile or output: the task, the settings the env reads.
  suites.check_task(str(config.suite), str(config.task))
  mjx_compile.check_mode(str(config.compile_mode))
  # brax jits the trainer itself: the MJX compile options go in through XLA_FLAGS, set before
  # the first compile (this process compiles MJX programs and small MLPs only).
  settings = mjx_compile.configure_process(
    str(config.compile_mode), None if config.compilation_cache else ""
  )
  print(f"[ppo_mjx] {settings}", flush=True)
  from vipro_jax.policies import brax_ppo

  result = brax_ppo.train_and_evaluate(config, _WORKDIR.value)
  summary = {k: result[k] for k in ("cell", "best_success", "final_success", "wall_s")}
  print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(main)
