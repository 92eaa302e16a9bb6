"""EgoNet builder + verifier on a synthetic Ego4D download (vipro_jax.data.fake_ego4d)."""

import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from data_prep import build_egonet, egonet_lib, verify
from vipro_jax.data import fake_ego4d
from vipro_jax.data import records as rec

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Both narration passes: the fake download's counts and skips below pin the pooled planning.
CFG = egonet_lib.BuildConfig(short_side=64, jpeg_quality=95, shard_size=6, narration_pass="both")


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("ego4d"))
  info = fake_ego4d.write_fake_ego4d(root, num_videos=3, seconds=4.0)
  return root, info


@pytest.fixture(scope="module")
def built(fake, tmp_path_factory):
  root, info = fake
  out = str(tmp_path_factory.mktemp("egonet"))
  manifest = build_egonet.build(root, out, CFG, workers=1, progress=False, log=lambda *_: None)
  return out, manifest


def _all_records(out):
  return list(rec.iter_records(rec.shard_paths(out)))


def _shard_bytes(out):
  m = rec.load_manifest(out)
  return {s["file"]: open(os.path.join(out, s["file"]), "rb").read() for s in m["shards"]}


def test_counts_and_skip_reasons(fake, built):
  _, info = fake
  out, m = built
  assert m["counts"]["clips_written"] == info["expected_clips"]
  assert m["counts"]["frames_written"] == 3 * info["expected_clips"]
  assert m["skip_reasons"] == info["expected_skips"]
  # each skip names its video and a reason; per-video outcomes cover every video in narration.json
  assert all(s["reason"] and s["video_uid"] for s in m["skips"])
  assert m["videos"]["missing_vid"]["status"] == "skipped"
  assert m["videos"]["damaged_vid"]["status"] == "partial"
  assert m["videos"]["good_000"]["status"] == "partial"  # its out-of-range narration
  assert m["videos"]["good_002"]["status"] == "ok"
  assert (
    m["videos"]["good_002"]["fps"] == 30.0 and m["videos"]["good_002"]["fps_source"] == "container"
  )
  assert (
    m["counts"]["narrations_unique"] < m["counts"]["narrations_raw"]
  )  # cross-pass duplicate removed
  ids = [r["clip_id"] for r in _all_records(out)]
  assert len(ids) == len(set(ids))


def test_frames_are_the_right_source_frames(fake, built):
  """Independent reference: decode the mp4 fully, take the hand-computed frame indices."""
  root, _ = fake
  out, _ = built
  recs = [r for r in _all_records(out) if r["video_uid"] == "good_001"]
  cap = cv2.VideoCapture(os.path.join(root, "v1", "full_scale", "good_001.mp4"))
  ref = []
  while True:
    ok, f = cap.read()
    if not ok:
      break
    ref.append(f[..., ::-1])
  assert len(ref) == 120
  ts = sorted(r["timestamp_sec"] for r in recs)
  assert ts[0] == pytest.approx(0.1)
  with open(os.path.join(root, "v1", "annotations", "narration.json")) as f:
    nar = json.load(f)["good_001"]
  exact = {
    egonet_lib.clip_id_for("good_001", n["timestamp_sec"], n["narration_text"]): n["timestamp_sec"]
    for p in nar.values()
    for n in p["narrations"]
    if "timestamp_sec" in n
  }  # float64 source times
  for r in recs:
    start = min(max(exact[r["clip_id"]] - 0.5, 0.0), 4.0 - 1.0)  # clamped inside the video
    want = [round((start + k / 3) * 30) for k in range(3)]
    assert [round(t * 30) for t in r["frame_times"]] == want
    for idx, jpg in zip(want, r["frames"]):
      img = rec.decode_jpeg(jpg)
      assert img.shape == (64, 85, 3)  # 96x128 -> short side 64
      expect = cv2.resize(ref[idx], (85, 64), interpolation=cv2.INTER_AREA)
      assert np.abs(img.astype(int) - expect).mean() < 4.0
      assert fake_ego4d.decode_frame_code(img) == idx % 27
  # the clip at 0.1 s is clamped to start at 0 -> frames 0, 10, 20
  first = min(recs, key=lambda r: r["timestamp_sec"])
  assert [round(t * 30) for t in first["frame_times"]] == [0, 10, 20]


