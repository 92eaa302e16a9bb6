"""Demonstrations: writer (make_demos), on-disk format, resume, determinism and load_demos."""

import json
import os

import numpy as np
import pytest

from data_prep import make_demos
from vipro_jax.data import demos as demo_io
from vipro_jax.envs.metaworld import core as M

TASK = "drawer-open"
CAM = "left_cap2"


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("demos"))
  make_demos.make_task_demos(
    "metaworld",
    TASK,
    root,
    num_demos=2,
    seed=3,
    cameras=[CAM],
    image_size=32,
    num_envs=2,
    progress=False,
  )
  return root


def test_format_and_manifest(demo_root):
  tdir = os.path.join(demo_root, "metaworld", TASK)
  with open(os.path.join(tdir, "manifest.json")) as f:
    man = json.load(f)
  assert man["num_demos"] == 2 and len(man["episodes"]) == 2 and man["complete"]
  assert man["attempts"] == 2 + man["failures"] and man["cameras"] == [CAM]
  assert man["image_size"] == 32 and man["seed"] == 3
  for k, e in enumerate(man["episodes"]):
    assert e["file"] == f"episode_{k}.npz" and e["success"] and e["length"] == 500
    assert e["seed"] == demo_io.episode_seed(3, "metaworld", TASK, e["attempt"])
    with np.load(os.path.join(tdir, e["file"])) as z:
      assert z[f"pixels_{CAM}"].shape == (500, 32, 32, 3) and z[f"pixels_{CAM}"].dtype == np.uint8
      assert z["proprio"].shape == (500, 4) and z["state"].shape == (500, 39)
      assert z["actions"].shape == (500, 4) and z["rewards"].shape == (500,)
      assert z["success"].dtype == bool and z["success"][-1]
      np.testing.assert_array_equal(z["proprio"], z["state"][:, :4])
      # The first state is the start metaworld's own env produces from the recorded seed.
      ref = M.make_reference_env(TASK)
      np.testing.assert_allclose(
        z["state"][0], M.reference_reset(ref, e["seed"]), rtol=1e-6, atol=1e-6
      )
      ref.close()


def test_load_demos_and_errors(demo_root):
  d = demo_io.load_demos(demo_root, "metaworld", TASK, cameras=[CAM], num_demos=2)
  assert d["pixels"][CAM].shape == (2, 500, 32, 32, 3)
  assert d["actions"].shape == (2, 500, 4) and d["success"][:, -1].all()
  assert np.abs(d["actions"]).max() <= 1.0
  with pytest.raises(ValueError, match="asked for 5 demos"):
    demo_io.load_demos(demo_root, "metaworld", TASK, cameras=[CAM], num_demos=5)
  with pytest.raises(ValueError, match="top_cap2"):
    demo_io.load_demos(demo_root, "metaworld", TASK, cameras=["top_cap2"], num_demos=1)
  with pytest.raises(FileNotFoundError, match="make_demos"):
    demo_io.load_demos(demo_root, "metaworld", "hammer", cameras=[CAM], num_demos=1)


def test_resume_and_determinism(demo_root, tmp_path):
  tdir = os.path.join(demo_root, "metaworld", TASK)
  before = demo_io.read_manifest(tdir)
  mtime = os.path.getmtime(os.path.join(tdir, "episode_0.npz"))
  # Asking for the same number again does nothing; other settings are refused.
  man = make_demos.make_task_demos(
    "metaworld", TASK, demo_root, num_demos=2, seed=3, cameras=[CAM], image_size=32, progress=False
  )
  assert man["attempts"] == before["attempts"]
  with pytest.raises(ValueError, match="seed"):
    make_demos.make_task_demos(
      "metaworld",
      TASK,
      demo_root,
      num_demos=2,
      seed=4,
      cameras=[CAM],
      image_size=32,
      progress=False,
    )
  # Same seed, other batch size, no pixels -> same episodes (state and actions).
  other = str(tmp_path)
  man2 = make_demos.make_task_demos(
    "metaworld",
    TASK,
    other,
    num_demos=2,
    seed=3,
    cameras=[CAM],
    image_size=32,
    pixels=False,
    num_envs=1,
    progress=False,
  )
  assert [e["seed"] for e in man2["episodes"]] == [e["seed"] for e in before["episodes"]]
  a = demo_io.load_demos(demo_root, "metaworld", TASK, num_demos=2, load_pixels=False)
  b = demo_io.load_demos(other, "metaworld", TASK, num_demos=2, load_pixels=False)
  for k in demo_io.ARRAY_KEYS:
    np.testing.assert_array_equal(a[k], b[k])
  # Resuming with more demos continues from the next attempt and keeps the first two.
  man3 = make_demos.make_task_demos(
    "metaworld",
    TASK,
    other,
    num_demos=3,
    seed=3,
    cameras=[CAM],
    image_size=32,
    pixels=False,
    num_envs=1,
    progress=False,
  )
  assert len(man3["episodes"]) == 3 and man3["episodes"][:2] == man2["episodes"]
  assert man3["episodes"][2]["attempt"] >= man2["attempts"]
  with pytest.raises(ValueError, match="no_pixels"):
    demo_io.load_demos(other, "metaworld", TASK, cameras=[CAM], num_demos=1)
  assert os.path.getmtime(os.path.join(tdir, "episode_0.npz")) == mtime


