"""RLDS in and out: export -> tfds.builder_from_directory -> import round trip, key errors, resumable
import, a foreign-layout dataset, the TFRecord-without-TensorFlow error and load_demos(pad=True)."""

import importlib.util
import json
import os
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds
from tensorflow_datasets.core import naming

from data_prep import export_rlds, import_rlds
from vipro_jax.data import demos as demo_io
from vipro_jax.data import rlds
from vipro_jax.data.example_proto import Example

CAMS = ("top", "wrist")
LENGTHS = (3, 5, 4)
TASK = "drawer-open"


def _episode(rng, T, h=16, w=24):
  return {
    "pixels_top": rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8),
    "pixels_wrist": rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8),
    "proprio": rng.standard_normal((T, 4)).astype(np.float32),
    "state": rng.standard_normal((T, 7)).astype(np.float32),
    "actions": rng.uniform(-1, 1, (T, 4)).astype(np.float32),
    "rewards": rng.uniform(0, 1, T).astype(np.float32),
    "success": np.arange(T) >= T - 2,
  }


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
  """A simulated-style demo set with unequal episode lengths, written with demos.py's writer."""
  root = str(tmp_path_factory.mktemp("demos"))
  tdir = demo_io.task_dir(root, "metaworld", TASK)
  man = demo_io.new_manifest("metaworld", TASK, 7, len(LENGTHS), CAMS, 16, True, max(LENGTHS))
  rng = np.random.default_rng(0)
  eps = []
  for k, T in enumerate(LENGTHS):
    ep = _episode(rng, T)
    demo_io.write_episode(os.path.join(tdir, demo_io.episode_file(k)), ep)
    man["episodes"].append({"file": demo_io.episode_file(k), "seed": 100 + k, "length": T})
    eps.append(ep)
  man["complete"] = True
  demo_io.write_manifest(os.path.join(tdir, demo_io.MANIFEST), man)
  return root, eps


@pytest.fixture(scope="module")
def exported(demos, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("rlds"))
  res = export_rlds.export(demos[0], out, episodes_per_shard=2, progress=False)
  assert res["num_episodes"] == 3 and res["shard_lengths"] == [2, 1]
  return out


def test_tfds_reads_export(demos, exported):
  """TFDS itself (no reader of ours) sees RLDS episodes with the demos' content."""
  _, eps = demos
  b = tfds.builder_from_directory(exported)
  assert b.info.splits["train"].num_examples == 3
  src = b.as_data_source("train")
  for k, ep in enumerate(eps):
    e = src[k]
    T = LENGTHS[k]
    assert len(e["steps"]) == T
    assert e["episode_metadata"]["task"] == TASK.encode()
    assert e["episode_metadata"]["seed"] == 100 + k
    for t in range(T):
      s = e["steps"][t]
      np.testing.assert_array_equal(s["observation"]["wrist"], ep["pixels_wrist"][t])
      np.testing.assert_array_equal(s["action"], ep["actions"][t])
      assert bool(s["is_first"]) == (t == 0) and bool(s["is_last"]) == (t == T - 1)
      assert not s["is_terminal"] and s["discount"] == 1.0
      assert s["language_instruction"] == b"drawer open"


def test_round_trip_exact(demos, exported, tmp_path):
  root, eps = demos
  man = import_rlds.import_dataset(exported, str(tmp_path), task=TASK, progress=False)
  assert man["complete"] and man["cameras"] == list(CAMS) and man["success_from"] == "success"
  assert [e["length"] for e in man["episodes"]] == list(LENGTHS)
  assert [e["source_index"] for e in man["episodes"]] == [0, 1, 2]
  assert all(e["language"] == "drawer open" for e in man["episodes"])
  with pytest.raises(ValueError, match="pad=True"):
    demo_io.load_demos(str(tmp_path), "rlds", TASK, cameras=CAMS)
  got = demo_io.load_demos(str(tmp_path), "rlds", TASK, cameras=CAMS, pad=True)
  ref = demo_io.load_demos(root, "metaworld", TASK, cameras=CAMS, pad=True)
  np.testing.assert_array_equal(got["lengths"], LENGTHS)
  for key in demo_io.ARRAY_KEYS:
    np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
  for c in CAMS:
    np.testing.assert_array_equal(got["pixels"][c], ref["pixels"][c])
  tdir = demo_io.task_dir(str(tmp_path), "rlds", TASK)
  for k, T in enumerate(LENGTHS):
    with np.load(os.path.join(tdir, demo_io.episode_file(k))) as z:
      np.testing.assert_array_equal(z["is_first"], np.arange(T) == 0)
      np.testing.assert_array_equal(z["is_last"], np.arange(T) == T - 1)
      assert str(z["language"]) == "drawer open"
  # A finished import is skipped.
  again = import_rlds.import_dataset(exported, str(tmp_path), task=TASK, progress=False)
  assert again == man


