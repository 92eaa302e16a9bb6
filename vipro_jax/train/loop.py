"""The generic training loop every pre-training method runs through: `train(make_method, config,
workdir)` validates, builds the method (its settings bound), initialises or resumes, steps,
checkpoints and exports the encoder.
"""

from __future__ import annotations

import inspect
import itertools
import json
import logging
import os
import sys
import time
from typing import Iterable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm.auto import tqdm

from vipro_jax import atomic_io, cli, config_guard, results
from vipro_jax.train import sharding as sh
from vipro_jax.train.checkpoint import Checkpointer
from vipro_jax.train.export import save_encoder
from vipro_jax.train.metrics import MetricWriter, read_metrics

log = logging.getLogger(__name__)

REQUIRED_KEYS = ("seed", "batch_size", "num_steps")
# Inputs a run reads from disk: a value set for one of them must exist.
PATH_KEYS = ("data.data_dir", "data.pseudo_labels", "vipro.init_from")

ConfigError = config_guard.ConfigError
ConfigMismatchError = config_guard.ConfigMismatchError


class NonFiniteLossError(FloatingPointError):
  pass


class TrainInterrupted(cli.Interrupted):
  """Ctrl-C during `train`, after any checkpoint write under way finished.

  Attributes: ``step`` (the last finished step), ``num_steps``, ``checkpoint_step`` (the newest
  complete checkpoint, None when there is none) and ``workdir``.
  """

  def __init__(self, step: int, num_steps: int, checkpoint_step: int | None, workdir: str):
    kept = (
      f"checkpoint step {checkpoint_step} in {os.path.join(workdir, 'checkpoints')} is kept"
      if checkpoint_step
      else "no checkpoint was written yet"
    )
    super().__init__(f"interrupted after step {step} of {num_steps}; {kept}")
    self.step, self.num_steps, self.checkpoint_step, self.workdir = (
      step,
      num_steps,
      checkpoint_step,
      workdir,
    )

  def what_to_run(self, command: str) -> str:
    """What to do next, for the line a Ctrl-C ends with.

    Args:
      command: the command that started the run (`cli.resume_command`).

    Returns:
      ``to resume: COMMAND`` when a checkpoint is kept, else ``to start again: COMMAND`` (the
      same command: nothing was saved to resume from).
    """
    return f"{'to resume' if self.checkpoint_step else 'to start again'}: {command}"


def validate_config(config: ml_collections.ConfigDict, num_devices: int | None = None) -> None:
  """Fail before any work on a missing key or a value that cannot work.

  Args:
    config: the resolved config.
    num_devices: devices the batch is split over (default ``jax.device_count()``).

  Returns:
    None; raises ``ConfigError`` naming the key.
  """
  for k in REQUIRED_KEYS:
    if k not in config:
      raise ConfigError(f"config is missing required key {k!r}")
  num_devices = jax.device_count() if num_devices is None else num_devices
  if not isinstance(config.batch_size, int) or config.batch_size <= 0:
    raise ConfigError(f"config.batch_size must be a positive int, got {config.batch_size!r}")
  if config.batch_size % num_devices:
    raise ConfigError(
      f"config.batch_size={config.batch_size} is not divisible by the {num_devices} devices of the mesh"
    )
  if config.batch_size % jax.process_count():
    raise ConfigError(
      f"config.batch_size={config.batch_size} is not divisible by {jax.process_count()} processes"
    )
  if not isinstance(config.num_steps, int) or config.num_steps <= 0:
    raise ConfigError(f"config.num_steps must be a positive int, got {config.num_steps!r}")
  for k in ("log_every", "checkpoint_every", "keep_checkpoints"):
    if k in config and (not isinstance(config[k], int) or config[k] <= 0):
      raise ConfigError(f"config.{k} must be a positive int, got {config[k]!r}")


def latest_checkpoint_step(directory: str) -> int | None:
  """The newest complete checkpoint step under ``directory``, creating nothing.

  Args:
    directory: a checkpoint directory (may not exist).

  Returns:
    The step, or None when there is none.
  """
  if not os.path.isdir(directory):
    return None
  probe = Checkpointer(directory)
  try:
    return probe.latest_step()
  finally:
    probe.close()


def drop_metrics_after(workdir: str, step: int) -> int:
  """Remove the ``metrics.jsonl`` rows past ``step`` (logged by a run that died before its next
  checkpoint: the resumed run logs those steps again).

  Args:
    workdir: the run directory.
    step: the step resumed from.

  Returns:
    How many rows were removed.
  """
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return 0
  with open(path) as f:
    lines = [s for s in f if s.strip()]
  keep = [s for s in lines if json.loads(s).get("step", 0) <= step]
  if len(keep) < len(lines):
    atomic_io.write_text(path, "".join(keep))
  return len(lines) - len(keep)


