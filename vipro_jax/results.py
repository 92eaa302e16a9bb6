"""Result files, typed: one frozen dataclass per kind (`BCCellResult`, `OfflineCellResult`,
`PPOCellResult`, `PretrainResult`), written (`write`) and read (`read`) here only.

A file is JSON: the result's fields plus ``"schema"`` (`SCHEMA`) and ``"kind"``. Files written
before either key existed have today's layout and read as version 1 (a cell's kind is then its
``cell.method``; a pre-training's ``final_metrics.json`` is the one without a ``cell``). Reading
never drops a file: a missing one is None (the cell is still to run); one that is not JSON, of
another schema version or kind, or lacks a field is a `ResultError` naming the file and what is
wrong. `move_aside` renames such a file (``<file>.unreadable``) so its cell can run again.

Neutral ground: the evaluation sweep, the PPO trainers and the pre-training loop all write here,
so it imports nothing of the package but `vipro_jax.atomic_io`.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import numbers
import os
from typing import Any, ClassVar, Mapping

from vipro_jax import atomic_io

SCHEMA = 1

# A cell's identity as each result stores it (``"cell"``): name -> type.
CELL_FIELDS: Mapping[str, type] = {
  "method": str,
  "encoder": str,
  "suite": str,
  "task": str,
  "camera": str,
  "num_demos": int,
  "seed": int,
}


class ResultError(ValueError):
  """A result file that cannot be read as a result of this schema (``path``, ``problem``)."""

  def __init__(self, path: str, problem: str):
    super().__init__(f"result file {path}: {problem}")
    self.path, self.problem = path, problem


@dataclasses.dataclass(frozen=True, kw_only=True)
class CellResult:
  """The fields every cell result has; ``extra`` holds the rest of the file (curves, timing,
  encoder fingerprint, ...) as written, so a read and a write give the same file."""

  KIND: ClassVar[str] = ""
  cell: Mapping[str, Any]  # CELL_FIELDS
  cell_id: str | None = None  # the result's path under results/ (``protocol.Cell.cell_id``)
  encoder_label: str | None = None
  settings: Mapping[str, Any] | None = None  # what the cell depends on (``sweep.cell_settings``)
  extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  schema: int = SCHEMA

  def to_dict(self) -> dict:
    """Returns: the file's content (``extra``, the fields set, ``schema`` and ``kind``)."""
    out = dict(self.extra)
    for f in dataclasses.fields(self):
      v = getattr(self, f.name)
      if f.name not in ("extra", "schema") and v is not None:
        out[f.name] = dict(v) if isinstance(v, Mapping) else v
    out["schema"], out["kind"] = self.schema, self.KIND
    return out


@dataclasses.dataclass(frozen=True, kw_only=True)
class BCCellResult(CellResult):
  """A behaviour-cloning cell: the best success rate (0-1) over its evaluation points."""

  KIND: ClassVar[str] = "bc"
  best_success: float
  num_eval_episodes: int | None = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class PPOCellResult(CellResult):
  """A PPO cell (the protocol's or brax's on an MJX scene): the best success rate (0-1)."""

  KIND: ClassVar[str] = "ppo"
  best_success: float
  num_eval_episodes: int | None = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class OfflineCellResult(CellResult):
  """An offline cell: held-out action errors of the final policy (``mse``, ``r2_mean``, ...)."""

  KIND: ClassVar[str] = "offline"
  heldout: Mapping[str, Any]


@dataclasses.dataclass(frozen=True, kw_only=True)
class PretrainResult:
  """A pre-training run's ``final_metrics.json``: the last step and its logged metrics."""

  KIND: ClassVar[str] = "pretrain"
  step: int
  metrics: Mapping[str, Any]
  schema: int = SCHEMA

  def to_dict(self) -> dict:
    """Returns: the file's content: ``step``, the metrics, ``schema`` and ``kind``."""
    return {"step": self.step, **self.metrics, "schema": self.schema, "kind": self.KIND}

  def metrics_row(self) -> dict:
    """Returns: ``{"step": ..., **metrics}``, the loop's return value."""
    return {"step": self.step, **self.metrics}