def test_episode_seeds_distinct():
  seeds = {demo_io.episode_seed(0, "metaworld", t, a) for t in M.TASKS for a in range(50)}
  assert len(seeds) == 250


def test_kitchen_demos_through_the_batched_expert(tmp_path):
  """make_expert('kitchen') batches the kitchen owner's controller over the native env."""
  man = make_demos.make_task_demos(
    "kitchen",
    "light_on",
    str(tmp_path),
    num_demos=1,
    seed=0,
    cameras=["left_cap2"],
    pixels=False,
    num_envs=1,
    max_attempts=3,
    progress=False,
  )
  assert len(man["episodes"]) == 1 and man["horizon"] == 50
  d = demo_io.load_demos(str(tmp_path), "kitchen", "light_on", num_demos=1, load_pixels=False)
  assert d["actions"].shape == (1, 50, 9) and d["proprio"].shape == (1, 50, 9)
  assert np.abs(d["actions"]).max() <= 1.0
  assert d["success"][0, -1]  # kitchen info["success"]: solved on > 5 steps so far
  assert d["success"][0].sum() >= 1 and not d["success"][0, :5].any()


def test_action_noise_records_clean_actions_and_executes_noisy_ones(tmp_path):
  """--action_noise (DART): the env executes clip(a + noise) on the 7 arm dims, the demo records a.

  Replaying the recorded actions WITH the attempt's noise stream reproduces the recorded states
  exactly; replaying them without noise does not. Old manifests (no key) resume as noise 0; another
  noise level is refused."""
  from vipro_jax import envs

  task, root = "knob1_on", str(tmp_path / "noisy")
  man = make_demos.make_task_demos(
    "kitchen",
    task,
    root,
    num_demos=1,
    seed=0,
    cameras=["left_cap2"],
    pixels=False,
    num_envs=2,
    max_attempts=6,
    progress=False,
    action_noise=0.3,
  )
  assert man["action_noise"] == 0.3 and len(man["episodes"]) == 1
  d = demo_io.load_demos(root, "kitchen", task, num_demos=1, load_pixels=False)
  seed = int(d["seeds"][0])
  env = envs.make("kitchen", task, cameras=["left_cap2"], num_envs=1, render=False)
  try:
    noisy = make_demos.NoisyActionEnv(env, 0.3, make_demos.NOISE_DIMS["kitchen"])
    for replay_env, same in ((noisy, True), (env, False)):
      obs = replay_env.reset([seed])
      states = [obs["state"][0]]
      for t in range(49):
        obs, _, _, _ = replay_env.step(d["actions"][:, t])
        states.append(obs["state"][0])
      states = np.stack(states)
      if same:
        np.testing.assert_array_equal(states, d["state"][0])
      else:
        assert np.abs(states - d["state"][0]).max() > 1e-3
  finally:
    env.close()
  # The gripper dims were not perturbed: the recorded finger actions are the expert's +-1.
  assert set(np.unique(d["actions"][0, :, 7:])) <= {-1.0, 1.0}
  with pytest.raises(ValueError, match="action_noise"):
    make_demos.make_task_demos(
      "kitchen",
      task,
      root,
      num_demos=2,
      seed=0,
      cameras=["left_cap2"],
      pixels=False,
      num_envs=2,
      max_attempts=6,
      progress=False,
      action_noise=0.1,
    )
  # A manifest from before the option (no "action_noise" key) resumes with the default 0.
  clean = str(tmp_path / "clean")
  make_demos.make_task_demos(
    "kitchen",
    task,
    clean,
    num_demos=1,
    seed=0,
    cameras=["left_cap2"],
    pixels=False,
    num_envs=1,
    max_attempts=3,
    progress=False,
  )
  path = os.path.join(demo_io.task_dir(clean, "kitchen", task), demo_io.MANIFEST)
  old = demo_io.read_manifest(demo_io.task_dir(clean, "kitchen", task))
  assert old["action_noise"] == 0.0
  del old["action_noise"]
  demo_io.write_manifest(path, old)
  man2 = make_demos.make_task_demos(
    "kitchen",
    task,
    clean,
    num_demos=2,
    seed=0,
    cameras=["left_cap2"],
    pixels=False,
    num_envs=1,
    max_attempts=4,
    progress=False,
  )
  assert len(man2["episodes"]) == 2 and man2["episodes"][0] == old["episodes"][0]
  # Noise-free and noisy demos of the same start seed share the start, then differ.
  c = demo_io.load_demos(clean, "kitchen", task, num_demos=2, load_pixels=False)
  k = [int(s) for s in c["seeds"]].index(seed) if seed in [int(s) for s in c["seeds"]] else None
  if k is not None:
    np.testing.assert_array_equal(c["state"][k, 0], d["state"][0, 0])
    assert np.abs(c["state"][k] - d["state"][0]).max() > 1e-3