def test_load_demos_pad(demos):
  root, eps = demos
  with pytest.raises(ValueError, match="different lengths"):
    demo_io.load_demos(root, "metaworld", TASK, cameras=["top"])
  d = demo_io.load_demos(root, "metaworld", TASK, cameras=["top"], pad=True)
  assert d["actions"].shape == (3, 5, 4) and d["pixels"]["top"].shape == (3, 5, 16, 24, 3)
  np.testing.assert_array_equal(d["lengths"], LENGTHS)
  np.testing.assert_array_equal(d["seeds"], [100, 101, 102])
  for k, T in enumerate(LENGTHS):
    np.testing.assert_array_equal(d["actions"][k, :T], eps[k]["actions"])
    np.testing.assert_array_equal(d["pixels"]["top"][k, :T], eps[k]["pixels_top"])
    assert not d["actions"][k, T:].any() and not d["success"][k, T:].any()
    assert not d["pixels"]["top"][k, T:].any()
  # Equal lengths: pad=True changes nothing.
  a = demo_io.load_demos(root, "metaworld", TASK, num_demos=1, load_pixels=False)
  b = demo_io.load_demos(root, "metaworld", TASK, num_demos=1, load_pixels=False, pad=True)
  for key in demo_io.ARRAY_KEYS:
    np.testing.assert_array_equal(a[key], b[key])


def test_wrong_keys_list_real_keys(exported, tmp_path):
  with pytest.raises(rlds.RLDSKeyError) as e:
    next(rlds.iter_episodes(exported, image_keys=["front"]))
  msg = str(e.value)
  assert "'front'" in msg
  for k in ("steps/observation/top", "steps/observation/wrist", "steps/observation/proprio"):
    assert k in msg
  assert "steps/action" in msg and "episode_metadata/task" in msg
  with pytest.raises(rlds.RLDSKeyError, match="steps/observation/state"):
    import_rlds.import_dataset(exported, str(tmp_path), action_key="actions", progress=False)
  assert not os.path.exists(os.path.join(str(tmp_path), "rlds"))  # nothing written
  with pytest.raises(rlds.RLDSKeyError) as e:  # every wrong key in one error
    import_rlds.import_dataset(
      exported, str(tmp_path), image_keys=["front"], action_key="actions", state_key="nope",
      progress=False,
    )  # fmt: skip
  msg = str(e.value)
  assert "'front'" in msg and "'actions'" in msg and "'nope'" in msg, msg
  assert msg.count("Its features:") == 1
  with pytest.raises(ValueError, match="not an RGB uint8 Image"):
    next(rlds.iter_episodes(exported, image_keys="proprio"))
  with pytest.raises(ValueError, match="numeric"):
    next(rlds.iter_episodes(exported, proprio_key="language_instruction"))


