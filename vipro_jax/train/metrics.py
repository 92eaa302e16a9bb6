"""Metric sinks: JSON lines (always) and TensorBoard (tensorboardX, when installed).

``MetricWriter(workdir)``: ``write(step, {name: float})`` appends ``{"step": s, ...}`` to
``workdir/metrics.jsonl`` and the same scalars to ``workdir/tb``; ``close()``.
"""

from __future__ import annotations

import json
import math
import os
import time


class MetricWriter:
  def __init__(self, workdir: str, tensorboard: bool = True):
    os.makedirs(workdir, exist_ok=True)
    self.path = os.path.join(workdir, "metrics.jsonl")
    self._file = open(self.path, "a", buffering=1)
    self._tb = None
    if tensorboard:
      try:
        from tensorboardX import SummaryWriter

        self._tb = SummaryWriter(os.path.join(workdir, "tb"))
      except ImportError:  # pragma: no cover
        self._tb = None

  def write(self, step: int, scalars: dict) -> None:
    """Appends one row to ``metrics.jsonl`` (non-finite values as strings) and to TensorBoard.

    Args:
      step: the step.
      scalars: ``{name: scalar}``.
    """
    row = {"step": int(step), "time": round(time.time(), 3)}
    for k, v in scalars.items():
      v = float(v)
      row[k] = v if math.isfinite(v) else str(v)
      if self._tb is not None:
        self._tb.add_scalar(k, v, int(step))
    self._file.write(json.dumps(row) + "\n")

  def close(self) -> None:
    self._file.close()
    if self._tb is not None:
      self._tb.close()


def read_metrics(workdir: str) -> list[dict]:
  """The logged metric rows of a run.

  Args:
    workdir: the run directory.

  Returns:
    The rows of ``workdir/metrics.jsonl`` ([] when absent).
  """
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]
