"""A resumable, shardable sweep over protocol cells (used by ``experiments.evaluate``):
`run_sweep` writes one result JSON per finished cell under ``workdir`` and skips cells already done.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import platform
import time
from typing import Callable, Sequence

import numpy as np
from absl import logging

from vipro_jax import config_guard, envs, protocol
from vipro_jax import results as results_lib
from vipro_jax.deploy import policy_file
from vipro_jax.evaluation.intervals import pooled_wilson, t_interval

# Keys that change how fast a cell runs or where its inputs are cached, not what it computes
# (float rounding at most): nothing in the config tells them apart, so they are listed. Like the
# embedding batch size, the forward changes features by float rounding only; each result names
# the one it ran (``encoder_forward``). The keys that choose which cells run are derived
# (`not_cell_settings`).
RUN_KNOBS = (
  "variant",
  "feature_cache_dir",
  "embed_batch_size",
  "encoder_forward",
  "eval.workers",
  "allow_torchscript",
)
# Keys the plan reads that also change what a cell computes: they stay cell settings (the demo
# sets an offline plan looks up are the cell's data; seeds trained in one vmap share their
# evaluation envs).
PLAN_READS_THAT_COUNT = ("demo_dir", "vmap_seeds")


class CellSettingsError(ValueError):
  pass


def derive_label(spec: str) -> str:
  """A row label for an encoder spec given without ``--label``.

  Args:
    spec: an encoder spec or ``"state"``.

  Returns:
    ``"<kind>-<basename of its last argument>"`` (e.g. ``mocov3-r-50.pth.tar``), or the kind.
  """
  if spec == "state":
    return "state"
  kind, _, rest = spec.partition(":")
  base = os.path.basename(os.path.normpath(rest.split(":")[-1])) if rest else ""
  return f"{kind}-{base}" if base else kind


def _pairs(text: str, what: str) -> list[tuple[str, str]]:
  out = []
  for item in [s for s in str(text).split(",") if s.strip()]:
    if "=" not in item:
      raise ValueError(f"{what}: {item!r} is not LABEL=VALUE")
    k, v = item.split("=", 1)
    out.append((k.strip(), v.strip()))
  return out


def resolve_encoders(
  config, encoder: str | None = None, label: str | None = None
) -> list[tuple[str, str]]:
  """The (label, spec) pairs to evaluate, checked before any work.

  Args:
    config: the sweep config; ``config.encoders`` (``"LABEL=SPEC,..."``) and, for the ``official``
      variant, ``config.official`` (``"ROW=PATH,..."`` -> that Table VI row's spec via
      `vipro_jax.convert.official_spec`) add rows; ``use_state`` alone gives ``("state", "state")``.
    encoder: ``--encoder=SPEC`` (one row).
    label: ``--label`` for it (default `derive_label`).

  Returns:
    ``[(label, spec)]``; raises ValueError on no encoder, duplicate labels, an unparsable spec or
    a missing file.
  """
  from vipro_jax import convert

  pairs: list[tuple[str, str]] = []
  if encoder:
    pairs.append((label or derive_label(encoder), encoder))
  if config.get("encoders"):
    pairs += _pairs(config.encoders, "config.encoders")
  if config.get("official"):
    for row, path in _pairs(config.official, "config.official"):
      pairs.append((row, convert.official_spec(row, path)))
  if config.get("use_state") and not pairs:
    pairs.append(("state", "state"))
  if not pairs:
    raise ValueError(
      "no encoder to evaluate: pass --encoder=SPEC (forms: "
      f"{', '.join(convert.SPEC_FORMS)}, or 'state'), config.encoders or config.official"
    )
  labels = [p[0] for p in pairs]
  if len(set(labels)) != len(labels):
    raise ValueError(f"duplicate encoder labels {labels}")
  for lab, spec in pairs:  # fail before any work on a spec that cannot parse or a missing file
    if spec == "state":
      continue
    kind, args = convert.parse_spec(spec)
    path = args[-1]
    if kind != "scratch" and not os.path.exists(path):
      raise ValueError(f"encoder {lab!r}: spec {spec!r} does not resolve: {path!r} does not exist")
  return pairs


def resolve_suites(config) -> dict[str, dict]:
  """The suites, tasks and cameras a sweep covers.

  Args:
    config: the sweep config (``suites``, optional ``only_suites`` / ``only_tasks``, comma lists;
      empty task or camera lists mean every one of the suite).

  Returns:
    ``{suite: {"tasks": [...], "cameras": [...]}}``; raises ValueError on a name that matches
    nothing.
  """
  out = {}
  only_suites = [x for x in str(config.get("only_suites", "") or "").split(",") if x]
  only_tasks = [x for x in str(config.get("only_tasks", "") or "").split(",") if x]
  # A name that matches nothing would silently shrink the sweep: refuse it.
  unknown = [x for x in only_suites if x not in config.suites]
  if unknown:
    raise ValueError(
      f"config.only_suites: {unknown} not among the config's suites {list(config.suites)}"
    )
  listed = {t for spec in config.suites.values() for t in (list(spec.tasks) or [])}
  if only_tasks and any(not list(spec.tasks) for spec in config.suites.values()):
    for suite, spec in config.suites.items():
      if not list(spec.tasks):
        listed |= set(envs.list_tasks(suite))
  unknown = [x for x in only_tasks if x not in listed]
  if unknown:
    raise ValueError(f"config.only_tasks: {unknown} not among the config's tasks {sorted(listed)}")
  for suite, spec in config.suites.items():
    if only_suites and suite not in only_suites:
      continue
    tasks = list(spec.tasks) or list(envs.list_tasks(suite))
    if only_tasks:
      tasks = [t for t in tasks if t in only_tasks]
      if not tasks:
        continue
    for t in tasks:
      envs.check_task(suite, t)
    cams = list(spec.cameras) or list(envs.list_cameras(suite))
    envs.check_cameras(suite, cams)
    out[suite] = {"tasks": tasks, "cameras": cams}
  return out


class DefaultGroupRunner:
  """BC groups (one vmap per group), PPO cells or offline BC groups (no env); envs are kept
  across groups of one task."""

  def __init__(self, progress: bool = False, save_policy: bool = False):
    from vipro_jax.evaluation import cells as cells_lib

    self.progress = progress
    self.save_policy = save_policy
    self.pool = cells_lib.EnvPool()

  def __call__(self, cells, bundle, config, cache):
    from vipro_jax.evaluation import cells as cells_lib

    if config.method == "offline":
      from vipro_jax.evaluation import offline

      return offline.run_offline_group(cells, bundle, config, cache, progress=self.progress)
    if config.method == "bc":
      return cells_lib.run_bc_group(
        cells,
        bundle,
        config,
        cache,
        progress=self.progress,
        env_pool=self.pool,
        save_policy=self.save_policy,
      )
    return [cells_lib.run_ppo_cell(c, bundle, config, cache, progress=self.progress) for c in cells]

  def close(self):
    """Closes the env pool."""
    self.pool.close()


def _versions() -> dict:
  import jax

  v = {"python": platform.python_version(), "jax": jax.__version__, "host": platform.node()}
  for mod in ("flax", "optax", "mujoco", "metaworld"):
    try:
      v[mod] = __import__(mod).__version__
    except Exception:  # noqa: BLE001  (optional packages)
      pass
  return v


def not_cell_settings(config, encoders: Sequence[tuple[str, str]]) -> frozenset[str]:
  """The keys that may differ between runs over one results directory: `RUN_KNOBS` and every key
  that chooses which cells run, i.e. what `plan` and `resolve_encoders` read (each cell records
  its own suite, task, camera, demos and seed), less `PLAN_READS_THAT_COUNT`.

  Args:
    config: the sweep config.
    encoders: ``[(label, spec)]``.

  Returns:
    Dotted keys; a key under one of them (``suites.metaworld.tasks``) is not a cell setting.
  """
  rec = config_guard.ReadRecorder(config)
  plan(rec, encoders)
  try:  # reads only: its checks ran when the sweep's encoders were resolved
    resolve_encoders(rec, encoders[0][1] if encoders else "state")
  except ValueError:
    pass
  return (frozenset(rec.reads) - frozenset(PLAN_READS_THAT_COUNT)) | frozenset(RUN_KNOBS)


def _is_cell_setting(key: str, excluded) -> bool:
  return not any(key == x or key.startswith(x + ".") for x in excluded)


def cell_settings(config, spec: str, excluded=None) -> dict:
  """What a cell's result depends on: the flattened config less `not_cell_settings`, plus the
  encoder spec (the encoder's weights are in the result's ``encoder_fingerprint``).

  Args:
    config: the sweep config.
    spec: the cell's encoder spec.
    excluded: `not_cell_settings` of the sweep (default: computed for this spec alone).

  Returns:
    ``{dotted key: value}``.
  """
  if excluded is None:
    excluded = not_cell_settings(config, [("_", spec)])
  out = {k: v for k, v in config_guard.flatten(config).items() if _is_cell_setting(k, excluded)}
  out["encoder_spec"] = spec
  # Off, the render option is left out, so results written before it existed compare equal.
  if not out.get("render_mesh_cell"):
    out.pop("render_mesh_cell", None)
  return out


# Keys of the PPO section that only the KL-adaptive schedule reads.
_ADAPTIVE_ONLY = ("desired_kl", "min_lr", "max_lr")


def config_reads(config, encoders: Sequence[tuple[str, str]], explicit_encoders: bool = True):
  """The dotted config keys a sweep of ``encoders`` under ``config`` reads.

  Args:
    config: the eval config.
    encoders: the resolved ``(label, spec)`` pairs.
    explicit_encoders: the encoders came from ``--encoder``, ``config.encoders`` or
      ``config.official`` (then ``use_state`` is not read).

  Returns:
    A set of dotted keys; the keys of ``config`` outside it do not affect this sweep.
  """
  from vipro_jax.policies import bc as bc_lib

  flat = config_guard.flatten(config)
  specs = [spec for _, spec in encoders]
  pixels = any(spec != "state" for spec in specs)
  files = any(spec != "state" and not spec.startswith("scratch:") for spec in specs)
  reads = {"method", "encoders", "official", "only_suites", "only_tasks", "seeds", "demos"}
  reads |= {"vmap_seeds", "env_factory_override"}
  reads |= {k for k in flat if k.startswith(("suites.", "eval."))}
  if not explicit_encoders:
    reads.add("use_state")
  if any(spec.startswith("scratch:") for spec in specs):
    reads.add("encoder_seed")
  if files:
    reads.add("allow_torchscript")
  if pixels:
    reads |= {"image_size", "render_mesh_cell", "encoder_forward"}
  if config.method == "offline":
    reads |= {"demo_dir", "datasets", "cameras", "heldout.num_episodes", "heldout.split_seed"}
    reads |= {f"bc.{f.name}" for f in dataclasses.fields(bc_lib.BCHyper)} | {"bc.pad_to_demos"}
    reads |= {"feature_cache_dir", "embed_batch_size"}
  elif config.method == "bc":
    reads.add("demo_dir")
    reads |= {f"bc.{f.name}" for f in dataclasses.fields(bc_lib.BCHyper)} | {"bc.pad_to_demos"}
    if pixels:
      reads |= {"feature_cache_dir", "embed_batch_size"}
  else:
    # Only a PPO sweep imports the PPO module (and brax with it).
    from vipro_jax.policies import ppo as ppo_lib

    if pixels:
      reads.add("demo_dir")  # the camera is checked against the demos' manifest
    fields = {f.name for f in dataclasses.fields(ppo_lib.PPOHyper)} | {"episodes_per_iteration"}
    if config.ppo.get("schedule") != "adaptive":
      fields -= set(_ADAPTIVE_ONLY)
    reads |= {f"ppo.{f}" for f in fields}
  return reads


def check_overrides(
  config, encoders: Sequence[tuple[str, str]], overrides, explicit_encoders: bool = True
) -> None:
  """Refuse command-line keys this sweep does not read, and a ``demo_dir`` that does not exist
  (``ConfigError``, naming them).

  E.g. ``--config.encoder_seed`` without a ``scratch:`` encoder, ``--config.image_size`` for state
  input, ``--config.ppo.desired_kl`` without the adaptive schedule.

  Args:
    config: the sweep config.
    encoders: ``[(label, spec)]``.
    overrides: dotted keys set on the command line.
    explicit_encoders: as in `config_reads`.

  Returns:
    None.
  """
  overrides = list(overrides)
  config_guard.check_paths(
    config_guard.flatten(config), [k for k in ("demo_dir",) if k in overrides]
  )
  kinds = sorted({spec.split(":")[0] for _, spec in encoders})
  setting = f"this sweep (method {config.method!r}, encoders {kinds}"
  if config.method == "ppo":
    setting += f", ppo.schedule={config.ppo.get('schedule')!r}"
  config_guard.check_unread(
    overrides, config_reads(config, encoders, explicit_encoders), setting + ")"
  )


def _positive_int(value) -> bool:
  return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def check_values(config) -> None:
  """Refuse numbers that cannot work (a zero batch, no episodes, no seeds) before any work.

  Args:
    config: the sweep config.

  Returns:
    None; ``ConfigError`` naming the key and the value.
  """
  bad = []
  if config.method in ("bc", "offline") and "bc" in config:
    from vipro_jax.policies import bc as bc_lib

    try:
      bc_lib.BCHyper.from_config(config.bc)
    except (TypeError, ValueError) as e:
      bad.append(str(e))
  if not list(config.get("seeds", ())):
    bad.append("seeds is empty")
  for n in config.get("demos", ()):
    if not _positive_int(n):
      bad.append(f"demos must be positive ints, got {tuple(config.demos)!r}")
      break
  for key in ("image_size", "embed_batch_size"):
    if key in config and not _positive_int(config[key]):
      bad.append(f"{key} must be a positive int, got {config[key]!r}")
  ev = config.get("eval") or {}
  for key in ("num_episodes", "num_envs"):
    if key in ev and not _positive_int(ev[key]):
      bad.append(f"eval.{key} must be a positive int, got {ev[key]!r}")
  if "max_steps" in ev and (not isinstance(ev["max_steps"], int) or ev["max_steps"] < 0):
    bad.append(
      f"eval.max_steps must be an int >= 0 (0: the task's horizon), got {ev['max_steps']!r}"
    )
  held = config.get("heldout") or {}
  if "num_episodes" in held and not _positive_int(held["num_episodes"]):
    bad.append(f"heldout.num_episodes must be a positive int, got {held['num_episodes']!r}")
  if bad:
    raise config_guard.ConfigError("config: " + "; ".join(bad))


def make_demos_commands(config, cells, needs_pixels: bool = True) -> list[str]:
  """The ``data_prep.make_demos`` commands that make every demo set ``cells`` read.

  Args:
    config: the sweep config (``demo_dir``, ``image_size``, ``render_mesh_cell``).
    cells: the protocol cells.
    needs_pixels: the encoders read pixels.

  Returns:
    One command per suite (its tasks, cameras and the most demos a cell needs).
  """
  by_suite: dict[str, dict] = {}
  for c in cells:
    s = by_suite.setdefault(c.suite, {"tasks": [], "cameras": [], "n": 0})
    if c.task not in s["tasks"]:
      s["tasks"].append(c.task)
    if c.camera and c.camera not in s["cameras"]:
      s["cameras"].append(c.camera)
    s["n"] = max(s["n"], int(c.num_demos))
  out = []
  for suite, s in by_suite.items():
    cmd = [
      "python -m data_prep.make_demos",
      f"--suite={suite}",
      f"--tasks={','.join(s['tasks'])}",
      f"--num_demos={s['n']}",
      f"--output_dir={config.demo_dir}",
    ]
    if needs_pixels:
      cmd.insert(3, f"--cameras={','.join(s['cameras'])}")
      cmd.append(f"--image_size={int(config.image_size)}")
      if float(config.get("render_mesh_cell", 0.0)):
        cmd.append(f"--render_mesh_cell={config.render_mesh_cell}")
    else:
      cmd.append("--no_pixels")
    out.append(" ".join(cmd))
  return out


class UnreadableResultsError(ValueError):
  pass


def _check_settings(
  workdir,
  groups,
  settings,
  recompute: bool,
  recompute_unreadable: bool = False,
  excluded=(),
  moves: list | None = None,
):
  """The groups' cells still to run, after comparing finished cells' settings with ``settings``.

  A missing result is a cell to run; an unreadable one (`vipro_jax.results.ResultError`) stops
  the sweep naming every such file, or with ``recompute_unreadable`` is renamed
  (``<cell>.json.unreadable``) and its cell runs again. A recorded setting under ``excluded``
  (`not_cell_settings`) is not compared: results written when it still counted stay valid. The
  renames of files to recompute happen here, or with ``moves`` (a list) are appended to it as
  calls, for the caller to make once its other checks have passed.
  """
  changed, todo, unreadable = [], [], []
  for g in groups:
    rest = []
    for c in g:
      path = protocol.result_path(workdir, c)
      try:
        r = protocol.read_result(path)
        if r is not None and r["cell"] != c.to_dict():
          raise results_lib.ResultError(path, f"holds the result of cell {r['cell_id']}")
      except results_lib.ResultError as e:
        unreadable.append((c, e))
        rest.append(c)
        continue
      if r is None:
        rest.append(c)
        continue
      old = r.get("settings")
      if old is None:  # written before results recorded their settings: taken as they are
        continue
      old = {k: v for k, v in old.items() if _is_cell_setting(k, excluded)}
      diff = config_guard.config_diff(old, settings[c.encoder])
      if diff:
        changed.append((c, diff))
        if recompute:
          rest.append(c)
    if rest:
      todo.append(rest)
  if unreadable and not recompute_unreadable:
    more = f" (and {len(unreadable) - 3} more)" if len(unreadable) > 3 else ""
    raise UnreadableResultsError(
      f"{len(unreadable)} result file(s) in {workdir}/results do not read{more}: "
      + " | ".join(f"{e.path}: {e.problem}" for _, e in unreadable[:3])
      + ". Pass --recompute_unreadable to run those cells again (each file is kept, renamed to "
      "<cell>.json.unreadable), or use another --workdir."
    )
  if changed and not recompute:
    lines = [
      f"{c.cell_id}: "
      + "; ".join(f"{k}: {json.dumps(o)} -> {json.dumps(n)}" for k, (o, n) in d.items())
      for c, d in changed[:5]
    ]
    more = f" (and {len(changed) - 5} more)" if len(changed) > 5 else ""
    raise CellSettingsError(
      f"{len(changed)} finished cell(s) in {workdir}/results were computed with other settings"
      f"{more}: " + " | ".join(lines) + ". Pass --recompute_changed to run them again (the old "
      "results are kept as <cell>.json.replaced), or use another --workdir."
    )
  renames = [functools.partial(_move_unreadable, c, e) for c, e in unreadable]
  renames += [functools.partial(_move_changed, workdir, c) for c, _ in changed]
  if moves is None:
    for move in renames:
      move()
  else:
    moves.extend(renames)
  return todo


def _move_unreadable(cell, error) -> None:
  moved = results_lib.move_aside(error.path)
  logging.warning("recomputing %s (%s; the file is kept as %s)", cell.cell_id, error.problem, moved)


def _move_changed(workdir, cell) -> None:
  path = protocol.result_path(workdir, cell)
  os.replace(path, path + ".replaced")
  logging.warning(
    "recomputing %s (settings changed; old result kept as %s.replaced)", cell.cell_id, path
  )


def plan(config, encoders: Sequence[tuple[str, str]], shard: tuple[int, int] = (0, 1)):
  """The groups of cells (lists) this shard owns, in order.

  Args:
    config: the sweep config.
    encoders: ``[(label, spec)]``.
    shard: ``(i, n)``.

  Returns:
    A list of groups of `Cell`.
  """
  if config.method == "offline":
    from vipro_jax.evaluation import offline

    suites = offline.resolve_datasets(config)
  else:
    suites = resolve_suites(config)
  cells = protocol.enumerate_cells(
    config.method,
    [lab for lab, _ in encoders],
    suites,
    seeds=tuple(config.seeds),
    demos=tuple(config.demos),
  )
  groups = protocol.group_cells(cells) if config.get("vmap_seeds", True) else [[c] for c in cells]
  return protocol.shard(groups, *shard)


def prepare_sweep(
  config,
  encoders: Sequence[tuple[str, str]],
  workdir: str,
  shard: tuple[int, int] = (0, 1),
  validate: bool = True,
  recompute_changed: bool = False,
  save_policy: bool = False,
  recompute_unreadable: bool = False,
):
  """Everything `run_sweep` does before the first cell: plan this shard, compare finished cells'
  settings, validate the remaining cells' inputs (nothing is written when a check fails), write
  ``workdir/config.<method>.json``.

  Args:
    config, encoders, workdir, shard, validate, recompute_changed, save_policy,
      recompute_unreadable: as in `run_sweep`.

  Returns:
    ``(total cells in the shard, groups still to run, {label: cell settings}, {label: spec})``.
  """
  from vipro_jax.evaluation import cells as cells_lib

  if save_policy:
    if config.method != "bc":
      raise ValueError(f"--save_policy saves BC policies; this sweep's method is {config.method!r}")
    state = [lab for lab, spec in encoders if spec == "state"]
    if state:
      raise ValueError(
        f"--save_policy: encoder(s) {state} read the true state, not images: a saved policy "
        "needs a vision encoder"
      )
  groups = plan(config, encoders, shard)
  total = sum(len(g) for g in groups)
  excluded = not_cell_settings(config, encoders)
  settings = {label: cell_settings(config, spec, excluded) for label, spec in encoders}
  moves: list = []  # renames of results to recompute, made once every check has passed
  todo = _check_settings(
    workdir, groups, settings, recompute_changed, recompute_unreadable, excluded, moves
  )
  spec_of = dict(encoders)
  if validate:  # before anything is written: a sweep that fails its checks leaves nothing
    check_values(config)
    for g in todo:
      for c in g:
        if config.method == "bc":
          pixels = spec_of[c.encoder] != "state"
          try:
            cells_lib.check_cell_inputs(c, config, needs_pixels=pixels, hint="")
          except (ValueError, FileNotFoundError) as e:
            cmds = make_demos_commands(config, [x for h in todo for x in h], pixels)
            raise type(e)(f"{e}; make the demos with: {' && '.join(cmds)}") from e
        elif config.method == "offline":
          from vipro_jax.evaluation import offline

          if spec_of[c.encoder] == "state":
            raise ValueError("offline evaluation needs a pixel encoder, not 'state'")
          offline.check_cell_inputs(c, config)
  for move in moves:
    move()
  os.makedirs(workdir, exist_ok=True)
  protocol.atomic_write_json(
    os.path.join(workdir, f"config.{config.method}.json"),
    {
      "config": json.loads(config.to_json_best_effort()),
      "encoders": [list(p) for p in encoders],
      "shard": list(shard),
      "versions": _versions(),
      "written_at": time.time(),
    },
  )
  return total, todo, settings, spec_of


def run_sweep(
  config,
  encoders: Sequence[tuple[str, str]],
  workdir: str,
  shard: tuple[int, int] = (0, 1),
  group_runner: Callable | None = None,
  encoder_loader: Callable | None = None,
  progress: bool = True,
  validate: bool = True,
  recompute_changed: bool = False,
  save_policy: bool = False,
  recompute_unreadable: bool = False,
) -> dict:
  """Runs this shard's unfinished cells.

  Enumerates cells, groups seeds, keeps shard i of n, validates every remaining cell's inputs
  before any work, skips cells whose result exists, writes the resolved config to
  ``workdir/config.<method>.json`` and one JSON per finished cell (atomic). Each result records
  its `cell_settings`; a finished cell whose settings differ from this run's stops the sweep with
  `CellSettingsError` naming the cells and keys.

  Args:
    config: the sweep config.
    encoders: ``[(label, spec)]`` from `resolve_encoders`; each loads lazily, once.
    workdir: result directory.
    shard: ``(i, n)``.
    group_runner: ``(cells, bundle, config, cache) -> [result dicts]`` (default
      `DefaultGroupRunner`: BC/PPO; tests pass a fast fake).
    encoder_loader: replaces the encoder loader of `cells.load_encoder_bundle`.
    progress: tqdm over groups.
    validate: check every BC cell's inputs first.
    recompute_changed: rerun finished cells whose settings differ (the old result is kept as
      ``<cell>.json.replaced``) instead of stopping.
    save_policy: BC only: each cell also writes the policy of its best evaluation point beside
      its result JSON (``<cell>.policy.msgpack``, `vipro_jax.deploy.Policy.load` reads it).
    recompute_unreadable: rerun cells whose result file does not read (not JSON, another schema
      version, a missing field; the file is kept as ``<cell>.json.unreadable``) instead of
      stopping with `UnreadableResultsError`.

  Returns:
    Counts ``{"total", "skipped", "ran"}``.
  """
  from tqdm.auto import tqdm

  from vipro_jax.evaluation.features import FeatureCache

  total, todo, settings, spec_of = prepare_sweep(
    config, encoders, workdir, shard, validate, recompute_changed, save_policy, recompute_unreadable
  )
  remaining = sum(len(g) for g in todo)
  runner = group_runner or DefaultGroupRunner(progress=False, save_policy=save_policy)
  cache = FeatureCache(config.get("feature_cache_dir") or os.path.join(workdir, "features"))
  bundles: dict[str, object] = {}
  bar = tqdm(total=remaining, desc=f"cells (shard {shard[0]}/{shard[1]})", disable=not progress)
  ran = [0]
  try:
    _run_groups(
      todo,
      runner,
      bundles,
      spec_of,
      config,
      cache,
      workdir,
      encoder_loader,
      group_runner is not None,
      bar,
      ran,
      settings,
    )
  finally:
    bar.close()
    if hasattr(runner, "close"):
      runner.close()
  return {"total": total, "skipped": total - remaining, "ran": ran[0]}


def _run_groups(
  todo, runner, bundles, spec_of, config, cache, workdir, encoder_loader, fake, bar, ran, settings
):
  from vipro_jax.evaluation import cells as cells_lib

  for g in todo:
    label = g[0].encoder
    if label not in bundles:
      if fake and encoder_loader is None:
        bundles[label] = cells_lib.EncoderBundle(label, spec_of[label], None, "fake")
      else:
        bundles[label] = cells_lib.load_encoder_bundle(
          spec_of[label],
          label,
          image_size=int(config.image_size),
          seed=int(config.encoder_seed),
          allow_torchscript=bool(config.allow_torchscript),
          loader=encoder_loader,
          forward=str(config.get("encoder_forward", "deployed")),
        )
    t0 = time.perf_counter()
    results = runner(g, bundles[label], config, cache)
    logging.info(
      "%s x seeds %s: %s (%.1f s)",
      g[0].cell_id.rsplit("/", 1)[0],
      [c.seed for c in g],
      _summary(results),
      time.perf_counter() - t0,
    )
    for c, r in zip(g, results):
      if r["cell_id"] != c.cell_id:
        raise RuntimeError(f"runner returned {r['cell_id']} for {c.cell_id}")
      r["encoder_label"] = label
      r["settings"] = settings[label]
      path = protocol.result_path(workdir, c)
      record = r.pop("_policy", None)
      if record is not None:  # before the JSON: a result on disk implies its policy is there
        ppath = policy_file.policy_path(path)
        policy_file.write_policy(ppath, record["meta"], record["head"], record["encoder"])
        r["policy_file"] = os.path.basename(ppath)
      protocol.write_result(path, r)
      ran[0] += 1
      bar.update(1)


def finished(workdir: str, groups) -> list[dict]:
  """The finished results among ``groups``' cells.

  Args:
    workdir: the sweep's directory.
    groups: cell groups (`plan`).

  Returns:
    Their result dicts, in plan order (cells without a result left out; an unreadable one raises
    `vipro_jax.results.ResultError`).
  """
  out = []
  for g in groups:
    for c in g:
      r = protocol.read_result(protocol.result_path(workdir, c))
      if r is not None:
        out.append(r)
  return out


# Methods whose sweeps enumerate a grid (every encoder x task x camera x demos x seed); brax PPO
# runs on an MJX scene are one cell each.
GRID_METHODS = ("bc", "ppo", "offline")


def lacking_cells(results_dirs: Sequence[str], present: Sequence[dict]) -> list[dict]:
  """The planned cells that have no result in any of ``results_dirs``.

  Planned: each directory's sweep plan (``config.<method>.json``, with every encoder label that
  wrote results there, since one workdir often gathers one ``--encoder`` run at a time), and the
  grid the results themselves span: per (method, suite), every encoder x (task, camera) x demos
  x seed seen.

  Args:
    results_dirs: the evaluation workdirs.
    present: every result read from them (dicts with ``cell`` and ``cell_id``).

  Returns:
    ``Cell.to_dict()`` plus ``cell_id`` of each lacking cell, sorted by id.
  """
  import glob

  import ml_collections

  expected: dict[str, protocol.Cell] = {}
  grid: dict[tuple, list[set]] = {}
  for r in present:
    c = r["cell"]
    if c["method"] in GRID_METHODS:
      g = grid.setdefault((c["method"], c["suite"]), [set(), set(), set(), set()])
      for part, v in zip(g, (c["encoder"], (c["task"], c["camera"]), c["num_demos"], c["seed"])):
        part.add(v)
  for (method, suite), (encs, tasks, demos, seeds) in grid.items():
    for e in encs:
      for t, cam in tasks:
        for n in demos:
          for sd in seeds:
            c = protocol.Cell(method, e, suite, t, cam, int(n), int(sd))
            expected[c.cell_id] = c
  for d in results_dirs:
    for path in sorted(glob.glob(os.path.join(d, "config.*.json"))):
      try:
        with open(path) as f:
          saved = json.load(f)
        config = ml_collections.ConfigDict(saved["config"])
        labels = [lab for lab, _ in saved["encoders"]]
        labels += sorted(
          {r["cell"]["encoder"] for r in present if r["cell"]["method"] == config.method}
          - set(labels)
        )
        groups = plan(config, [(lab, "") for lab in labels])
      except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        logging.warning(
          "cannot list the cells planned by %s (%s); listing the results' grid", path, e
        )
        continue
      for g in groups:
        for c in g:
          expected[c.cell_id] = c
  have = {r["cell_id"] for r in present}
  return [c.to_dict() | {"cell_id": i} for i, c in sorted(expected.items()) if i not in have]


def interrupted_message(workdir: str, groups, command: str) -> str:
  """The one line a Ctrl-C ends a sweep with: what is kept and the command that resumes.

  Args:
    workdir: the sweep's directory.
    groups: this shard's cell groups (`plan`).
    command: the command that resumes (``experiments.evaluate``'s own command line).

  Returns:
    The message.
  """
  done = 0
  for g in groups:
    for c in g:
      try:  # the count only: an unreadable file is not finished
        done += protocol.read_result(protocol.result_path(workdir, c)) is not None
      except results_lib.ResultError:
        pass
  total = sum(len(g) for g in groups)
  return (
    f"evaluate: interrupted; {done} of this shard's {total} cells are finished and kept in "
    f"{os.path.join(workdir, 'results')} (a cell under way is redone); to resume: {command}"
  )


def cells_table(results: Sequence[dict]) -> str:
  """A short text table of results: one row per setting, the mean over its seeds with a 95 %
  interval (success: Wilson over the pooled episodes; offline MSE: t over seeds, cut at 0).

  Args:
    results: cell result dicts (`finished`).

  Returns:
    The table ("" for no results).
  """
  rows: dict[tuple, list[dict]] = {}
  for r in results:
    c = r["cell"]
    key = (c["encoder"], c["suite"], c["task"], c["camera"] or "-", int(c["num_demos"]))
    rows.setdefault(key, []).append(r)
  if not rows:
    return ""
  lines = []
  for key, rs in rows.items():
    seeds = len(rs)
    if "heldout" in rs[0]:
      v = [float(r["heldout"]["mse"]) for r in rs]
      t = t_interval(v, low=0.0)
      ci = f"[{t[1]:.4g}, {t[2]:.4g}]" if t else "[n/a: 1 seed]"
      entry = f"held-out MSE {np.mean(v):.4g} {ci}"
    else:
      parts = []
      for r in rs:
        n = float(r.get("num_eval_episodes") or (r.get("eval_episodes") or [1])[-1])
        parts.append((1.0, float(r["best_success"]) * n, n))
      mean, lo, hi, _ = pooled_wilson(parts)
      entry = f"success {mean:.3f} [{lo:.3f}, {hi:.3f}]"
    lines.append((" ".join(f"{k}" for k in key[:4]) + f" demos={key[4]}", entry, seeds))
  width = max(len(a) for a, _, _ in lines)
  return "\n".join(f"  {a:<{width}}  {b}  ({n} seed{'s' if n > 1 else ''})" for a, b, n in lines)


def _summary(results) -> str:
  if results and "heldout" in results[0]:
    return "held-out mse " + str([round(float(r["heldout"]["mse"]), 5) for r in results])
  return "best success " + str([round(float(r["best_success"]), 3) for r in results])