def save_config(config: ml_collections.ConfigDict, workdir: str) -> str:
  """Writes the resolved config to ``workdir/config.json`` (atomically).

  Args:
    config: the config.
    workdir: the run directory (created if missing).

  Returns:
    The file's path.
  """
  os.makedirs(workdir, exist_ok=True)
  path = os.path.join(workdir, "config.json")
  atomic_io.write_text(path, config.to_json_best_effort(indent=2, sort_keys=True))
  return path


def _make_data(method, start_step: int):
  fn = method.make_data
  params = inspect.signature(fn).parameters
  kwargs = dict(process_index=jax.process_index(), process_count=jax.process_count())
  if "start_step" in params:
    return fn(start_step=start_step, **kwargs)
  it = fn(**kwargs)
  # A data source that cannot seek: skip to the resumed position (costly, but exact).
  return itertools.islice(it, start_step, None)


def make_train_step(method, mesh):
  """``jit(method.train_step)`` with the state replicated and the batch sharded on ``data``.

  The method's settings are bound when it is built, so the jitted function takes arrays and
  pytrees only: it compiles once per method and state structure, whatever the batches.

  Args:
    method: a built method (the contract is in `train`).
    mesh: the device mesh.

  Returns:
    ``step(state, batch) -> (state, metrics, finite)``; ``finite`` says whether every metric is
    finite, computed on device so that the host only syncs at logging and checkpoint steps. The
    state is donated.
  """

  def step(state, batch):
    state, metrics = method.train_step(state, batch)
    finite = jnp.all(
      jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree_util.tree_leaves(metrics)])
    )
    return state, metrics, finite

  repl, data = sh.replicated(mesh), sh.data_sharding(mesh)
  return jax.jit(
    step, in_shardings=(repl, data), out_shardings=(repl, repl, repl), donate_argnums=(0,)
  )


def init_state(method, config, batch, mesh):
  """``method.init`` from ``PRNGKey(config.seed)``, replicated on ``mesh``.

  Args:
    method: a built method.
    config: its config (``seed``).
    batch: a first batch (for shapes).
    mesh: the device mesh.

  Returns:
    The replicated train state.
  """
  rng = jax.random.PRNGKey(config.seed)
  state = method.init(rng, batch)
  return sh.replicate(state, mesh)


def export_preprocess(config) -> dict | None:
  """The evaluation transform matching the training resolution: the protocol's resize 256 /
  crop 224 scaled to the crop the encoder was trained on (``config.aug.out_size``).

  Args:
    config: the resolved config.

  Returns:
    The `Preprocess` fields to export, or None without ``config.aug.out_size``.
  """
  if "aug" not in config or "out_size" not in config.aug:
    return None
  size = int(config.aug.out_size)
  return {
    "image_size": size,
    "resize_size": int(round(size * 256 / 224)),
    "mean": [0.485, 0.456, 0.406],
    "std": [0.229, 0.224, 0.225],
    "value_range": 255.0,
  }


def describe_setting(config) -> str:
  """The choices that decide which config keys a run reads (for error messages).

  Args:
    config: the config.

  Returns:
    E.g. ``"this run (method 'mocov3', data.source='records', model.arch='resnet50')"``.
  """
  parts = [f"method {config.get('method', '')!r}"]
  for sec, key in (("data", "source"), ("model", "arch"), ("optim", "name")):
    if sec in config and key in config[sec]:
      parts.append(f"{sec}.{key}={config[sec][key]!r}")
  return "this run (" + ", ".join(parts) + ")"


