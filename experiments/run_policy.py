r"""Replay recorded observations through a saved policy at a fixed control rate.

  python -m experiments.run_policy --policy=runs/eval/results/CELL.policy.msgpack \
      --source=demos:demos/metaworld/drawer-open --hz=10 [--output=actions.npz] [--max_steps=200]
  python -m experiments.run_policy --policy=P --source=rlds:/data/my_robot/1.0.0 \
      --camera_map=top_cap2=wrist_image --proprio_key=state --hz=10

Prints per-step latency (p50/p95/p99), missed deadlines and skipped ticks; ``--output`` (.npz or
.json) gets the actions, their episode/step indices, latencies and missed flags (atomic). The loop
is `vipro_jax.deploy.control_loop`, which a robot driver calls with its own camera and command
functions. The recorded episodes are read into memory before the loop starts (``--max_steps``
bounds what is read), so a step's latency is the policy's, not the file's.
"""

from __future__ import annotations

import json
import os
from typing import Iterable

from absl import flags

_POLICY = flags.DEFINE_string("policy", None, "A *.policy.msgpack written by --save_policy.")
_SOURCE = flags.DEFINE_string("source", None, "demos:DIR (the project's demos) or rlds:DIR.")
_HZ = flags.DEFINE_float("hz", 10.0, "Control rate (> 0).", lower_bound=1e-9)
_OUTPUT = flags.DEFINE_string("output", None, "Write actions here (.npz or .json).")
_MAX_STEPS = flags.DEFINE_integer(
  "max_steps", None, "Stop after this many steps (>= 1; default: every step).", lower_bound=1
)
_CAMERA_MAP = flags.DEFINE_string(
  "camera_map", "", "POLICY_CAMERA=SOURCE_KEY,... where the source names its images differently."
)
_SPLIT = flags.DEFINE_string("split", "train", "rlds: the split.")
_PROPRIO_KEY = flags.DEFINE_string("proprio_key", None, "rlds: the proprio feature key.")
_ACTION_KEY = flags.DEFINE_string("action_key", None, "rlds: the action feature key.")
flags.mark_flags_as_required(["policy", "source"])


def load_episodes(episodes: Iterable[dict], max_steps: int | None = None) -> list[dict]:
  """Reads the recorded episodes into memory before the loop starts: a file read is not a
  control step's latency (on a robot the next frame is already there).

  Args:
    episodes: the source's episodes (`vipro_jax.deploy.loop.source_episodes`).
    max_steps: stop reading once the episodes hold this many steps (None: read them all).

  Returns:
    The episodes, as a list.
  """
  out, steps = [], 0
  for ep in episodes:
    out.append(ep)
    steps += len(ep["proprio"])
    if max_steps is not None and steps >= max_steps:
      break
  return out


def check_args() -> None:
  """The checks that need no jax and no file read beyond a stat (before any work).

  Returns:
    None; ValueError or FileNotFoundError naming the flag.
  """
  if not os.path.isfile(_POLICY.value):
    raise FileNotFoundError(f"--policy={_POLICY.value!r} is not a file")
  kind, _, path = _SOURCE.value.partition(":")
  if kind not in ("demos", "rlds") or not path:
    raise ValueError(f"--source must be demos:DIR or rlds:DIR, got {_SOURCE.value!r}")
  if not os.path.isdir(path):
    raise FileNotFoundError(f"--source={_SOURCE.value!r}: {path!r} is not a directory")
  if _OUTPUT.value:
    if not _OUTPUT.value.endswith((".npz", ".json")):
      raise ValueError(f"--output={_OUTPUT.value!r} must end in .npz or .json")
    parent = os.path.dirname(os.path.abspath(_OUTPUT.value))
    if not os.path.isdir(parent):
      raise FileNotFoundError(f"--output={_OUTPUT.value!r}: {parent!r} is not a directory")


def main(argv):
  del argv
  from vipro_jax import verbosity

  verbosity.quiet()
  check_args()
  from vipro_jax.deploy import Policy, loop

  kind, _ = loop.parse_source(_SOURCE.value)
  camera_map = loop.parse_camera_map(_CAMERA_MAP.value)
  reader = None
  if kind == "rlds":
    from vipro_jax.data import rlds  # imported here, in the main thread, only for rlds sources

    reader = rlds.iter_episodes
  policy = Policy.load(_POLICY.value)
  episodes = loop.source_episodes(
    _SOURCE.value,
    policy.cameras,
    camera_map,
    rlds_iter_episodes=reader,
    split=_SPLIT.value,
    proprio_key=_PROPRIO_KEY.value,
    action_key=_ACTION_KEY.value,
  )
  _, summary = loop.replay(
    policy,
    load_episodes(episodes, _MAX_STEPS.value),
    _HZ.value,
    camera_map=camera_map,
    max_steps=_MAX_STEPS.value,
    output=_OUTPUT.value,
  )
  print(json.dumps(summary, indent=1))


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(main)
