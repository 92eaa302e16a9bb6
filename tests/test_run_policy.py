"""experiments.run_policy: the recorded episodes are read before the control loop starts, so the
first step's latency is the policy's, not the episode file's."""

import time

import numpy as np

from experiments import run_policy
from vipro_jax.deploy import loop


class _FakePolicy:
  cameras = ("cam",)

  def act(self, images, proprio):
    return np.zeros(2, np.float32)


def _slow_episodes(n, steps, read_s):
  for i in range(n):
    time.sleep(read_s)  # the file read of one episode
    yield {
      "images": {"cam": np.zeros((steps, 8, 8, 3), np.uint8)},
      "proprio": np.zeros((steps, 3), np.float32),
      "actions": None,
      "name": f"ep{i}",
    }


def test_episode_reads_are_not_counted_as_step_latency():
  report, summary = loop.replay(
    _FakePolicy(), run_policy.load_episodes(_slow_episodes(2, 4, 0.3)), hz=50.0
  )
  assert report.num_steps == 8 and summary["episodes"] == 2
  assert report.latency_s.max() < 0.1 and not report.missed.any(), report.latency_s
  # Read inside the loop (as before), each episode's first step carried its file read.
  late, _ = loop.replay(_FakePolicy(), _slow_episodes(2, 4, 0.3), hz=50.0)
  assert late.latency_s[0] >= 0.3 and late.missed[0]


def test_max_steps_bounds_what_is_read():
  eps = run_policy.load_episodes(_slow_episodes(5, 4, 0.0), max_steps=6)
  assert len(eps) == 2