def test_resume_after_interruption(exported, tmp_path, monkeypatch):
  one = str(tmp_path / "one")
  import_rlds.import_dataset(exported, one, task=TASK, progress=False)
  # Stopped by a limit, then continued.
  lim = str(tmp_path / "limited")
  m = import_rlds.import_dataset(exported, lim, task=TASK, max_episodes=1, progress=False)
  assert len(m["episodes"]) == 1 and m["complete"]
  # Crashed while writing the third episode, then rerun.
  crash = str(tmp_path / "crash")
  real = demo_io.write_episode
  calls = []

  def flaky(path, ep, **kw):
    calls.append(path)
    if len(calls) == 3:
      raise OSError("disk gone")
    real(path, ep, **kw)

  monkeypatch.setattr(demo_io, "write_episode", flaky)
  with pytest.raises(OSError):
    import_rlds.import_dataset(exported, crash, task=TASK, progress=False)
  monkeypatch.setattr(demo_io, "write_episode", real)
  assert len(demo_io.read_manifest(demo_io.task_dir(crash, "rlds", TASK))["episodes"]) == 2
  for d in (lim, crash):
    import_rlds.import_dataset(exported, d, task=TASK, progress=False)
    a, b = (demo_io.task_dir(x, "rlds", TASK) for x in (one, d))
    with open(os.path.join(a, "manifest.json")) as f, open(os.path.join(b, "manifest.json")) as g:
      ma, mb = json.load(f), json.load(g)
    assert ma["episodes"] == mb["episodes"] and mb["complete"] and mb["num_demos"] == 3
    for e in ma["episodes"]:
      with np.load(os.path.join(a, e["file"])) as za, np.load(os.path.join(b, e["file"])) as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
          np.testing.assert_array_equal(za[k], zb[k])
  # Other settings on the same directory: an error, not a silent mix.
  with pytest.raises(ValueError, match="made with"):
    import_rlds.import_dataset(exported, one, task=TASK, image_keys="top", progress=False)


def _write_foreign(out, episodes):
  """An RLDS dataset in another lab's layout, serialized by hand (TFDS's flattened step layout)."""
  F = tfds.features
  feats = F.FeaturesDict(
    {
      "steps": F.Dataset(
        {
          "observation": F.FeaturesDict(
            {
              "rgb": F.Image(shape=(8, 8, 3), encoding_format="jpeg"),
              "depth": F.Image(shape=(8, 8, 1), dtype=np.uint16, encoding_format="png"),
              "joint_pos": F.Tensor(shape=(3,), dtype=np.float32),
              "gripper": F.Scalar(np.float32),
            }
          ),
          "action": F.FeaturesDict(
            {
              "world_vector": F.Tensor(shape=(3,), dtype=np.float32),
              "gripper": F.Tensor(shape=(1,), dtype=np.float32),
            }
          ),
          "reward": F.Scalar(np.float32),
          "is_first": F.Scalar(np.bool_),
          "is_last": F.Scalar(np.bool_),
        }
      ),
      "episode_metadata": F.FeaturesDict({"instruction": F.Text()}),
    }
  )
  os.makedirs(out)
  from array_record.python import array_record_module

  path = os.path.join(out, "foreign-train.array_record-00000-of-00001")
  w = array_record_module.ArrayRecordWriter(path, "group_size:1")
  for ep in episodes:
    ex = Example()
    f = ex.features.feature
    T = len(ep["joint_pos"])
    for im in ep["rgb"]:
      f["steps/observation/rgb"].bytes_list.value.append(
        cv2.imencode(".png", im[..., ::-1])[1].tobytes()  # lossless bytes in a jpeg feature
      )
    for _ in range(T):
      f["steps/observation/depth"].bytes_list.value.append(
        cv2.imencode(".png", np.zeros((8, 8), np.uint16))[1].tobytes()
      )
    f["steps/observation/joint_pos"].float_list.value.extend(ep["joint_pos"].ravel())
    f["steps/observation/gripper"].float_list.value.extend(ep["gripper"])
    f["steps/action/world_vector"].float_list.value.extend(ep["wv"].ravel())
    f["steps/action/gripper"].float_list.value.extend(ep["ga"].ravel())
    f["steps/reward"].float_list.value.extend(ep["reward"])
    f["steps/is_first"].int64_list.value.extend([1] + [0] * (T - 1))
    f["steps/is_last"].int64_list.value.extend([0] * (T - 1) + [1])
    f["episode_metadata/instruction"].bytes_list.value.append(ep["text"].encode())
    w.write(ex.SerializeToString())
  w.close()
  tfds.folder_dataset.write_metadata(
    data_dir=out,
    features=feats,
    filename_template=naming.ShardedFileTemplate(
      data_dir=out, template=rlds.TEMPLATE, dataset_name="foreign", filetype_suffix="array_record"
    ),
    check_data=False,
    split_infos=[tfds.core.SplitInfo(name="train", shard_lengths=[len(episodes)], num_bytes=1)],
  )


