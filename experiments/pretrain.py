"""Pre-train an encoder with any method: ``python -m experiments.pretrain --config=FILE:VARIANT --workdir=DIR``.

The config file's ``get_config(variant)`` names the method (``config.method`` ->
``vipro_jax.methods.get(config.method)``, built by the loop from the resolved config); flags
override single values (``--config.batch_size=8``; a key the config lacks is an error, and so
is a key this run does not read, e.g. ``--config.data.data_dir`` with ``data.source=synthetic``,
or an input path that does not exist). The resolved config is
written to ``DIR/config.json``; re-running with the same ``--workdir`` resumes from the last
checkpoint, under the same config only: ``--allow_config_change=num_steps,log_every`` lets those
keys differ (the change is logged in ``DIR/config_changes.jsonl``, the old config kept in
``DIR/config_history/``). Multi-host: start one process per host as
your cluster does (SLURM, a TPU pod, or ``JAX_COORDINATOR_ADDRESS``/``--num_processes``/
``--process_id``); ``jax.distributed.initialize()`` is then called before anything touches a device.
"""

from __future__ import annotations

import json
import os
import sys

from absl import flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
  "config", None, "Experiment config file, FILE.py:VARIANT.", lock_config=True
)
_WORKDIR = flags.DEFINE_string(
  "workdir", None, "Directory for checkpoints, metrics, the resolved config and the encoder."
)
_COORD = flags.DEFINE_string(
  "coordinator_address", None, "Multi-host: address of process 0 (host:port)."
)
_NPROC = flags.DEFINE_integer("num_processes", None, "Multi-host: number of processes.")
_PID = flags.DEFINE_integer("process_id", None, "Multi-host: this process's index.")
_ALLOW_CHANGE = flags.DEFINE_list(
  "allow_config_change",
  [],
  "Keys that may differ from WORKDIR/config.json when resuming (num_steps, log_every, "
  "checkpoint_every, keep_checkpoints, data.num_workers).",
)
_NO_PROGRESS = flags.DEFINE_bool("no_progress", False, "Disable the progress bar (log files).")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  """Pre-trains the ``--config`` method (``config.method``) with checkpoints in ``--workdir``.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import cli, methods, verbosity

  verbosity.quiet()
  del argv
  config = _CONFIG.value
  # Checks that need no jax: a failing run leaves nothing behind (the loop checks the rest
  # before it creates --workdir).
  if "method" not in config:
    raise ValueError("the config must name its method (config.method)")
  if os.path.exists(_WORKDIR.value) and not os.path.isdir(_WORKDIR.value):
    raise NotADirectoryError(f"--workdir={_WORKDIR.value!r} exists and is not a directory")
  import jax

  from vipro_jax.train import loop, sharding

  if _COORD.value:
    sharding.initialize_distributed(_COORD.value, _NPROC.value, _PID.value)
  else:
    sharding.maybe_initialize_distributed()
  make_method = methods.get(config.method)  # ValueError naming the valid methods
  if jax.process_index() == 0:  # a result line, whatever the log level
    print(
      f"method {config.method}, {jax.device_count()} devices over {jax.process_count()} processes",
      file=sys.stderr,
      flush=True,
    )
  overrides = config_flags.get_override_values(flags.FLAGS["config"])
  try:
    final = loop.train(
      make_method,
      config,
      _WORKDIR.value,
      progress=not _NO_PROGRESS.value,
      overrides=list(overrides),
      allow_config_change=_ALLOW_CHANGE.value,
    )
  except loop.TrainInterrupted as e:
    raise cli.Interrupted(f"pretrain: {e.message}; {e.what_to_run(cli.resume_command())}") from e
  print(
    "final metrics: "
    + json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in final.items()})
  )


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(main)