def test_verify_ok_then_detects_corruption(built, tmp_path):
  out, m = built
  assert verify.verify(out, progress=False) == []
  # a copy with one flipped byte in a shard and a manifest count off by one
  import shutil

  bad = str(tmp_path / "bad")
  shutil.copytree(out, bad)
  p = os.path.join(bad, m["shards"][0]["file"])
  data = bytearray(open(p, "rb").read())
  data[len(data) // 2] ^= 0xFF
  open(p, "wb").write(bytes(data))
  problems = verify.verify(bad, progress=False)
  assert any("sha256" in x for x in problems)
  res = subprocess.run(
    [sys.executable, "-m", "data_prep.verify", f"--dir={bad}"],
    cwd=REPO,
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 1 and "problem" in res.stderr


def test_resume_after_interruption_gives_identical_shards(fake, built, tmp_path):
  root, _ = fake
  out, m = built
  assert len(m["shards"]) >= 3
  part = str(tmp_path / "part")
  assert (
    build_egonet.build(
      root, part, CFG, workers=1, max_shards=1, progress=False, log=lambda *_: None
    )
    is None
  )
  assert not os.path.exists(os.path.join(part, rec.MANIFEST))
  # what a kill leaves behind: a half-written temp file, and a shard renamed but without its sidecar
  second = m["shards"][1]["file"]
  open(os.path.join(part, m["shards"][2]["file"] + ".tmp"), "wb").write(b"garbage")
  open(os.path.join(part, second), "wb").write(b"half")
  done_before = os.path.getmtime(os.path.join(part, m["shards"][0]["file"]))
  time.sleep(0.01)
  m2 = build_egonet.build(root, part, CFG, workers=2, progress=False, log=lambda *_: None)
  assert (
    os.path.getmtime(os.path.join(part, m["shards"][0]["file"])) == done_before
  )  # kept, not rebuilt
  assert _shard_bytes(part) == _shard_bytes(out)
  assert not [f for f in os.listdir(part) if f.endswith(".tmp")]
  assert m2["counts"] == m["counts"] and m2["skips"] == m["skips"]


def test_resume_with_other_config_refuses(fake, built):
  root, _ = fake
  out, _ = built
  with pytest.raises(ValueError, match="different config"):
    build_egonet.build(
      root,
      out,
      egonet_lib.BuildConfig(short_side=32, shard_size=6),
      workers=1,
      progress=False,
      log=lambda *_: None,
    )


def test_wrong_dir_and_malformed_file_stop_at_once(tmp_path):
  res = subprocess.run(
    [
      sys.executable,
      "-m",
      "data_prep.build_egonet",
      f"--ego4d_dir={tmp_path}/nope",
      f"--output_dir={tmp_path}/out",
    ],
    cwd=REPO,
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 2 and "not a directory" in res.stderr
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match="does not look like an Ego4D download"):
    build_egonet.build(str(tmp_path / "empty"), str(tmp_path / "o"), CFG, log=lambda *_: None)
  root = tmp_path / "broken"
  (root / "v1" / "full_scale").mkdir(parents=True)
  (root / "narration.json").write_text('{"vid": {"narration_pass_1": ')
  with pytest.raises(ValueError, match="not valid JSON"):
    build_egonet.build(str(root), str(tmp_path / "o2"), CFG, log=lambda *_: None)
  assert not os.path.exists(tmp_path / "o2" / "manifest.json")


def test_real_fps_is_used(tmp_path):
  """A 60 fps video still gives 3 frames 1/3 s apart (frame indices 0, 20, 40)."""
  root = tmp_path / "e"
  fake_ego4d.write_video(str(root / "v1" / "full_scale" / "v60.mp4"), 120, fps=60.0)
  (root / "narration.json").write_text(
    json.dumps(
      {
        "v60": {
          "narration_pass_1": {
            "narrations": [
              {
                "timestamp_sec": 0.2,
                "timestamp_frame": 12,
                "narration_text": "#C C moves",
                "annotation_uid": "a",
              }
            ]
          }
        }
      }
    )
  )
  m = build_egonet.build(
    str(root), str(tmp_path / "o"), CFG, workers=1, progress=False, log=lambda *_: None
  )
  (r,) = _all_records(str(tmp_path / "o"))
  assert m["videos"]["v60"]["fps"] == 60.0
  assert np.allclose(r["frame_times"], [0, 1 / 3, 2 / 3])
  assert [fake_ego4d.decode_frame_code(rec.decode_jpeg(f)) for f in r["frames"]] == [
    0,
    20 % 27,
    40 % 27,
  ]


def test_shard_assignment_is_deterministic():
  plans = {f"v{i}": [None] * n for i, n in enumerate([3, 1, 4, 1, 5])}
  assert egonet_lib.assign_shards(plans, 4) == [["v0", "v1"], ["v2"], ["v3", "v4"]]
  assert egonet_lib.clip_frame_times(0.1, 10.0, egonet_lib.BuildConfig())[1] == pytest.approx(
    [0, 1 / 3, 2 / 3]
  )
  s, t = egonet_lib.clip_frame_times(9.9, 10.0, egonet_lib.BuildConfig())
  assert s == pytest.approx(9.0) and t[-1] == pytest.approx(9 + 2 / 3)


def test_beam_direct_runner_matches_local(fake, built, tmp_path):
  root, _ = fake
  out, m = built
  b = str(tmp_path / "beam")
  mb = build_egonet.build(root, b, CFG, runner="beam", progress=False, log=lambda *_: None)
  assert _shard_bytes(b) == _shard_bytes(out)
  assert mb["counts"] == m["counts"]


def test_tfds_reads_the_build(built):
  """TFDS (without TensorFlow) reads the directory as a dataset, record for record."""
  import tensorflow_datasets as tfds

  out, m = built
  source = tfds.builder_from_directory(out).as_data_source()["train"]
  ours = _all_records(out)
  assert len(source) == len(ours) == m["counts"]["clips_written"]
  for i in (0, len(ours) // 2, len(ours) - 1):
    x, r = source[i], ours[i]
    assert x["clip_id"].decode() == r["clip_id"] and x["narration"].decode() == r["narration"]
    assert x["timestamp_sec"] == pytest.approx(r["timestamp_sec"])
    np.testing.assert_allclose(x["frame_times"], r["frame_times"])
    assert len(x["frames"]) == 3
    for img, jpg in zip(x["frames"], r["frames"]):
      assert np.abs(img.astype(int) - rec.decode_jpeg(jpg)).max() <= 2  # PIL vs OpenCV libjpeg


def test_serialize_agrees_with_tfds_serializer(built):
  from tensorflow_datasets.core import example_serializer
  from tensorflow_datasets.proto import tf_example_pb2

  out, _ = built
  r = _all_records(out)[0]
  features = rec.tfds_features("egonet")
  theirs = example_serializer.ExampleSerializer(features.get_serialized_info()).serialize_example(
    features.encode_example(r)
  )
  assert tf_example_pb2.Example.FromString(theirs) == tf_example_pb2.Example.FromString(
    rec.serialize(r)
  )
  assert rec.deserialize(rec.serialize(r)) == r


def test_seeking_gives_the_same_records_as_sequential_decoding(tmp_path):
  """Sparse narrations in a 20 s video: seeking over the gaps must not change a single byte."""
  root = tmp_path / "e"
  fake_ego4d.write_video(str(root / "v1" / "full_scale" / "long.mp4"), 600, h=48, w=64)
  ts = [0.3, 4.1, 9.77, 13.0, 19.9]
  (root / "narration.json").write_text(
    json.dumps(
      {
        "long": {
          "narration_pass_1": {
            "narrations": [
              {
                "timestamp_sec": t,
                "timestamp_frame": int(t * 30),
                "narration_text": f"#C C step {k}",
                "annotation_uid": "a",
              }
              for k, t in enumerate(ts)
            ]
          }
        }
      }
    )
  )
  seq = build_egonet.build(
    str(root), str(tmp_path / "seq"), CFG, workers=1, progress=False, log=lambda *_: None
  )
  cfg = egonet_lib.BuildConfig(short_side=64, jpeg_quality=95, shard_size=6, seek_gap_sec=1.0)
  sk = build_egonet.build(
    str(root), str(tmp_path / "seek"), cfg, workers=1, progress=False, log=lambda *_: None
  )
  assert sk["videos"]["long"]["seeks"] >= 3 and seq["videos"]["long"]["seeks"] == 0
  assert _shard_bytes(str(tmp_path / "seq")) == _shard_bytes(str(tmp_path / "seek"))
  codes = [
    [fake_ego4d.decode_frame_code(rec.decode_jpeg(f)) for f in r["frames"]]
    for r in _all_records(str(tmp_path / "seek"))
  ]
  assert codes[-1] == [i % 27 for i in (570, 580, 590)]  # 19.9 s clamped to [19, 20]


def test_sigkill_mid_build_then_resume(tmp_path):
  """A real kill -9 of the CLI in the middle of a build, then a re-run: same shards as a clean build."""
  import signal

  root = str(tmp_path / "e")
  fake_ego4d.write_fake_ego4d(
    root, num_videos=10, seconds=6.0, bad_cases=False, narrations_per_video=6
  )
  args = [
    sys.executable,
    "-m",
    "data_prep.build_egonet",
    f"--ego4d_dir={root}",
    "--workers=1",
    "--shard_size=7",
    "--short_side=64",
    "--noembed_narrations",
  ]
  clean = str(tmp_path / "clean")
  subprocess.run(
    args + [f"--output_dir={clean}"], cwd=REPO, check=True, capture_output=True, timeout=300
  )
  killed = str(tmp_path / "killed")
  proc = subprocess.Popen(
    args + [f"--output_dir={killed}"],
    cwd=REPO,
    stdout=subprocess.DEVNULL,
    stderr=subprocess.DEVNULL,
  )
  deadline = time.time() + 120
  while time.time() < deadline and proc.poll() is None:
    if os.path.isdir(killed) and any(
      f.endswith(".json") and "array_record" in f for f in os.listdir(killed)
    ):
      proc.send_signal(signal.SIGKILL)
      break
    time.sleep(0.005)
  proc.wait(timeout=60)
  was_killed = proc.returncode == -signal.SIGKILL and not os.path.exists(
    os.path.join(killed, rec.MANIFEST)
  )
  subprocess.run(
    args + [f"--output_dir={killed}"], cwd=REPO, check=True, capture_output=True, timeout=300
  )
  assert _shard_bytes(killed) == _shard_bytes(clean)
  assert verify.verify(killed, progress=False) == []
  if not was_killed:
    pytest.skip("the build finished before the kill landed; resume path not exercised this time")


def _nar(ts, text):
  return {"timestamp_sec": ts, "timestamp_frame": int(ts * 30), "narration_text": text}


def test_narration_pass_choice_and_cross_pass_window():
  # Two annotators narrate the same moments with different times and words (Ego4D's passes).
  entry = {
    "narration_pass_1": {"narrations": [_nar(1.0, "#C C picks a cup"), _nar(4.0, "#C C drinks")]},
    "narration_pass_2": {
      "narrations": [
        _nar(1.2, "#C C lifts the cup"),  # the same moment as pass 1's 1.0 s
        _nar(4.0, "#C C drinks"),  # identical to pass 1: removed by the exact key
        _nar(7.0, "#C C puts the cup down"),  # only pass 2 saw this one
      ]
    },
  }
  nar = {"v": entry, "only2": {"narration_pass_2": {"narrations": [_nar(0.5, "#C C waves")]}}}

  def plan(**kw):
    cfg = egonet_lib.BuildConfig(**kw)
    plans, skips, counts = egonet_lib.plan_all(nar, cfg.passes, cfg.cross_pass_window_sec)
    times = {u: [c.timestamp_sec for c in p] for u, p in plans.items()}
    return times, skips, counts

  times, skips, counts = plan()  # default: pass 1
  assert egonet_lib.BuildConfig().narration_pass == "1"
  assert times == {"v": [1.0, 4.0]}
  assert [s["reason"] for s in skips] == [egonet_lib.NO_SELECTED_PASS]
  assert (
    counts["narrations_in_narration_pass_2"] == 4 and counts["videos_with_narration_pass_1"] == 1
  )
  times, _, counts = plan(narration_pass="2")
  assert times == {"v": [1.2, 4.0, 7.0], "only2": [0.5]} and counts["narrations_raw"] == 4
  times, _, counts = plan(narration_pass="both")
  assert times["v"] == [1.0, 1.2, 4.0, 7.0]  # the moment at 1 s is cut twice
  assert counts["narrations_raw"] == 6 and counts["narrations_unique"] == 5
  times, _, counts = plan(narration_pass="both", cross_pass_window_sec=0.5)
  assert times["v"] == [1.0, 4.0, 7.0] and counts["narrations_cross_pass_dropped"] == 1
  with pytest.raises(ValueError, match="narration_pass"):
    egonet_lib.BuildConfig(narration_pass="3")


def test_denser_stride_build_for_r3m(tmp_path):
  """--stride=3: 10 frames per 1 s clip, each the source frame nearest to start + k / 10 s."""
  root = str(tmp_path / "e")
  fake_ego4d.write_fake_ego4d(root, num_videos=1, seconds=3.0, bad_cases=False)
  cfg = egonet_lib.BuildConfig(short_side=32, temporal_stride=3)
  assert cfg.frames_per_clip == 10
  m = build_egonet.build(root, str(tmp_path / "o"), cfg, workers=1, progress=False, log=print)
  assert m["config"]["frames_per_clip"] == 10 and m["config"]["narration_pass"] == "1"
  rs = _all_records(str(tmp_path / "o"))
  assert len(rs) == m["counts"]["clips_written"] == 4  # pass 1 of the fake video: 4 narrations
  for r in rs:
    assert len(r["frames"]) == 10
    start = min(max(r["timestamp_sec"] - 0.5, 0.0), 3.0 - 1.0)
    got = [int(round(t * 30)) for t in r["frame_times"]]
    # the nearest source frame (ties either way) to each of the 10 times, all distinct, in order
    np.testing.assert_array_less(np.abs(np.subtract(got, (start + np.arange(10) / 10) * 30)), 0.51)
    assert np.all(np.diff(got) > 0)
    want = got
    codes = [fake_ego4d.decode_frame_code(rec.decode_jpeg(f)) for f in r["frames"]]
    assert codes == [i % 27 for i in want]


def test_a_build_of_only_unreadable_videos_fails_and_does_not_verify(tmp_path):
  root = tmp_path / "e"
  (root / "v1" / "full_scale").mkdir(parents=True)
  nar = {}
  for uid in ("u1", "u2"):
    (root / "v1" / "full_scale" / f"{uid}.mp4").write_bytes(b"not a video")
    nar[uid] = {"narration_pass_1": {"narrations": [_nar(0.5, "#C C opens a drawer")]}}
  (root / "narration.json").write_text(json.dumps(nar))
  out = tmp_path / "out"
  res = subprocess.run(
    [
      sys.executable,
      "-m",
      "data_prep.build_egonet",
      f"--ego4d_dir={root}",
      f"--output_dir={out}",
      "--workers=1",
      "--noembed_narrations",
    ],
    cwd=REPO,
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 1, res.stderr[-2000:]
  assert "no clip could be cut" in res.stderr and "video_unreadable" in res.stderr
  assert "Traceback" not in res.stderr
  problems = verify.verify(str(out), progress=False)
  assert any("no records" in p for p in problems), problems


def test_the_ctrl_c_line_counts_the_finished_shards(fake, built, tmp_path):
  root, _ = fake
  out, m = built
  cmd = "python -m data_prep.build_egonet --ego4d_dir=E --output_dir=O"
  n = len(m["shards"])
  assert build_egonet.interrupt_message(out, cmd) == (
    f"build_egonet: interrupted; {n} of {n} shards are finished and kept in {out} (the others "
    f"are rebuilt from the same plan); to resume: {cmd}"
  )
  part = str(tmp_path / "part")
  build_egonet.build(root, part, CFG, workers=1, max_shards=1, progress=False, log=lambda *_: None)
  assert f"; 1 of {n} shards are finished" in build_egonet.interrupt_message(part, cmd)
  fresh = tmp_path / "fresh"  # a plan, no shard
  fresh.mkdir()
  (fresh / build_egonet.PLAN_FILE).write_bytes(
    open(os.path.join(out, build_egonet.PLAN_FILE), "rb").read()
  )
  for where in (str(tmp_path / "none"), str(fresh)):
    assert build_egonet.interrupt_message(where, cmd) == (
      f"build_egonet: interrupted; no shard was finished yet; to start again: {cmd}"
    )