def test_foreign_layout(tmp_path):
  rng = np.random.default_rng(1)
  eps = []
  for T in (2, 4):
    eps.append(
      {
        "rgb": rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8),
        "joint_pos": rng.standard_normal((T, 3)).astype(np.float32),
        "gripper": rng.uniform(0, 1, T).astype(np.float32),
        "wv": rng.standard_normal((T, 3)).astype(np.float32),
        "ga": rng.uniform(-1, 1, (T, 1)).astype(np.float32),
        "reward": np.eye(T, dtype=np.float32)[-1],
        "text": f"pick up block {T}",
      }
    )
  ds = str(tmp_path / "foreign")
  _write_foreign(ds, eps)
  # No default proprio (neither proprio nor state): the error lists the nested keys.
  with pytest.raises(rlds.RLDSKeyError) as e:
    next(rlds.iter_episodes(ds))
  for k in ("steps/observation/joint_pos", "steps/action/world_vector", "episode_metadata"):
    assert k in str(e.value)
  with pytest.raises(ValueError, match="world_vector"):
    next(rlds.iter_episodes(ds, proprio_key="joint_pos"))  # action is a dict: say its parts
  with pytest.raises(ValueError, match="not an RGB"):
    next(rlds.iter_episodes(ds, image_keys="depth", proprio_key="joint_pos"))
  keys = dict(
    image_keys="rgb",
    proprio_key="joint_pos,gripper",
    action_key="action/world_vector,action/gripper",
    language_key="episode_metadata/instruction",
  )
  got = list(rlds.iter_episodes(ds, **keys))
  assert [g["index"] for g in got] == [0, 1]
  for g, ep in zip(got, eps):
    np.testing.assert_array_equal(g["images"]["rgb"], ep["rgb"])
    np.testing.assert_array_equal(g["proprio"], np.c_[ep["joint_pos"], ep["gripper"]])
    np.testing.assert_array_equal(g["actions"], np.c_[ep["wv"], ep["ga"]])
    assert g["language"] == ep["text"] and g["is_terminal"] is None
  man = import_rlds.import_dataset(ds, str(tmp_path / "d"), progress=False, **keys)
  assert man["task"] == "foreign" and man["success_from"] == "reward>0"
  d = demo_io.load_demos(str(tmp_path / "d"), "rlds", "foreign", cameras=["rgb"], pad=True)
  np.testing.assert_array_equal(d["success"][1], [False, False, False, True])
  np.testing.assert_array_equal(d["state"][0, :2], d["proprio"][0, :2])  # no state: proprio
  # State-only: an empty image key list imports no pixels.
  keys["image_keys"] = []
  assert next(rlds.iter_episodes(ds, **keys))["images"] == {}
  man = import_rlds.import_dataset(ds, str(tmp_path / "s"), progress=False, **keys)
  assert man["cameras"] == [] and not man["pixels"]
  d = demo_io.load_demos(str(tmp_path / "s"), "rlds", "foreign", pad=True)
  np.testing.assert_array_equal(d["actions"][1], np.c_[eps[1]["wv"], eps[1]["ga"]])


def test_crc32c():
  assert rlds.crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
  data = np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes()
  fast = rlds.crc32c(data)
  saved = sys.modules.get("google_crc32c")
  sys.modules["google_crc32c"] = None  # the pure-Python fallback
  try:
    assert rlds.crc32c(data) == fast and rlds.crc32c(b"") == 0
  finally:
    if saved is None:
      del sys.modules["google_crc32c"]
    else:
      sys.modules["google_crc32c"] = saved