def train(
  make_method,
  config: ml_collections.ConfigDict,
  workdir: str,
  *,
  mesh=None,
  progress: bool = True,
  stop_after: int | None = None,
  overrides: Iterable[str] = (),
  allow_config_change: Iterable[str] = (),
) -> dict[str, float]:
  """Run (or resume) the method ``make_method(config)`` for ``config.num_steps`` steps in
  ``workdir``.

  1. Resolves the config (``make_method.resolve_config``: epochs -> steps), validates it
     (`validate_config`), builds the method (``make_method(config)``: every setting it uses is
     read here, once) and checks the first batch (``method.validate``) before any work; refuses
     to resume a workdir whose ``config.json`` differs from the config unless every difference
     is allowed (``config_guard.check_resume``: a new ``num_steps``, log or checkpoint
     cadence, recorded in ``workdir/config_changes.jsonl``); refuses command-line ``overrides``
     that the run does not read (the config is seen through a ``config_guard.ReadRecorder`` while
     the method is built and its data, first batch's checks and ``init`` read it) and input paths
     that do not exist; then writes the resolved config to ``workdir/config.json``.
  2. Builds the mesh (all devices, ``data`` axis), restores the latest checkpoint of ``workdir``
     or initialises with ``method.init``, and places the state replicated.
  3. Steps ``jax.jit(method.train_step)`` (`make_train_step`) over batches sharded on ``data``
     (multi-host: each process feeds its own slice), logging metrics to JSON lines and TensorBoard.
  4. Checkpoints atomically every ``config.checkpoint_every`` steps and at the end (keeping the
     last ``config.keep_checkpoints``), only after checking that every loss since the last check
     was finite; a NaN/Inf stops the run with `NonFiniteLossError` naming the step and metric, and
     the last good checkpoint stays.
  5. Exports the encoder alone to ``workdir/encoder`` (`vipro_jax.train.export`).

  Resuming from step S first drops the ``metrics.jsonl`` rows past S, and is exact: the step's
  randomness is ``fold_in(state.rng, step)`` and the data iterator is rebuilt at ``start_step``,
  so N steps, stop, resume and N more give the same parameters as 2N steps straight.

  Method contract (`vipro_jax.methods.common.Method` is the base that implements the shared
  parts): ``make_method(config)`` builds an object with

  * ``init(rng, example_batch)`` -> the train state;
  * ``train_step(state, batch)`` -> ``(state, metrics)``, a function of arrays and pytrees only
    (the settings are bound at build time; it is jitted as it is);
  * ``make_data(*, start_step, process_index, process_count)`` -> batch iterator;
  * ``validate(batch)``: raises on a batch the method cannot use (a config it cannot use raises
    when the method is built);
  * ``encoder(state)`` -> ``(arch, model_kwargs, variables)``, the encoder to export;

  and ``make_method.resolve_config(config)`` (optional) resolves the config before the build
  (``common.Method``'s: ``config.epochs`` -> steps).

  Args:
    make_method: ``config -> method`` (a `vipro_jax.methods.get` class) implementing the contract
      above.
    config: the resolved config.
    workdir: run directory (checkpoints, metrics, config, encoder); resumed when it has a
      checkpoint.
    mesh: device mesh (default: every device on a ``data`` axis).
    progress: show a progress bar.
    stop_after: end after that many steps of this call, with a checkpoint (tests of resuming).
    overrides: dotted keys the user set on the command line; one the run does not read, or an
      input path (``PATH_KEYS``) that does not exist, is a ``ConfigError`` before any work.
    allow_config_change: keys that may differ from ``workdir/config.json`` on resume (each one of
      ``config_guard.SAFE_CHANGES``); any other difference is a ``ConfigMismatchError``.

  Returns:
    The last logged metrics with ``step``.
  """
  mesh = sh.make_mesh() if mesh is None else mesh
  overrides = tuple(overrides)
  # With overrides to check, the setup reads the config through a recorder: what the trainer, the
  # data, the batch checks, init and a trace of one step read is what this run uses.
  cfg = config_guard.ReadRecorder(config) if overrides else config
  flat = config_guard.flatten(config)
  config_guard.check_paths(flat, [k for k in PATH_KEYS if k in set(overrides)])
  resolve = getattr(make_method, "resolve_config", None)
  if resolve is not None:  # e.g. epochs -> steps from the dataset's manifest
    config = resolve(cfg)
    cfg = config_guard.ReadRecorder(config, reads=cfg.reads) if overrides else config
  validate_config(cfg, num_devices=mesh.devices.size)
  ckpt_dir = os.path.join(workdir, "checkpoints")
  resume_step = latest_checkpoint_step(ckpt_dir)
  start_step = resume_step or 0
  changes = config_guard.check_resume(
    config, workdir, allow=allow_config_change, resume_step=resume_step, write=False
  )
  where = {"step": start_step, "ckpt": None}  # what a Ctrl-C reports
  try:
    final = _run(
      make_method,
      config,
      cfg,
      workdir,
      mesh,
      where,
      overrides=overrides,
      flat=flat,
      changes=changes,
      resume_step=resume_step,
      start_step=start_step,
      stop_after=stop_after,
      progress=progress,
    )
  except KeyboardInterrupt as e:
    ckpt = where["ckpt"]
    if ckpt is not None:  # a save under way finishes (or is dropped whole) before the report
      with cli.deferred_sigint(reraise=False):
        ckpt.close()
    kept = latest_checkpoint_step(ckpt_dir)
    raise TrainInterrupted(where["step"], cfg.num_steps, kept, workdir) from e
  return final


