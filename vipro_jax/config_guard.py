"""Guards that keep a run's config honest: no resume under a changed config (`check_resume`), no
command-line setting that nothing reads (`ReadRecorder`, `check_unread`), no missing input path.
"""

from __future__ import annotations

import datetime
import glob
import json
import os
from typing import Any, Iterable, Mapping

import ml_collections

# Keys that may change when a run resumes: they change when the run stops, how often it logs and
# checkpoints, or how fast data arrive, never what a finished step computed. ``num_steps`` does
# re-time the schedules (cosine lr, MoCo momentum) from the resumed step on; the change is logged.
SAFE_CHANGES = (
  "num_steps",
  "log_every",
  "checkpoint_every",
  "keep_checkpoints",
  "data.num_workers",
)

MISSING = "<missing>"


class ConfigError(ValueError):
  pass


class ConfigMismatchError(ConfigError):
  pass


def _plain(config) -> Any:
  if isinstance(config, ReadRecorder):
    config = config.unwrap()
  if isinstance(config, (ml_collections.ConfigDict, ml_collections.FrozenConfigDict)):
    return json.loads(config.to_json_best_effort(sort_keys=True))
  return json.loads(json.dumps(config, sort_keys=True, default=str))


def flatten(config, prefix: str = "") -> dict[str, Any]:
  """``{dotted key: value}`` of a ConfigDict / nested dict (values in their JSON form).

  Args:
    config: a ConfigDict or nested dict.
    prefix: prepended to every key (recursion).

  Returns:
    The flat dict.
  """
  tree = _plain(config) if not prefix else config
  out: dict[str, Any] = {}
  for k, v in tree.items():
    key = f"{prefix}{k}"
    if isinstance(v, dict) and v:
      out.update(flatten(v, key + "."))
    else:
      out[key] = v
  return out


def config_diff(old, new) -> dict[str, tuple[Any, Any]]:
  """Keys whose values differ between two configs.

  Args:
    old, new: ConfigDicts or nested dicts.

  Returns:
    ``{key: (old, new)}`` (``MISSING`` where absent), sorted by key.
  """
  a, b = flatten(old), flatten(new)
  return {
    k: (a.get(k, MISSING), b.get(k, MISSING))
    for k in sorted(set(a) | set(b))
    if a.get(k, MISSING) != b.get(k, MISSING)
  }


def parse_keys(text: str | Iterable[str] | None) -> tuple[str, ...]:
  """``"a,b.c"`` or an iterable -> ``("a", "b.c")``.

  Args:
    text: comma-separated keys, an iterable of keys, or None.

  Returns:
    The stripped, non-empty keys.
  """
  if not text:
    return ()
  items = text.split(",") if isinstance(text, str) else list(text)
  return tuple(s.strip() for s in items if s and s.strip())


def _fmt(diff: Mapping[str, tuple[Any, Any]]) -> str:
  return "; ".join(f"{k}: {json.dumps(o)} -> {json.dumps(n)}" for k, (o, n) in diff.items())


