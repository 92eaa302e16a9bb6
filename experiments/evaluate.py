r"""Evaluate frozen encoders by policy learning (the paper's protocol, docs/protocol.md).

  python -m experiments.evaluate --config=experiments/configs/eval_bc.py:paper \
      --encoder=vipro:runs/vipro/encoder --label=vipro --workdir=runs/eval [--shard=0/4]
  python -m experiments.evaluate --config=experiments/configs/eval_bc.py:official \
      --config.official="IN-sup=/ckpt/resnet50.pth,MoCo-v3=/ckpt/r-50-1000ep.pth.tar" --workdir=runs/eval
  python -m experiments.evaluate --config=experiments/configs/eval_bc.py:state --workdir=runs/state
  python -m experiments.evaluate --config=experiments/configs/eval_offline.py \
      --config.demo_dir=DEMOS --config.datasets=SUITE/TASK --encoder=SPEC --workdir=runs/offline

One JSON per cell (suite x task x camera x seed x demos; the offline config scores BC by
held-out action error on recorded demos instead of rollouts, docs/offline_evaluation.md) under
WORKDIR/results/, written atomically; cells already there are skipped, so a killed run resumes
and shards (``--shard=i/n``, or SLURM array variables) split the sweep without overlap. A
finished cell whose recorded settings differ from this run's config stops the sweep, naming the cells and keys (``--recompute_changed`` reruns
them); so does a result file that does not read (not JSON, another schema version:
``--recompute_unreadable`` renames it to ``<cell>.json.unreadable`` and reruns its cell); a ``--config.KEY`` this sweep does not read (e.g. ``--config.encoder_seed`` without a
``scratch:`` encoder) or a ``demo_dir`` that does not exist is an error. Demo features are cached under
WORKDIR/features (or ``--config.feature_cache_dir``). Then: ``python -m experiments.tables
--results=WORKDIR``. ``--save_policy`` also writes each BC cell's best policy beside its JSON
(``<cell>.policy.msgpack``; run it with ``python -m experiments.run_policy``).
``--workers=N --threads_per_worker=T`` runs N cells at once, each process pinned to its own T
cores; ``--dry_run`` prints the cells, frames and estimated wall time and runs nothing.
At the end it
prints one line per setting of the shard's finished cells: the mean over seeds with its 95 %
interval. Every check (config values, encoder files, demo sets) runs before anything is written;
Ctrl-C ends with the number of finished cells kept and the command to resume.
"""

from __future__ import annotations

import os

from absl import flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
  "config", None, "Eval config, FILE.py:VARIANT.", lock_config=True
)
_ENCODER = flags.DEFINE_string(
  "encoder",
  None,
  "Encoder spec (scratch:ARCH, vipro:DIR, torchvision:ARCH:FILE, "
  "mocov3:FILE, r3m:FILE, mae:FILE, mvp:FILE, clip:FILE) or 'state'.",
)
_LABEL = flags.DEFINE_string(
  "label", None, "Row label of this encoder in the tables (default: from the spec)."
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Results directory.")
_SHARD = flags.DEFINE_string(
  "shard", None, "i/n: run shard i of n (default: SLURM array variables, else all)."
)
_RECOMPUTE = flags.DEFINE_bool(
  "recompute_changed",
  False,
  "Rerun finished cells whose recorded settings differ from this run's config (the old results "
  "are kept as <cell>.json.replaced).",
)
_RECOMPUTE_UNREADABLE = flags.DEFINE_bool(
  "recompute_unreadable",
  False,
  "Rerun cells whose result file does not read (not JSON, another schema version, a missing "
  "field); each such file is kept, renamed to <cell>.json.unreadable. Without it such a file "
  "stops the sweep, named.",
)
_SAVE_POLICY = flags.DEFINE_bool(
  "save_policy",
  False,
  "BC: also write each cell's policy at its best evaluation point beside its result JSON "
  "(<cell>.policy.msgpack: head, encoder weights, preprocessing, cameras, action bounds; "
  "load it with vipro_jax.deploy.Policy.load).",
)
_NO_PROGRESS = flags.DEFINE_bool("no_progress", False, "Disable progress bars.")
_WORKERS = flags.DEFINE_integer(
  "workers",
  1,
  "Cells run at once on this host, each in its own process pinned to its own cores "
  "(vipro_jax.evaluation.parallel); 1: in this process.",
)
_THREADS = flags.DEFINE_integer(
  "threads_per_worker", 0, "Cores per worker (0: this process's cores / --workers)."
)
_DRY_RUN = flags.DEFINE_bool(
  "dry_run",
  False,
  "Print the cells, frames and estimated wall time on this host (from a short calibration run; "
  "vipro_jax.evaluation.estimate) and run nothing.",
)
_CALIBRATE_S = flags.DEFINE_float("calibrate_seconds", 30.0, "--dry_run: calibration budget.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  from vipro_jax import cli, verbosity

  verbosity.quiet()
  del argv
  from vipro_jax import protocol
  from vipro_jax.evaluation import sweep

  config = _CONFIG.value
  if os.path.exists(_WORKDIR.value) and not os.path.isdir(_WORKDIR.value):
    raise NotADirectoryError(f"--workdir={_WORKDIR.value!r} exists and is not a directory")
  shard = protocol.parse_shard(_SHARD.value)
  sweep.check_values(config)
  encoders = sweep.resolve_encoders(config, _ENCODER.value, _LABEL.value)
  sweep.check_overrides(
    config,
    encoders,
    config_flags.get_override_values(flags.FLAGS["config"]),
    explicit_encoders=bool(_ENCODER.value or config.get("encoders") or config.get("official")),
  )
  logging.info("encoders: %s; shard %d/%d", encoders, *shard)
  kw = dict(
    shard=shard,
    progress=not _NO_PROGRESS.value,
    recompute_changed=_RECOMPUTE.value,
    save_policy=_SAVE_POLICY.value,
    recompute_unreadable=_RECOMPUTE_UNREADABLE.value,
  )
  if _DRY_RUN.value:
    from vipro_jax.evaluation import estimate

    est = estimate.estimate_sweep(
      config,
      encoders,
      _WORKDIR.value,
      shard=shard,
      workers=_WORKERS.value,
      threads_per_worker=_THREADS.value,
      budget_s=_CALIBRATE_S.value,
    )
    print(estimate.format_estimate(est))
    return
  groups = sweep.plan(config, encoders, shard)
  try:
    if _WORKERS.value > 1 or _THREADS.value:
      from vipro_jax.evaluation import parallel

      counts = parallel.run_parallel(
        config, encoders, _WORKDIR.value, _WORKERS.value, _THREADS.value, **kw
      )
    else:
      counts = sweep.run_sweep(config, encoders, _WORKDIR.value, **kw)
  except KeyboardInterrupt as e:
    msg = sweep.interrupted_message(_WORKDIR.value, groups, cli.resume_command())
    raise cli.Interrupted(msg) from e
  logging.info("done: %s", counts)
  print(f"cells: {counts['total']} in shard, {counts['skipped']} already done, {counts['ran']} run")
  table = sweep.cells_table(sweep.finished(_WORKDIR.value, groups))
  if table:  # mean over seeds [95 % interval]; experiments.tables makes the paper's tables
    print(table)


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(main)