def _read_tfrecord(path):
  """TFRecord framing read independently, every CRC checked."""

  def masked(b):
    c = rlds.crc32c(b)
    return ((((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF).to_bytes(4, "little")

  with open(path, "rb") as f:
    data = f.read()
  out = []
  i = 0
  while i < len(data):
    n = int.from_bytes(data[i : i + 8], "little")
    assert data[i + 8 : i + 12] == masked(data[i : i + 8])
    rec = data[i + 12 : i + 12 + n]
    assert data[i + 12 + n : i + 16 + n] == masked(rec)
    out.append(rec)
    i += 16 + n
  return out


def test_tfrecord_export(demos, exported, tmp_path):
  """--file_format=tfrecord: the same records as the ArrayRecord export in valid TFRecord framing;
  reading it here needs TensorFlow, and the error names the extra."""
  from array_record.python import array_record_module

  out = str(tmp_path / "tfr")
  export_rlds.export(demos[0], out, episodes_per_shard=2, progress=False, file_format="tfrecord")
  b = tfds.builder_from_directory(out)
  assert b.info.file_format.value == "tfrecord" and b.info.splits["train"].num_examples == 3
  names = lambda d, ext: sorted(f for f in os.listdir(d) if f".{ext}-" in f)
  got = [r for f in names(out, "tfrecord") for r in _read_tfrecord(os.path.join(out, f))]
  want = []
  for f in names(exported, "array_record"):
    r = array_record_module.ArrayRecordReader(os.path.join(exported, f))
    want += list(r.read_all())
    r.close()
  assert len(got) == 3 and got == want
  if importlib.util.find_spec("tensorflow") is None:
    with pytest.raises(ImportError, match=r"vipro-jax\[rlds-tf\]"):
      next(rlds.iter_episodes(out))


def test_command_lines(demos, exported, tmp_path):
  """Both programs from their command lines, run side by side (each start imports jax via grain)."""
  repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  out, dst = str(tmp_path / "out"), str(tmp_path / "dst")
  run = lambda *a: subprocess.Popen(
    [sys.executable, "-m", *a],
    env=dict(os.environ, PYTHONPATH=repo),
    cwd=repo,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  exp = run(
    "data_prep.export_rlds", f"--demos={demos[0]}", f"--output_dir={out}", "--suite=metaworld"
  )
  imp = run(
    "data_prep.import_rlds", f"--builder_dir={exported}", f"--output_dir={dst}", "--image_keys=top",
    "--task=t",
  )  # fmt: skip
  (eo, ee), (io, ie) = exp.communicate(timeout=300), imp.communicate(timeout=300)
  assert exp.returncode == 0, ee
  assert imp.returncode == 0, ie
  # absl's and TFDS's INFO lines only with --verbosity=1 (the README's word)
  assert not re.search(r"^I\d{4} |^INFO:", ie, re.M), ie[-2000:]
  assert (
    "3 episodes" in eo and tfds.builder_from_directory(out).info.splits["train"].num_examples == 3
  )
  assert "3 episodes" in io and demo_io.read_manifest(os.path.join(dst, "rlds", "t"))[
    "cameras"
  ] == ["top"]
  with pytest.raises(FileExistsError, match="--overwrite"):
    export_rlds.export(demos[0], out, progress=False)


def test_two_layouts_name_the_flags_that_export_each(demos, tmp_path):
  import shutil

  root = str(tmp_path / "demos")
  shutil.copytree(demos[0], root)
  tdir = demo_io.task_dir(root, "kitchen", "knob1_on")
  man = demo_io.new_manifest("kitchen", "knob1_on", 7, 1, ("left",), 8, True, 3)
  ep = _episode(np.random.default_rng(1), 3, h=8, w=8)
  ep = {k: v for k, v in ep.items() if k != "pixels_top"}
  ep["pixels_left"] = ep.pop("pixels_wrist")
  demo_io.write_episode(os.path.join(tdir, demo_io.episode_file(0)), ep)
  man["episodes"].append({"file": demo_io.episode_file(0), "seed": 1, "length": 3})
  demo_io.write_manifest(os.path.join(tdir, demo_io.MANIFEST), man)
  out = tmp_path / "out"
  with pytest.raises(ValueError) as e:
    export_rlds.export(root, str(out), progress=False)
  msg = str(e.value)
  assert "2 observation layouts" in msg and "--suite=metaworld (1 task(s)" in msg
  assert "--suite=kitchen (1 task(s)" in msg and not out.exists()