CELL_KINDS = {k.KIND: k for k in (BCCellResult, PPOCellResult, OfflineCellResult)}
KINDS = {**CELL_KINDS, PretrainResult.KIND: PretrainResult}
# cell.method -> kind: brax's PPO on an MJX scene ("ppo_mjx") writes a PPO cell too.
KIND_OF_METHOD = {"bc": "bc", "ppo": "ppo", "ppo_mjx": "ppo", "offline": "offline"}


def _is_int(v) -> bool:
  return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
  return isinstance(v, numbers.Real) and not isinstance(v, bool)


def from_dict(d: Any, path: str = "<result>"):
  """The typed result of a file's content.

  Args:
    d: the parsed JSON.
    path: the file, for the error message.

  Returns:
    A `BCCellResult`, `PPOCellResult`, `OfflineCellResult` or `PretrainResult`; `ResultError`
    saying what is wrong otherwise.
  """
  if not isinstance(d, dict):
    raise ResultError(path, f"holds a JSON {type(d).__name__}, not a result object")
  schema = d.get("schema", 1)  # absent: written before results carried a version (version 1)
  if schema != SCHEMA:
    raise ResultError(
      path,
      f"schema version {schema!r}; this code reads version {SCHEMA} (written by another version "
      "of vipro_jax: read it with that version, or recompute the cell)",
    )
  kind = d.get("kind")
  if kind is None:  # version 1 written before results named their kind
    cell = d.get("cell")
    if isinstance(cell, dict):
      kind = KIND_OF_METHOD.get(cell.get("method"), cell.get("method"))
    else:
      kind = "pretrain" if "step" in d else None
  cls = KINDS.get(kind) if isinstance(kind, str) else None
  if cls is None:
    raise ResultError(path, f"kind {kind!r} is not one of {sorted(KINDS)}")
  body = {k: v for k, v in d.items() if k not in ("schema", "kind")}
  if cls is PretrainResult:
    if not _is_int(body.get("step")):
      raise ResultError(path, f"'step' must be an int, got {body.get('step')!r}")
    return PretrainResult(step=int(body.pop("step")), metrics=body, schema=schema)
  _check_cell(body.get("cell"), kind, path)
  names = [f.name for f in dataclasses.fields(cls) if f.name not in ("extra", "schema")]
  required = [
    f.name
    for f in dataclasses.fields(cls)
    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
  ]
  missing = [k for k in required if k not in body]
  if missing:
    raise ResultError(path, f"a {kind} result needs {missing}; it has {sorted(body)}")
  if "best_success" in names and not (
    _is_real(body["best_success"]) and 0.0 <= body["best_success"] <= 1.0
  ):
    raise ResultError(path, f"best_success must be a rate in [0, 1], got {body['best_success']!r}")
  episodes = body.get("num_eval_episodes")
  if "num_eval_episodes" in names and episodes is not None and not _is_int(episodes):
    raise ResultError(path, f"num_eval_episodes must be an int, got {episodes!r}")
  if kind == "offline" and not (
    isinstance(body["heldout"], dict) and _is_real(body["heldout"].get("mse"))
  ):
    raise ResultError(path, f"heldout must hold a numeric 'mse', got {body['heldout']!r}")
  return cls(
    **{k: body[k] for k in names if k in body},
    extra={k: v for k, v in body.items() if k not in names},
    schema=schema,
  )