def check_resume(
  config,
  workdir: str,
  *,
  allow: Iterable[str] = (),
  resume_step: int | None = None,
  write: bool = True,
) -> dict[str, tuple[Any, Any]]:
  """Stop a run from resuming ``workdir`` under a config other than the one it was started with.

  Args:
    config: the config of this run.
    workdir: the run directory; its ``config.json`` (if any) is the config it was started with.
    allow: keys the user allows to differ; each must be one of ``SAFE_CHANGES``.
    resume_step: the checkpoint step the run resumes from (None: no checkpoint yet); a new
      ``num_steps`` below it is refused.
    write: record an allowed change at once (``record_change``); a caller with more checks to
      make passes False and records after them.

  Returns:
    The allowed differences ``{key: (old, new)}`` ({} when the configs agree or there is no
    saved config).

  Raises:
    ConfigMismatchError: a key differs that ``allow`` does not list, ``allow`` lists a key that
      may not change under a run, or ``num_steps`` falls below ``resume_step``.
  """
  path = os.path.join(workdir, "config.json")
  if not os.path.exists(path):
    return {}
  try:
    with open(path) as f:
      saved = json.load(f)
  except (OSError, ValueError) as e:
    raise ConfigMismatchError(f"{path} is unreadable ({e}); start a fresh --workdir") from e
  diff = config_diff(saved, config)
  if not diff:
    return {}
  allow = set(parse_keys(allow))
  where = f"{workdir} was started with another config ({path})"
  unsafe = sorted(k for k in allow & set(diff) if k not in SAFE_CHANGES)
  if unsafe:
    raise ConfigMismatchError(
      f"{where}; {', '.join(unsafe)} cannot change under a run (it changes what the saved steps "
      f"computed; only {', '.join(SAFE_CHANGES)} can): {_fmt({k: diff[k] for k in unsafe})}. "
      "Start a fresh --workdir."
    )
  refused = {k: v for k, v in diff.items() if k not in allow}
  if refused:
    safe = [k for k in refused if k in SAFE_CHANGES]
    hint = (
      f" If the change is intended, pass --allow_config_change={','.join(safe)}."
      if len(safe) == len(refused)
      else " Start a fresh --workdir, or undo the change."
    )
    raise ConfigMismatchError(
      f"{where}; these keys differ: {_fmt(refused)}.{hint}"
      + (
        f" (Allowed: {_fmt({k: diff[k] for k in diff if k in allow})}.)"
        if allow & set(diff)
        else ""
      )
    )
  if "num_steps" in diff and resume_step is not None:
    new = diff["num_steps"][1]
    if not isinstance(new, int) or new < resume_step:
      raise ConfigMismatchError(
        f"{where}: num_steps={new} is below the step {resume_step} of the checkpoint it resumes"
      )
  if write:
    record_change(workdir, diff, resume_step)
  return diff


def record_change(workdir: str, diff: Mapping[str, tuple[Any, Any]], step: int | None) -> None:
  """Log an allowed config change beside the run, before ``config.json`` is replaced.

  The saved ``config.json`` is copied to ``workdir/config_history/config.NNN.stepS.json`` and one
  line ``{"time", "step", "changes": {key: {"old", "new"}}}`` is appended to
  ``workdir/config_changes.jsonl``.

  Args:
    workdir: the run directory.
    diff: ``{key: (old, new)}``.
    step: the step resumed from.

  Returns:
    None.
  """
  with open(os.path.join(workdir, "config.json")) as f:
    saved = json.load(f)
  hist = os.path.join(workdir, "config_history")
  os.makedirs(hist, exist_ok=True)
  n = len(glob.glob(os.path.join(hist, "config.*.json")))
  with open(os.path.join(hist, f"config.{n:03d}.step{step or 0}.json"), "w") as f:
    json.dump(saved, f, indent=2, sort_keys=True)
  line = {
    "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    "step": step or 0,
    "changes": {k: {"old": o, "new": v} for k, (o, v) in diff.items()},
  }
  with open(os.path.join(workdir, "config_changes.jsonl"), "a") as f:
    f.write(json.dumps(line, sort_keys=True) + "\n")


