"""A small synthetic Ego4D download for tests and benchmarks (moving shapes at 30 fps, frame index
coded in a colour band): `write_fake_ego4d(root)` writes videos + narrations in Ego4D's layout.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np


def frame_code(i: int) -> tuple[int, int, int]:
  """Colour (RGB) of the top band of frame ``i``: encodes i in 3 coarse levels per channel.

  Args:
    i: frame index.

  Returns:
    ``(r, g, b)``, i modulo 27.
  """
  levels = (30, 130, 230)
  return levels[i % 3], levels[(i // 3) % 3], levels[(i // 9) % 3]


def decode_frame_code(rgb: np.ndarray) -> int:
  """Inverse of :func:`frame_code` modulo 27 from a (possibly resized) frame.

  Args:
    rgb: uint8 [H, W, 3] frame (RGB).

  Returns:
    The frame index modulo 27.
  """
  band = rgb[: max(1, rgb.shape[0] // 8)].reshape(-1, 3).mean(0)
  lv = [int(np.argmin([abs(c - l) for l in (30, 130, 230)])) for c in band]
  return lv[0] + 3 * lv[1] + 9 * lv[2]


def render_frame(i: int, h: int, w: int, seed: int) -> np.ndarray:
  """RGB frame i: a coloured band on top + a moving circle and square (deterministic).

  Args:
    i: frame index.
    h, w: frame size.
    seed: motion seed.

  Returns:
    uint8 [h, w, 3].
  """
  import cv2

  img = np.full((h, w, 3), 60, np.uint8)
  img[: h // 4] = frame_code(i)
  r = np.random.default_rng(seed)
  phase = r.uniform(0, 2 * np.pi)
  cx = int(w / 2 + 0.35 * w * np.sin(phase + i * 0.1))
  cy = int(h * 0.62 + 0.15 * h * np.cos(phase + i * 0.07))
  cv2.circle(img, (cx, cy), max(2, h // 8), (220, 80, 40), -1)
  sx = int((i * 3 + seed * 17) % max(1, w - h // 5))
  cv2.rectangle(img, (sx, h - h // 5), (sx + h // 6, h - 2), (40, 200, 90), -1)
  return img


def write_video(
  path: str, num_frames: int, h: int = 96, w: int = 128, fps: float = 30.0, seed: int = 0
) -> None:
  """Writes `num_frames` frames of `render_frame` to an ``mp4v`` file at ``path``.

  Args:
    path: the output .mp4.
    num_frames: frames to write.
    h, w: frame size.
    fps: frame rate.
    seed: shapes' motion seed.

  Returns:
    None.
  """
  import cv2

  os.makedirs(os.path.dirname(path), exist_ok=True)
  vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
  if not vw.isOpened():
    raise RuntimeError(f"cv2.VideoWriter could not open {path} with mp4v")
  for i in range(num_frames):
    vw.write(render_frame(i, h, w, seed)[..., ::-1])
  vw.release()


def _narr(ts: float, text: str, fps: float = 30.0) -> dict[str, Any]:
  return {
    "timestamp_sec": ts,
    "timestamp_frame": int(round(ts * fps)),
    "narration_text": text,
    "annotation_uid": "ann-" + str(abs(hash(text)) % 10000),
  }


def write_fake_ego4d(
  root: str,
  num_videos: int = 3,
  seconds: float = 4.0,
  h: int = 96,
  w: int = 128,
  fps: float = 30.0,
  bad_cases: bool = True,
  narrations_per_video: int = 4,
) -> dict[str, Any]:
  """Write the fake download: ``root/v1/full_scale/<uid>.mp4`` (OpenCV ``mp4v``) and
  ``root/v1/annotations/narration.json`` in Ego4D's schema.

  ``good_*`` videos are readable and all their narrations (both passes, some duplicated across
  passes) lie inside the video. ``bad_cases=True`` adds a narration past the end of a good video,
  a video listed but missing, a corrupt file, a zero-length file, a truncated mp4, a malformed
  narration (missing timestamp) and a malformed video entry (a list instead of an object).

  Args:
    root: output directory.
    num_videos: good videos.
    seconds: length of each video.
    h, w: frame size.
    fps: frame rate.
    bad_cases: add the broken cases above.
    narrations_per_video: narrations per good video.

  Returns:
    ``{"videos": {uid: {...}}, "expected_clips": int, ...}``: what the builder must do with each
    video.
  """
  vdir = os.path.join(root, "v1", "full_scale")
  os.makedirs(vdir, exist_ok=True)
  os.makedirs(os.path.join(root, "v1", "annotations"), exist_ok=True)
  nar: dict[str, Any] = {}
  info: dict[str, Any] = {"videos": {}, "expected_clips": 0, "expected_skips": {}}
  n_frames = int(round(seconds * fps))
  for v in range(num_videos):
    uid = f"good_{v:03d}"
    write_video(os.path.join(vdir, uid + ".mp4"), n_frames, h, w, fps, seed=v)
    # timestamps spread over the video, including both ends (clamping) and a cross-pass duplicate
    ts = np.linspace(0.1, seconds - 0.05, narrations_per_video)
    p1 = [_narr(float(t), f"#C C does action {k} in video {v}") for k, t in enumerate(ts)]
    p2 = [dict(p1[0]), _narr(float(ts[-1]) - 0.3, f"#C C does a second-pass action in video {v}")]
    nar[uid] = {
      "narration_pass_1": {"narrations": p1, "summaries": []},
      "narration_pass_2": {"narrations": p2, "summaries": []},
    }
    info["videos"][uid] = {"expected": len(p1) + 1, "num_frames": n_frames}
    info["expected_clips"] += len(p1) + 1
  if bad_cases:
    skips = info["expected_skips"]
    # out-of-range narration on the first good video
    nar["good_000"]["narration_pass_1"]["narrations"].append(
      _narr(seconds + 5.0, "#C C past the end")
    )
    skips["narration_out_of_range"] = 1
    # missing video (listed, no file)
    nar["missing_vid"] = {"narration_pass_1": {"narrations": [_narr(1.0, "#C C ghost")]}}
    skips["video_missing"] = 1
    # corrupt file
    with open(os.path.join(vdir, "corrupt_vid.mp4"), "wb") as f:
      f.write(np.random.default_rng(0).bytes(5000))
    nar["corrupt_vid"] = {"narration_pass_1": {"narrations": [_narr(1.0, "#C C corrupt")]}}
    skips["video_unreadable"] = 1
    # zero-length file
    open(os.path.join(vdir, "empty_vid.mp4"), "wb").close()
    nar["empty_vid"] = {"narration_pass_2": {"narrations": [_narr(0.5, "#C C empty")]}}
    skips["video_empty"] = 1
    # malformed narrations: one item without timestamp, one pass that is not a list
    nar["good_001" if num_videos > 1 else "good_000"]["narration_pass_1"]["narrations"].append(
      {"narration_text": "#C C no timestamp"}
    )
    nar["malformed_vid"] = ["not", "an", "object"]
    # a download cut short (no mp4 index: unopenable) and a damaged one (index intact, media data
    # zeroed after the first third: decoding stops early)
    write_truncated_copy(os.path.join(vdir, "good_000.mp4"), os.path.join(vdir, "cut_vid.mp4"))
    nar["cut_vid"] = {"narration_pass_1": {"narrations": [_narr(1.0, "#C C cut")]}}
    skips["video_unreadable"] += 1
    write_damaged_copy(os.path.join(vdir, "good_000.mp4"), os.path.join(vdir, "damaged_vid.mp4"))
    nar["damaged_vid"] = {
      "narration_pass_1": {
        "narrations": [_narr(0.4, "#C C early, intact"), _narr(seconds - 0.5, "#C C late, damaged")]
      }
    }
    skips["video_truncated"] = 1
    info["videos"]["damaged_vid"] = {"expected": 1, "num_frames": n_frames}
    info["expected_clips"] += 1
    skips["malformed_narration"] = 1
    skips["malformed_video_entry"] = 1
    info["malformed_video"] = "malformed_vid"
  with open(os.path.join(root, "v1", "annotations", "narration.json"), "w") as f:
    json.dump(nar, f)
  return info


def write_truncated_copy(src: str, dst: str, fraction: float = 0.5) -> None:
  """Copy the first ``fraction`` of an mp4's bytes (a download cut short).

  Args:
    src: the mp4.
    dst: the copy.
    fraction: share of the bytes kept.

  Returns:
    None.
  """
  with open(src, "rb") as f:
    data = f.read()
  with open(dst, "wb") as f:
    f.write(data[: int(len(data) * fraction)])


def write_damaged_copy(src: str, dst: str, keep: float = 1 / 3) -> None:
  """Copy an mp4 zeroing its media data after the first ``keep`` of the file, index kept: the
  container still reports every frame but decoding fails part-way (a damaged download).

  Args:
    src: the mp4.
    dst: the copy.
    keep: share of the file left intact.

  Returns:
    None.
  """
  data = bytearray(open(src, "rb").read())
  moov = data.find(b"moov")
  if moov < 0:
    raise ValueError(f"{src}: no moov atom")
  start, stop = int(len(data) * keep), moov - 8
  if stop > start:
    data[start:stop] = bytes(stop - start)
  with open(dst, "wb") as f:
    f.write(bytes(data))