def _check_cell(cell, kind: str, path: str) -> None:
  if not isinstance(cell, dict):
    raise ResultError(path, f"'cell' must be an object with {list(CELL_FIELDS)}, got {cell!r}")
  missing = [k for k in CELL_FIELDS if k not in cell]
  if missing:
    raise ResultError(path, f"'cell' lacks {missing}")
  unknown = sorted(set(cell) - set(CELL_FIELDS))
  if unknown:
    raise ResultError(path, f"'cell' has keys {unknown} outside {list(CELL_FIELDS)}")
  for k, t in CELL_FIELDS.items():
    if not (_is_int(cell[k]) if t is int else isinstance(cell[k], t)):
      raise ResultError(path, f"cell.{k} must be {t.__name__}, got {cell[k]!r}")
  if KIND_OF_METHOD.get(cell["method"]) != kind:
    raise ResultError(path, f"kind {kind!r} but cell.method {cell['method']!r}")


def json_default(o):
  """``json.dump``'s ``default``: numpy scalars and arrays as Python numbers and lists."""
  import numpy as np

  if isinstance(o, np.generic):
    return o.item()
  if isinstance(o, np.ndarray):
    return o.tolist()
  raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def to_jsonable(d: dict) -> dict:
  """Numpy scalars and arrays in a result dict as JSON numbers and lists.

  Args:
    d: a result dict.

  Returns:
    The same content as plain JSON types.
  """
  return json.loads(json.dumps(d, default=json_default))


def write(path: str, result) -> None:
  """Writes a typed result atomically (numpy values become JSON numbers and lists).

  Args:
    path: the destination file.
    result: a result of one of `KINDS`; it is checked as `read` would check it.
  """
  d = to_jsonable(result.to_dict())
  from_dict(d, path)  # what is written reads back
  atomic_io.write_json(path, d, indent=1, sort_keys=True)


def read(path: str, kind: type | None = None):
  """A result file, typed.

  Args:
    path: the file.
    kind: the class it must be (e.g. `PretrainResult`); None: any of `KINDS`.

  Returns:
    The result (`from_dict`), or None when the file does not exist; `ResultError` when it cannot
    be read or parsed, or is not a result of this schema.
  """
  try:
    with open(path) as f:
      text = f.read()
  except FileNotFoundError:
    return None
  except OSError as e:
    raise ResultError(path, f"cannot be read ({e.strerror or e})") from e
  try:
    d = json.loads(text)
  except ValueError as e:
    raise ResultError(path, f"is not valid JSON ({e}; a torn write or an edit?)") from e
  r = from_dict(d, path)
  if kind is not None and not isinstance(r, kind):
    raise ResultError(path, f"holds a {r.KIND} result, not a {kind.KIND} one")
  return r


def move_aside(path: str) -> str:
  """Renames an unreadable result out of the way (kept, never deleted).

  Args:
    path: the file.

  Returns:
    The new name: ``<path>.unreadable`` (``.unreadable.N`` when that exists).
  """
  dest, n = path + ".unreadable", 1
  while os.path.exists(dest):
    dest, n = f"{path}.unreadable.{n}", n + 1
  os.replace(path, dest)
  return dest


def cell_files(root: str) -> list[str]:
  """The cell result files under a directory (``.../seed<S>.json``, at any depth), sorted.

  Args:
    root: a workdir or its ``results/`` folder.

  Returns:
    The paths.
  """
  return sorted(glob.glob(os.path.join(root, "**", "seed*.json"), recursive=True))


def read_all(root: str) -> list[tuple[str, CellResult]]:
  """Every cell result under a directory.

  Args:
    root: a workdir or its ``results/`` folder.

  Returns:
    ``[(path, result)]`` in path order; one `ResultError` naming every file that does not read
    (the first five and a count).
  """
  out, bad = [], []
  for p in cell_files(root):
    try:
      r = read(p)
    except ResultError as e:
      bad.append(e)
      continue
    if r is not None:
      out.append((p, r))
  if bad:
    more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
    raise ResultError(
      bad[0].path if len(bad) == 1 else root,
      (bad[0].problem if len(bad) == 1 else f"{len(bad)} files do not read{more}: ")
      + ("" if len(bad) == 1 else " | ".join(str(e) for e in bad[:5])),
    )
  return out
