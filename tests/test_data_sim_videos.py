"""make_sim_videos: an Ego4D-layout corpus from MetaWorld experts that build_egonet reads unchanged."""

import json
import os

import cv2
import numpy as np
import pytest

from data_prep import build_egonet, egonet_lib, make_sim_videos


@pytest.mark.slow  # about 30 s on 2 cores (make demo builds one too)
def test_sim_corpus_builds_into_egonet(tmp_path):
  out = str(tmp_path / "sim")
  res = make_sim_videos.make_corpus(
    out,
    2,
    tasks=("button-press", "door-open"),
    seconds=2.0,
    size=48,
    workers=1,
    progress=False,
    log=lambda *_: None,
  )
  with open(os.path.join(out, "v1", "annotations", "narration.json")) as f:
    nar = json.load(f)
  assert sorted(nar) == ["sim_0000_button-press", "sim_0001_door-open"]
  for uid, entry in nar.items():
    items = entry["narration_pass_1"]["narrations"]
    assert items and all(
      set(n) == {"timestamp_sec", "timestamp_frame", "narration_text", "annotation_uid"}
      for n in items
    )
    assert all(0 <= n["timestamp_sec"] <= 2.0 for n in items)
    cap = cv2.VideoCapture(os.path.join(out, "v1", "full_scale", uid + ".mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == 30.0 and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 60
    frames = []
    while True:
      ok, fr = cap.read()
      if not ok:
        break
      frames.append(fr.astype(np.float32))
    assert len(frames) == 60 and frames[0].shape == (48, 48, 3)
    assert np.abs(frames[-1] - frames[0]).mean() > 3.0  # camera and arm move
  texts = {n["narration_text"] for e in nar.values() for n in e["narration_pass_1"]["narrations"]}
  assert "#C C presses the button" in texts and "#C C reaches for the door handle" in texts
  m = build_egonet.build(
    out,
    str(tmp_path / "egonet"),
    egonet_lib.BuildConfig(short_side=48),
    workers=1,
    progress=False,
    log=lambda *_: None,
  )
  assert m["counts"]["clips_written"] == res["num_narrations"] and not m["skips"]
  # a re-run keeps the finished videos
  mtime = os.path.getmtime(os.path.join(out, "v1", "full_scale", "sim_0000_button-press.mp4"))
  make_sim_videos.make_corpus(
    out,
    2,
    tasks=("button-press", "door-open"),
    seconds=2.0,
    size=48,
    workers=1,
    progress=False,
    log=lambda *_: None,
  )
  assert (
    os.path.getmtime(os.path.join(out, "v1", "full_scale", "sim_0000_button-press.mp4")) == mtime
  )


def test_eval_tasks_are_refused(tmp_path):
  with pytest.raises(ValueError, match="evaluation tasks"):
    make_sim_videos.make_corpus(str(tmp_path), 1, tasks=("drawer-open",), log=lambda *_: None)


def test_same_flags_give_the_same_corpus(tmp_path):
  """Object and goal positions come from each video's seed, never from numpy's global RNG."""
  kw = dict(tasks=("reach", "push"), seconds=3.0, size=32, workers=1, progress=False)
  texts, counts = [], []
  for run, global_seed in enumerate((1, 2)):  # whatever state the global RNG is in
    np.random.seed(global_seed)
    out = str(tmp_path / f"run{run}")
    res = make_sim_videos.make_corpus(out, 2, log=lambda *_: None, **kw)
    with open(os.path.join(out, "v1", "annotations", "narration.json"), "rb") as f:
      texts.append(f.read())
    counts.append(res["num_narrations"])
  assert counts[0] == counts[1]
  assert texts[0] == texts[1]
