"""Demonstrations: writer (make_demos), on-disk format, resume, determinism and load_demos."""

import json
import os

import numpy as np
import pytest

from data_prep import make_demos
from vipro_jax.data import demos as demo_io
from vipro_jax.envs import metaworld as M

TASK = "drawer-open"
CAM = "left_cap2"


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("demos"))
  make_demos.make_task_demos("metaworld", TASK, root, num_demos=2, seed=3, cameras=[CAM],
                             image_size=32, num_envs=2, progress=False)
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
      np.testing.assert_allclose(z["state"][0], M.reference_reset(ref, e["seed"]), rtol=1e-6,
                                 atol=1e-6)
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
  man = make_demos.make_task_demos("metaworld", TASK, demo_root, num_demos=2, seed=3,
                                   cameras=[CAM], image_size=32, progress=False)
  assert man["attempts"] == before["attempts"]
  with pytest.raises(ValueError, match="seed"):
    make_demos.make_task_demos("metaworld", TASK, demo_root, num_demos=2, seed=4, cameras=[CAM],
                               image_size=32, progress=False)
  # Same seed, other batch size, no pixels -> same episodes (state and actions).
  other = str(tmp_path)
  man2 = make_demos.make_task_demos("metaworld", TASK, other, num_demos=2, seed=3, cameras=[CAM],
                                    image_size=32, pixels=False, num_envs=1, progress=False)
  assert [e["seed"] for e in man2["episodes"]] == [e["seed"] for e in before["episodes"]]
  a = demo_io.load_demos(demo_root, "metaworld", TASK, num_demos=2, load_pixels=False)
  b = demo_io.load_demos(other, "metaworld", TASK, num_demos=2, load_pixels=False)
  for k in demo_io.ARRAY_KEYS:
    np.testing.assert_array_equal(a[k], b[k])
  # Resuming with more demos continues from the next attempt and keeps the first two.
  man3 = make_demos.make_task_demos("metaworld", TASK, other, num_demos=3, seed=3, cameras=[CAM],
                                    image_size=32, pixels=False, num_envs=1, progress=False)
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
  man = make_demos.make_task_demos("kitchen", "light_on", str(tmp_path), num_demos=1, seed=0,
                                   cameras=["left_cap2"], pixels=False, num_envs=1,
                                   max_attempts=3, progress=False)
  assert len(man["episodes"]) == 1 and man["horizon"] == 50
  d = demo_io.load_demos(str(tmp_path), "kitchen", "light_on", num_demos=1, load_pixels=False)
  assert d["actions"].shape == (1, 50, 9) and d["proprio"].shape == (1, 50, 9)
  assert np.abs(d["actions"]).max() <= 1.0
  assert d["success"][0, -1]          # kitchen info["success"]: solved on > 5 steps so far
  assert d["success"][0].sum() >= 1 and not d["success"][0, :5].any()
