"""The evaluation protocol's bookkeeping: cells (one independent unit of the sweep), deterministic
enumeration, seed groups, round-robin shards of groups, and atomic result files under
``<workdir>/results/<cell_id>.json``.
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any, Iterable, Sequence

from vipro_jax import atomic_io, results

PAPER_SEEDS = (100, 125, 150)
PAPER_DEMOS = (5, 10, 25)


def _safe(s: str) -> str:
  return re.sub(r"[^A-Za-z0-9._+=-]+", "_", str(s)).strip("_") or "_"


@dataclasses.dataclass(frozen=True, order=True)
class Cell:
  """(method, encoder label, suite, task, camera, seed, num_demos). ``cell_id`` is a stable,
  path-safe string; the cell's ``best_success`` is the max over its evaluation points of the
  success rate (0-1)."""

  method: str  # "bc" | "ppo" | "offline"
  encoder: str  # label (the table row), e.g. "vipro", "IN-sup", "scratch", "state"
  suite: str
  task: str
  camera: str
  num_demos: int
  seed: int

  @property
  def cell_id(self) -> str:
    """Returns: ``method/encoder/suite/task/camera/demosN/seedS``, the result's relative path."""
    return "/".join(
      [
        _safe(self.method),
        _safe(self.encoder),
        _safe(self.suite),
        _safe(self.task),
        _safe(self.camera),
        f"demos{int(self.num_demos)}",
        f"seed{int(self.seed)}",
      ]
    )

  @property
  def group_key(self) -> tuple:
    """Returns: the fields shared by the cells that train together (all but the seed)."""
    return (self.method, self.encoder, self.suite, self.task, self.camera, self.num_demos)

  def to_dict(self) -> dict:
    """Returns: the fields as a plain dict (stored in each result as ``"cell"``)."""
    return dataclasses.asdict(self)


def enumerate_cells(
  method: str,
  encoders: Sequence[str],
  suites: dict[str, dict],
  seeds: Sequence[int] = PAPER_SEEDS,
  demos: Sequence[int] = PAPER_DEMOS,
) -> list[Cell]:
  """Every cell of a sweep, in a deterministic order (encoder-major).

  Args:
    method: ``"bc"`` or ``"ppo"``.
    encoders: encoder labels.
    suites: ``{suite: {"tasks": [...], "cameras": [...]}}``.
    seeds: training seeds.
    demos: demonstration-set sizes.

  Returns:
    The list of `Cell`.
  """
  cells = []
  for enc in encoders:
    for suite in sorted(suites):
      spec = suites[suite]
      for task in spec["tasks"]:
        for cam in spec["cameras"]:
          for n in demos:
            for s in seeds:
              cells.append(Cell(method, enc, suite, task, cam, int(n), int(s)))
  if len({c.cell_id for c in cells}) != len(cells):
    raise ValueError("enumerate_cells: duplicate cells (repeated encoder/task/camera/seed/demos?)")
  return cells


def group_cells(cells: Iterable[Cell]) -> list[list[Cell]]:
  """Cells that differ only in seed (trained together in one vmap), in first-seen order.

  Args:
    cells: the cells.

  Returns:
    A list of groups (lists of `Cell`).
  """
  groups: dict[tuple, list[Cell]] = {}
  for c in cells:
    groups.setdefault(c.group_key, []).append(c)
  return list(groups.values())


def parse_shard(text: str | None, environ: dict | None = None) -> tuple[int, int]:
  """The shard this worker runs.

  Args:
    text: ``"i/n"`` (``--shard``), or None.
    environ: environment (default ``os.environ``); with ``text`` None, SLURM_ARRAY_TASK_ID /
      SLURM_ARRAY_TASK_COUNT (and SLURM_ARRAY_TASK_MIN) are used when set.

  Returns:
    ``(i, n)`` with 0 <= i < n; ``(0, 1)`` when nothing is set.
  """
  environ = os.environ if environ is None else environ
  if text:
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m:
      raise ValueError(f"--shard={text!r}: expected i/n with 0 <= i < n, e.g. 0/4")
    i, n = int(m.group(1)), int(m.group(2))
  elif "SLURM_ARRAY_TASK_ID" in environ:
    tid = int(environ["SLURM_ARRAY_TASK_ID"])
    lo = int(environ.get("SLURM_ARRAY_TASK_MIN", 0))
    if "SLURM_ARRAY_TASK_COUNT" not in environ:
      raise ValueError(
        "SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not; pass --shard=i/n"
      )
    i, n = tid - lo, int(environ["SLURM_ARRAY_TASK_COUNT"])
  else:
    return 0, 1
  if not 0 <= i < n:
    raise ValueError(f"shard {i}/{n}: need 0 <= i < n")
  return i, n


def shard(groups: Sequence[Any], index: int, count: int) -> list[Any]:
  """Every ``count``-th group from ``index`` (round-robin split over workers).

  Args:
    groups: the groups.
    index: this worker's index.
    count: the number of workers.

  Returns:
    This worker's groups.
  """
  return [g for k, g in enumerate(groups) if k % count == index]


def result_path(workdir: str, cell: Cell) -> str:
  """Where a cell's result JSON lives.

  Args:
    workdir: the evaluation workdir.
    cell: the cell.

  Returns:
    ``workdir/results/<cell_id>.json``.
  """
  return os.path.join(workdir, "results", cell.cell_id + ".json")


def atomic_write_json(path: str, obj: Any) -> None:
  """Atomically write a result JSON (numpy scalars and arrays become JSON numbers and lists).

  Args:
    path: the destination file.
    obj: the result dict.

  Returns:
    None.
  """
  atomic_io.write_json(path, obj, indent=1, sort_keys=True, default=results.json_default)


def write_result(path: str, result: dict) -> None:
  """Writes a cell's result dict as its typed result (`vipro_jax.results.write`).

  Args:
    path: the destination (`result_path`).
    result: the result dict (``"cell"`` and the fields of its kind); a `results.ResultError` when
      it is not a result of the current schema.
  """
  results.write(path, results.from_dict(results.to_jsonable(result), path))


def read_result(path: str) -> dict | None:
  """A finished result as a dict (`vipro_jax.results.read`, then ``to_dict``).

  Args:
    path: a result JSON.

  Returns:
    The result dict (with ``"cell"``, ``"schema"``, ``"kind"`` and ``"best_success"``, or
    ``"heldout"`` for an offline cell), None when the file does not exist (the cell is to run);
    `results.ResultError` naming the file and the problem when it exists and does not read.
  """
  r = results.read(path)
  return None if r is None else _view(r)


def _view(r) -> dict:
  d = r.to_dict()
  d.setdefault("cell_id", Cell(**d["cell"]).cell_id)  # brax PPO results do not store it
  return d


def is_done(workdir: str, cell: Cell) -> bool:
  """Whether a cell has a result.

  Args:
    workdir: the evaluation workdir.
    cell: the cell.

  Returns:
    True when its result JSON exists and reads (`read_result`; an unreadable one raises).
  """
  return read_result(result_path(workdir, cell)) is not None


def load_results(results_dir: str) -> list[dict]:
  """Every cell result under ``results_dir`` (``.../seed<S>.json``, recursively), by cell id.

  Args:
    results_dir: a workdir or its ``results/`` folder.

  Returns:
    The result dicts; `results.ResultError` naming every file that does not read.
  """
  out = [_view(r) for _, r in results.read_all(results_dir)]
  out.sort(key=lambda r: r["cell_id"])
  return out
