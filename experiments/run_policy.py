r"""Replay recorded observations through a saved policy at a fixed control rate.

  python -m experiments.run_policy --policy=runs/eval/results/CELL.policy.msgpack \
      --source=demos:demos/metaworld/drawer-open --hz=10 [--output=actions.npz] [--max_steps=200]
  python -m experiments.run_policy --policy=P --source=rlds:/data/my_robot/1.0.0 \
      --camera_map=top_cap2=wrist_image --proprio_key=state --hz=10

Prints per-step latency (p50/p95/p99), missed deadlines and skipped ticks; ``--output`` (.npz or
.json) gets the actions, their episode/step indices, latencies and missed flags (atomic). The loop
is `vipro_jax.deploy.control_loop`, which a robot driver calls with its own camera and command
functions.
"""

from __future__ import annotations

import json

from absl import flags

_POLICY = flags.DEFINE_string("policy", None, "A *.policy.msgpack written by --save_policy.")
_SOURCE = flags.DEFINE_string("source", None, "demos:DIR (the project's demos) or rlds:DIR.")
_HZ = flags.DEFINE_float("hz", 10.0, "Control rate.")
_OUTPUT = flags.DEFINE_string("output", None, "Write actions here (.npz or .json).")
_MAX_STEPS = flags.DEFINE_integer("max_steps", None, "Stop after this many steps.")
_CAMERA_MAP = flags.DEFINE_string(
  "camera_map", "", "POLICY_CAMERA=SOURCE_KEY,... where the source names its images differently."
)
_SPLIT = flags.DEFINE_string("split", "train", "rlds: the split.")
_PROPRIO_KEY = flags.DEFINE_string("proprio_key", None, "rlds: the proprio feature key.")
_ACTION_KEY = flags.DEFINE_string("action_key", None, "rlds: the action feature key.")
flags.mark_flags_as_required(["policy", "source"])


def main(argv):
  del argv
  from vipro_jax import verbosity

  verbosity.quiet()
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
    episodes,
    _HZ.value,
    camera_map=camera_map,
    max_steps=_MAX_STEPS.value,
    output=_OUTPUT.value,
  )
  print(json.dumps(summary, indent=1))


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(main)
