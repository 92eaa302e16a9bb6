"""What an entry point prints: its own bars and result lines, not the libraries' chatter.

Every ``main`` calls :func:`quiet` first. absl's ``--verbosity`` brings the chatter back:
0 (the default) shows warnings only and drops known-harmless ones; 1 shows every library's INFO;
2 and above are absl's own levels (DEBUG and finer).
"""

from __future__ import annotations

import logging
import os
import re
import warnings

# Libraries whose INFO lines land in the middle of the progress bars.
LIBRARY_LOGGERS = ("absl", "jax", "jaxlib", "orbax", "etils", "grain", "tensorflow", "matplotlib")

# Log records that say nothing a user can act on: jax probing platforms this machine does not
# have, orbax explaining that a synchronous save waits for its own thread.
HARMLESS_LOG_PATTERNS = (
  re.compile(r"Unable to initialize backend '"),
  re.compile(r"An NVIDIA GPU may be present on this machine, but a CUDA-enabled jaxlib"),
  re.compile(r"A Google TPU may be present on this machine, but either a TPU-enabled jaxlib"),
  re.compile(r"_SignalingThread\.join\(\) waiting for signals"),
)

# (message prefix, category, module regex) of warnings that say nothing a user can act on:
# MetaWorld's scripted experts saturate their P-controller on purpose (the env clips actions).
HARMLESS_WARNINGS = (("Constant(s) may be too high", UserWarning, r"metaworld\.policies"),)


def is_harmless(record: logging.LogRecord) -> bool:
  """Whether a log record is one of the known-harmless library messages.

  Args:
    record: a standard-library log record.

  Returns:
    True when its formatted message matches one of ``HARMLESS_LOG_PATTERNS``.
  """
  try:
    msg = record.getMessage()
  except Exception:  # a malformed record is not ours to judge: let the handler report it
    return False
  return any(p.search(msg) for p in HARMLESS_LOG_PATTERNS)


class HarmlessFilter(logging.Filter):
  """Drops the records :func:`is_harmless` names (attached to the root logger's handlers)."""

  def filter(self, record: logging.LogRecord) -> bool:
    """Whether to keep `record`.

    Args:
      record: a standard-library log record.

    Returns:
      False (drop) for a known-harmless record (`is_harmless`), else True.
    """
    return not is_harmless(record)


_FILTER = HarmlessFilter()


def _absl_verbosity() -> int:
  """The ``--verbosity`` the user gave (0 when absent or flags are not parsed)."""
  from absl import flags

  try:
    flag = flags.FLAGS["verbosity"]
  except KeyError:
    return 0
  return int(flag.value) if flag.present and flags.FLAGS.is_parsed() else 0


def quiet(verbosity: int | None = None) -> int:
  """Sets library log levels and warning filters for an entry point.

  Call it first in ``main`` (after absl parsed the flags), before jax or TensorFlow initialise
  a backend: ``TF_CPP_MIN_LOG_LEVEL`` is read by their C++ logging once. An environment value
  the user set wins.

  Args:
    verbosity: 0 (quiet: warnings only, harmless ones dropped), 1 (library INFO), >= 2 (absl's
      DEBUG and finer). None reads absl's ``--verbosity`` flag, 0 when it was not given.

  Returns:
    The verbosity applied (what subprocesses should be passed as ``--verbosity``).
  """
  from absl import logging as absl_logging

  v = _absl_verbosity() if verbosity is None else int(verbosity)
  root = logging.getLogger()
  if v <= 0:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    absl_logging.set_verbosity(absl_logging.WARNING)
    root.setLevel(logging.WARNING)  # also when absl's handler is not installed (library use)
    for name in LIBRARY_LOGGERS:
      logging.getLogger(name).setLevel(logging.WARNING)
    for h in root.handlers + [absl_logging.get_absl_handler()]:
      if _FILTER not in h.filters:
        h.addFilter(_FILTER)
    pyw = [os.environ["PYTHONWARNINGS"]] if os.environ.get("PYTHONWARNINGS") else []
    for prefix, category, module in HARMLESS_WARNINGS:
      warnings.filterwarnings("ignore", message=re.escape(prefix), category=category, module=module)
      # Worker processes started by "spawn" do not inherit filters, only the environment.
      entry = f"ignore:{prefix}:{category.__name__}"
      if entry not in ",".join(pyw):
        pyw.append(entry)
    os.environ["PYTHONWARNINGS"] = ",".join(pyw)
  else:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "0")
    absl_logging.set_verbosity(absl_logging.INFO if v == 1 else v)
    if v == 1:
      root.setLevel(logging.INFO)
    for name in LIBRARY_LOGGERS:
      logging.getLogger(name).setLevel(logging.NOTSET)
    for h in root.handlers + [absl_logging.get_absl_handler()]:
      h.removeFilter(_FILTER)
  return v