def _run(
  make_method,
  config,
  cfg,
  workdir,
  mesh,
  where,
  *,
  overrides,
  flat,
  changes,
  resume_step,
  start_step,
  stop_after,
  progress,
):
  # `train`'s steps 2-5, after its checks; `where` tracks the last finished step and the
  # checkpointer for the Ctrl-C report.
  ckpt_dir = os.path.join(workdir, "checkpoints")
  num_steps = cfg.num_steps
  log_every = cfg.get("log_every", 10)
  ckpt_every = cfg.get("checkpoint_every", 1000)
  desc = f"train {cfg.get('method', '')}".strip()

  method = make_method(cfg)  # reads every setting it uses, once
  data = _make_data(method, start_step)
  first = next(iter(data))
  method.validate(first)
  data = itertools.chain([first], data)

  state = init_state(method, cfg, first, mesh)
  if overrides:
    export_preprocess(cfg)
    config_guard.check_unread(overrides, cfg.reads, describe_setting(config))
    config_guard.check_paths(flat, [k for k in PATH_KEYS if k in cfg.reads])
  if jax.process_index() == 0:
    if changes:  # every check passed: log the allowed change, then the new config replaces it
      config_guard.record_change(workdir, changes, resume_step)
      log.warning("resuming %s with changed config: %s", workdir, changes)
    save_config(config, workdir)
  ckpt = Checkpointer(ckpt_dir, keep=cfg.get("keep_checkpoints", 3))
  where["ckpt"] = ckpt
  if start_step:
    state = ckpt.restore(start_step, like=state)
    if jax.process_index() == 0:  # a result line the user reads, whatever the log level
      tqdm.write(f"resumed from step {start_step} in {workdir}", file=sys.stderr)
  step_fn = make_train_step(method, mesh)

  if jax.process_index() == 0:
    drop_metrics_after(workdir, start_step)
  writer = MetricWriter(workdir) if jax.process_index() == 0 else None
  last_metrics: dict[str, float] = {}
  pending_finite = []
  end = num_steps if stop_after is None else min(num_steps, start_step + stop_after)
  bar = tqdm(
    total=num_steps,
    initial=start_step,
    desc=desc,
    disable=not progress or jax.process_index() != 0,
    dynamic_ncols=True,
    unit="step",
  )
  # The rate counts from the end of the first step: that one includes the compile.
  t0, n0 = None, start_step + 1

  def check_finite(step_now, metrics):
    ok = all(bool(f) for f in jax.device_get(pending_finite))
    pending_finite.clear()
    if not ok:
      host = jax.device_get(metrics)
      bad = [k for k, v in host.items() if not np.all(np.isfinite(v))]
      raise NonFiniteLossError(
        f"non-finite metric at or before step {step_now} (last step's non-finite: {bad or 'an earlier step'}); "
        f"the last good checkpoint is step {ckpt.latest_step()} in {ckpt.directory}"
      )

  try:
    for step in range(start_step, end):
      batch = sh.shard_batch(next(data), mesh)
      state, metrics, finite = step_fn(state, batch)
      pending_finite.append(finite)
      done = step + 1
      where["step"] = done
      if t0 is None:
        jax.block_until_ready(finite)
        t0 = time.time()
      is_log = done % log_every == 0 or done == end
      is_ckpt = done % ckpt_every == 0 or done == end
      if is_log or is_ckpt:
        check_finite(done, metrics)
      if is_log:
        host = {k: float(v) for k, v in jax.device_get(metrics).items()}
        if done > n0:
          host["images_per_sec"] = (done - n0) * config.batch_size / max(time.time() - t0, 1e-9)
        last_metrics = host
        if writer:
          writer.write(done, host)
        bar.set_postfix({k: f"{v:.4g}" for k, v in list(host.items())[:3]}, refresh=False)
      if is_ckpt:
        with cli.deferred_sigint():  # a Ctrl-C mid-write would leave orbax's threads half-done
          ckpt.save(done, state)
      bar.update(1)
    ckpt.wait()
  finally:
    bar.close()
    if writer:
      writer.close()
  if end == num_steps and jax.process_index() == 0:
    arch, model_kwargs, variables = method.encoder(state)
    meta = {
      "method": config.get("method", ""),
      "steps": num_steps,
      "workdir": os.path.abspath(workdir),
    }
    pre = export_preprocess(config)
    if pre:
      meta["preprocess"] = pre
    save_encoder(os.path.join(workdir, "encoder"), arch, model_kwargs, variables, meta=meta)
  ckpt.close()
  final_path = os.path.join(workdir, "final_metrics.json")
  if end == start_step and os.path.exists(final_path):
    # Nothing ran (a finished run started again): the numbers of the run that did stay.
    return results.read(final_path, results.PretrainResult).metrics_row()
  if not last_metrics:  # nothing logged by this call: the last row logged so far
    rows = [r for r in read_metrics(workdir) if r.get("step", 0) <= end]
    last_metrics = {
      k: v for k, v in (rows[-1] if rows else {}).items() if k not in ("step", "time")
    }
  final = results.PretrainResult(step=int(end), metrics=dict(last_metrics))
  if jax.process_index() == 0:
    results.write(final_path, final)
  return final.metrics_row()