def read_changes(workdir: str) -> list[dict]:
  """The config changes recorded on resume.

  Args:
    workdir: the run directory.

  Returns:
    The rows of ``workdir/config_changes.jsonl`` ([] when absent).
  """
  path = os.path.join(workdir, "config_changes.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(s) for s in f if s.strip()]


# ---------------------------------------------------------------------------------- read tracking
class ReadRecorder:
  """Read-only view of a ConfigDict that records the dotted keys read through it.

  Attribute and item access, ``get``, ``items``/``values``/``keys`` iteration and ``to_dict``
  record; ``in`` and the JSON forms (used as cache keys) do not. Nested ConfigDicts come back as
  recorders sharing the same ``reads`` set.
  """

  def __init__(self, config, prefix: str = "", reads: set | None = None):
    object.__setattr__(self, "_cfg", config)
    object.__setattr__(self, "_prefix", prefix)
    object.__setattr__(self, "reads", set() if reads is None else reads)

  def unwrap(self):
    """The wrapped ConfigDict (reads through it are not recorded).

    Returns:
      The `ml_collections.ConfigDict` itself, not a copy.
    """
    return self._cfg

  def _wrap(self, key, value):
    full = self._prefix + str(key)
    if isinstance(value, (ml_collections.ConfigDict, ml_collections.FrozenConfigDict)):
      return ReadRecorder(value, full + ".", self.reads)
    self.reads.add(full)
    return value

  def __getattr__(self, name):
    if name.startswith("__"):
      raise AttributeError(name)
    try:
      value = self._cfg[name]
    except KeyError as e:
      raise AttributeError(f"config has no key {self._prefix + name!r}") from e
    return self._wrap(name, value)

  def __getitem__(self, key):
    return self._wrap(key, self._cfg[key])

  def get(self, key, default=None):
    """``ConfigDict.get``; the key is recorded as read even when absent.

    Args:
      key: a key of this (sub)config.
      default: returned when `key` is absent.

    Returns:
      The value (a recorder for a nested ConfigDict) or `default`.
    """
    if key in self._cfg:
      return self[key]
    self.reads.add(self._prefix + str(key))
    return default

  def __contains__(self, key):
    return key in self._cfg

  def keys(self):
    """The keys (not recorded as reads).

    Returns:
      The wrapped ConfigDict's keys.
    """
    return self._cfg.keys()

  def __iter__(self):
    return iter(self._cfg.keys())

  def __len__(self):
    return len(self._cfg)

  def items(self):
    """``(key, value)`` pairs, each recorded as read.

    Returns:
      A list of pairs; nested ConfigDicts come back as recorders.
    """
    return [(k, self[k]) for k in self._cfg.keys()]

  def values(self):
    """The values, each recorded as read.

    Returns:
      A list; nested ConfigDicts come back as recorders.
    """
    return [self[k] for k in self._cfg.keys()]

  def to_dict(self):
    """A plain dict of the whole config; every key is recorded as read.

    Returns:
      ``ConfigDict.to_dict()`` of the wrapped config (nested dicts).
    """
    self.reads.update(self._prefix + k for k in flatten(self._cfg))
    return self._cfg.to_dict()

  def to_json_best_effort(self, **kw):
    """``ConfigDict.to_json_best_effort`` (not recorded: writing the config reads no setting).

    Args:
      **kw: passed to ``ConfigDict.to_json_best_effort``.

    Returns:
      The JSON string.
    """
    return self._cfg.to_json_best_effort(**kw)

  def to_json(self, **kw):
    """``ConfigDict.to_json`` (not recorded).

    Args:
      **kw: passed to ``ConfigDict.to_json``.

    Returns:
      The JSON string.
    """
    return self._cfg.to_json(**kw)

  def __setattr__(self, name, value):
    raise TypeError(f"config is read-only here (tried to set {self._prefix + name!r})")

  __setitem__ = __setattr__

  def __repr__(self):
    return f"ReadRecorder({self._cfg!r})"


def unread(overrides: Iterable[str], reads: Iterable[str]) -> list[str]:
  """The keys of ``overrides`` that no read covers (a read of ``a.b`` covers ``a.b`` only).

  Args:
    overrides: dotted keys set on the command line.
    reads: dotted keys read.

  Returns:
    The unread keys, sorted.
  """
  reads = set(reads)
  return sorted(k for k in overrides if k not in reads)


def check_unread(overrides: Iterable[str], reads: Iterable[str], setting: str) -> None:
  """Raise ConfigError when a key set on the command line is not read by the chosen setting.

  Args:
    overrides: dotted keys set on the command line.
    reads: dotted keys read.
    setting: names the setting in the error (`vipro_jax.train.loop.describe_setting`).

  Returns:
    None.
  """
  bad = unread(overrides, reads)
  if bad:
    raise ConfigError(
      f"{', '.join('--config.' + k for k in bad)} set on the command line, but {setting} does not "
      "read " + ("it" if len(bad) == 1 else "them") + ": the value would be ignored. Remove the "
      "flag, or choose the setting that reads it."
    )


def check_paths(values: Mapping[str, Any], keys: Iterable[str]) -> None:
  """Raise ConfigError for each key of ``keys`` whose value in ``values`` is a non-empty path
  that does not exist.

  Args:
    values: a flattened config or the command-line overrides.
    keys: the path-valued keys.

  Returns:
    None.
  """
  for k in keys:
    v = values.get(k)
    if isinstance(v, str) and v and not os.path.exists(v):
      raise ConfigError(f"config.{k}={v!r} does not exist")
