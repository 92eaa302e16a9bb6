"""EgoNet cutting rules and the per-video / per-shard functions shared by every runner.

Paper (Vi-PRoM, Sec. III-A; docs/pretraining.md, EgoNet): one 1 s clip per Ego4D narration,
Ego4D video at 30 fps, 10x uniform temporal down-sampling -> 3 frames per clip.

Rules implemented here (all deterministic functions of ``narration.json`` and the build config):

* Narration passes (``narration_pass``): ``"1"`` (default) reads ``narration_pass_1`` only, ``"2"``
  ``narration_pass_2`` only, ``"both"`` pools them. Ego4D's two passes are two annotators
  narrating the same video, so pooling them cuts most moments twice, with different times and
  words; with ``"both"``, ``cross_pass_window_sec`` > 0 drops a later pass's narration lying within
  that many seconds of a narration already kept from an earlier pass. Within the chosen passes,
  narrations are de-duplicated on ``(round(timestamp_sec * 1000), narration_text.strip())``; clip
  id = ``f"{video_uid}_{ms:010d}_{sha1(text)[:8]}"``.
* The clip window ``[t - L/2, t + L/2]`` is clamped inside ``[0, duration]``; frame times are
  ``start + k * stride / source_fps`` for ``k < ceil(L * source_fps / stride)`` and each is mapped to
  the nearest frame of the video at its *real* frame rate (read from the container; ``source_fps``
  only when the container reports none), so a 60 fps video still gives 3 frames 1/3 s apart.
* A narration with ``timestamp_sec`` outside ``[0, duration]`` is skipped (``narration_out_of_range``);
  a video missing / zero-length / unopenable / truncated is skipped or partially kept, with the
  reason recorded. Every skip is a dict ``{video_uid, clip_id?, timestamp_sec?, reason, detail}``.
* Decoding is sequential (``grab`` through the frames between clips, ``read`` the kept ones);
  with ``seek_gap_sec > 0`` gaps longer than that are skipped by seeking (faster for sparse
  narrations; frame-accurate for constant-frame-rate mp4, checked in the tests, so off by default).
* Shard assignment: videos with at least one planned clip, sorted by uid, are packed greedily into
  shards of about ``shard_size`` *planned* clips. It depends only on the inputs, so a resumed build
  writes exactly the shards an uninterrupted one would.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import json
import math
import os
from typing import Any

import numpy as np

from vipro_jax.data import records as rec

NARRATION_CANDIDATES = (
  "narration.json",
  "v1/annotations/narration.json",
  "v2/annotations/narration.json",
  "annotations/narration.json",
)
VIDEO_DIR_CANDIDATES = ("v1/full_scale", "v2/full_scale", "full_scale")
PASSES = ("narration_pass_1", "narration_pass_2")

# Skip reasons (stable strings; the manifest counts them).
VIDEO_MISSING = "video_missing"
VIDEO_EMPTY = "video_empty"
VIDEO_UNREADABLE = "video_unreadable"
VIDEO_TRUNCATED = "video_truncated"
VIDEO_TOO_SHORT = "video_shorter_than_clip"
OUT_OF_RANGE = "narration_out_of_range"
MALFORMED = "malformed_narration"
MALFORMED_VIDEO_ENTRY = "malformed_video_entry"
NO_NARRATIONS = "no_narrations"


NARRATION_PASS_CHOICES = ("1", "2", "both")
NO_SELECTED_PASS = "no_selected_narration_pass"


@dataclasses.dataclass(frozen=True)
class BuildConfig:
  clip_seconds: float = 1.0
  source_fps: float = 30.0
  temporal_stride: int = 10
  short_side: int = 256
  jpeg_quality: int = 90
  shard_size: int = 1024
  prefix: str = "egonet"
  seek_gap_sec: float = (
    0.0  # > 0: seek instead of decoding through gaps longer than this (0: never)
  )
  narration_pass: str = "1"  # "1" | "2" | "both"
  cross_pass_window_sec: float = (
    0.0  # "both": drop a later pass's narration this close to a kept one
  )

  def __post_init__(self):
    if self.narration_pass not in NARRATION_PASS_CHOICES:
      raise ValueError(
        f"narration_pass={self.narration_pass!r}: expected one of {NARRATION_PASS_CHOICES}"
      )
    if self.cross_pass_window_sec < 0:
      raise ValueError(f"cross_pass_window_sec={self.cross_pass_window_sec} must be >= 0")
    if self.temporal_stride < 1:
      raise ValueError(f"temporal_stride={self.temporal_stride} must be >= 1")

  @property
  def passes(self) -> tuple[str, ...]:
    """Returns: the narration.json keys read, in order (``narration_pass_1`` and/or ``_2``)."""
    return PASSES if self.narration_pass == "both" else (f"narration_pass_{self.narration_pass}",)

  @property
  def frames_per_clip(self) -> int:
    """Returns: F, frames per clip: ceil(clip_seconds x source_fps / temporal_stride)."""
    return int(math.ceil(round(self.clip_seconds * self.source_fps, 6) / self.temporal_stride))

  def to_json(self) -> dict[str, Any]:
    """The config as a JSON-able dict (what the plan and manifest store).

    Returns:
      The dataclass fields plus ``"frames_per_clip"``.
    """
    d = dataclasses.asdict(self)
    d["frames_per_clip"] = self.frames_per_clip
    return d


@dataclasses.dataclass(frozen=True)
class ClipPlan:
  clip_id: str
  timestamp_sec: float
  narration: str


# ----------------------------------------------------------------------------------- input layout


def find_inputs(
  ego4d_dir: str, narration_file: str | None = None, video_dir: str | None = None
) -> tuple[str, str]:
  """Locate ``narration.json`` and the video folder.

  Args:
    ego4d_dir: the Ego4D download root.
    narration_file: the narration JSON (None: the first of `NARRATION_CANDIDATES` under
      `ego4d_dir`).
    video_dir: the folder of ``<video_uid>.mp4`` (None: the first of `VIDEO_DIR_CANDIDATES`).

  Returns:
    ``(narration_file, video_dir)``; FileNotFoundError naming what was tried when one is absent.
  """
  if not os.path.isdir(ego4d_dir):
    raise FileNotFoundError(f"--ego4d_dir={ego4d_dir!r} is not a directory")
  if narration_file is None:
    tried = [os.path.join(ego4d_dir, c) for c in NARRATION_CANDIDATES]
    found = [p for p in tried if os.path.isfile(p)]
    if not found:
      raise FileNotFoundError(
        f"--ego4d_dir={ego4d_dir!r} does not look like an Ego4D download: no narration file at any of "
        f"{tried} (pass --narration_file to point at it)"
      )
    narration_file = found[0]
  elif not os.path.isfile(narration_file):
    raise FileNotFoundError(f"--narration_file={narration_file!r} does not exist")
  if video_dir is None:
    tried = [os.path.join(ego4d_dir, c) for c in VIDEO_DIR_CANDIDATES]
    found = [p for p in tried if os.path.isdir(p)]
    if not found:
      raise FileNotFoundError(
        f"--ego4d_dir={ego4d_dir!r}: no video folder at any of {tried} (pass --video_dir)"
      )
    video_dir = found[0]
  elif not os.path.isdir(video_dir):
    raise FileNotFoundError(f"--video_dir={video_dir!r} is not a directory")
  return narration_file, video_dir


def load_narration_file(path: str) -> dict[str, Any]:
  """Parse narration.json.

  Args:
    path: the narration JSON file.

  Returns:
    ``{video_uid: entry}`` as stored; ValueError when the file is not JSON or not an object.
  """
  try:
    with open(path) as f:
      data = json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ValueError(f"{path}: not valid JSON ({e}); cannot plan any clip") from e
  if not isinstance(data, dict):
    raise ValueError(
      f"{path}: top level must be an object {{video_uid: {{narration_pass_1: ...}}}}, "
      f"got {type(data).__name__}"
    )
  return data


def clip_id_for(video_uid: str, timestamp_sec: float, text: str) -> str:
  """A clip's id, unique per (video, millisecond, narration text).

  Args:
    video_uid: the Ego4D video uid.
    timestamp_sec: the narration time, seconds.
    text: the narration text.

  Returns:
    ``f"{video_uid}_{ms:010d}_{sha1(text)[:8]}"``.
  """
  ms = int(round(timestamp_sec * 1000))
  return f"{video_uid}_{ms:010d}_{hashlib.sha1(text.encode()).hexdigest()[:8]}"


def plan_video(
  video_uid: str, entry: Any, passes: tuple[str, ...] = PASSES, window_sec: float = 0.0
) -> tuple[list[ClipPlan], list[dict[str, Any]], dict[str, int]]:
  """Plans the clips of one video: the chosen passes' narrations, deduplicated.

  Args:
    video_uid: the video's uid.
    entry: its narration.json entry; malformed entries and narrations become skips.
    passes: the narration.json keys read, in order.
    window_sec: > 0: drop a later pass's narration within this many seconds of a kept one.

  Returns:
    ``(clip plans sorted by time, skips, counts)``; counts: raw, raw_<pass> for every pass
    present, cross_pass_dropped.
  """
  skips: list[dict[str, Any]] = []
  if not isinstance(entry, dict):
    return (
      [],
      [
        dict(
          video_uid=video_uid,
          reason=MALFORMED_VIDEO_ENTRY,
          detail=f"expected an object, got {type(entry).__name__}",
        )
      ],
      {"raw": 0, "cross_pass_dropped": 0},
    )
  seen: dict[tuple[int, str], ClipPlan] = {}
  counts = {"raw": 0, "cross_pass_dropped": 0}
  for pass_name in PASSES:
    p = entry.get(pass_name)
    if isinstance(p, dict) and isinstance(p.get("narrations"), list):
      counts[f"raw_{pass_name}"] = len(p["narrations"])
  kept_times: list[float] = []  # sorted timestamps kept by earlier passes (cross-pass window)
  for pass_name in passes:
    if pass_name not in entry:
      continue
    earlier = list(kept_times)
    p = entry[pass_name]
    items = p.get("narrations") if isinstance(p, dict) else None
    if not isinstance(items, list):
      skips.append(
        dict(video_uid=video_uid, reason=MALFORMED, detail=f"{pass_name}: no 'narrations' list")
      )
      continue
    for i, n in enumerate(items):
      counts["raw"] += 1
      try:
        ts = float(n["timestamp_sec"])
        text = n["narration_text"]
        if not isinstance(text, str) or not text.strip() or not math.isfinite(ts):
          raise ValueError("empty text or non-finite timestamp")
      except (KeyError, TypeError, ValueError) as e:
        skips.append(
          dict(
            video_uid=video_uid,
            reason=MALFORMED,
            detail=f"{pass_name}.narrations[{i}]: {type(e).__name__}: {e}",
          )
        )
        continue
      text = text.strip()
      key = (int(round(ts * 1000)), text)
      if key in seen:
        continue
      if window_sec > 0 and earlier:
        j = bisect.bisect_left(earlier, ts)
        near = [earlier[k] for k in (j - 1, j) if 0 <= k < len(earlier)]
        if any(abs(t - ts) <= window_sec for t in near):
          counts["cross_pass_dropped"] += 1
          continue
      seen[key] = ClipPlan(clip_id_for(video_uid, ts, text), ts, text)
      bisect.insort(kept_times, ts)
  plans = sorted(seen.values(), key=lambda c: (c.timestamp_sec, c.clip_id))
  if not plans and not skips:
    present = [k for k in PASSES if k in entry]
    if present and not any(k in entry for k in passes):
      skips.append(
        dict(
          video_uid=video_uid,
          reason=NO_SELECTED_PASS,
          detail=f"has {present}, the build reads {list(passes)} (--narration_pass)",
        )
      )
    else:
      skips.append(
        dict(video_uid=video_uid, reason=NO_NARRATIONS, detail="no narration pass with narrations")
      )
  return plans, skips, counts


def plan_all(
  narrations: dict[str, Any], passes: tuple[str, ...] = PASSES, window_sec: float = 0.0
) -> tuple[dict[str, list[ClipPlan]], list[dict[str, Any]], dict[str, int]]:
  """Plan every video (`plan_video`).

  Args:
    narrations: the parsed narration.json.
    passes: the narration.json keys read, in order.
    window_sec: the cross-pass window, seconds (see `plan_video`).

  Returns:
    ``(plans {video uid: clip plans} of videos with a clip, skips, counts)``; counts:
    videos_in_narration_file, narrations_raw (in the chosen passes), narrations_unique (planned
    clips), narrations_cross_pass_dropped, and per pass of the file (chosen or not)
    narrations_in_<pass> with videos_with_<pass>.
  """
  plans, skips = {}, []
  counts = {
    "videos_in_narration_file": len(narrations),
    "narrations_raw": 0,
    "narrations_unique": 0,
    "narrations_cross_pass_dropped": 0,
  }
  for k in PASSES:
    counts[f"narrations_in_{k}"] = 0
    counts[f"videos_with_{k}"] = 0
  for uid in sorted(narrations):
    p, s, c = plan_video(uid, narrations[uid], passes, window_sec)
    counts["narrations_raw"] += c["raw"]
    counts["narrations_cross_pass_dropped"] += c["cross_pass_dropped"]
    for k in PASSES:
      if f"raw_{k}" in c:
        counts[f"narrations_in_{k}"] += c[f"raw_{k}"]
        counts[f"videos_with_{k}"] += 1
    counts["narrations_unique"] += len(p)
    skips.extend(s)
    if p:
      plans[uid] = p
  return plans, skips, counts


def assign_shards(plans: dict[str, list[ClipPlan]], shard_size: int) -> list[list[str]]:
  """Videos (sorted by uid) packed greedily into shards of ~shard_size planned clips.

  Args:
    plans: ``{video uid: clip plans}``.
    shard_size: a shard is closed once it holds at least this many clips.

  Returns:
    The video uids of each shard, in shard order.
  """
  shards: list[list[str]] = []
  current: list[str] = []
  n = 0
  for uid in sorted(plans):
    current.append(uid)
    n += len(plans[uid])
    if n >= shard_size:
      shards.append(current)
      current, n = [], 0
  if current:
    shards.append(current)
  return shards


# ---------------------------------------------------------------------------------- one video


def clip_frame_times(ts: float, duration: float, cfg: BuildConfig) -> tuple[float, list[float]]:
  """Clip start and frame times of the clip centred on `ts`, shifted to lie in [0, duration].

  Args:
    ts: the narration time, seconds.
    duration: the video's length, seconds.
    cfg: the build config (clip_seconds, temporal_stride, source_fps, frames_per_clip).

  Returns:
    ``(start, [F frame times])`` in seconds.
  """
  start = ts - cfg.clip_seconds / 2.0
  start = min(max(start, 0.0), max(duration - cfg.clip_seconds, 0.0))
  step = cfg.temporal_stride / cfg.source_fps
  return start, [start + k * step for k in range(cfg.frames_per_clip)]


def _encode(bgr: np.ndarray, cfg: BuildConfig) -> bytes:
  return rec.encode_jpeg(rec.resize_short_side(bgr, cfg.short_side), cfg.jpeg_quality, bgr=True)


def process_video(
  video_uid: str, plans: list[ClipPlan], video_path: str, cfg: BuildConfig
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
  """Cut, decode, resize and JPEG-encode every planned clip of one video.

  Never raises on bad video input: the problem is reported in ``outcome``.

  Args:
    video_uid: the video's uid.
    plans: its clip plans (`plan_video`).
    video_path: the ``.mp4``.
    cfg: the build config.

  Returns:
    ``(records, outcome)``: EgoNet records (the fields `records.serialize` describes) and
    ``{video_uid, status: ok|partial|skipped, fps, fps_source, num_frames, duration_sec,
    clips_planned, clips_written, skips: [...]}`` (plus ``seeks`` once the video opens).
  """
  import cv2

  outcome: dict[str, Any] = dict(
    video_uid=video_uid,
    status="ok",
    clips_planned=len(plans),
    clips_written=0,
    fps=None,
    fps_source=None,
    num_frames=None,
    duration_sec=None,
    skips=[],
  )

  def skip_all(reason: str, detail: str, todo: list[ClipPlan]) -> None:
    for c in todo:
      outcome["skips"].append(
        dict(
          video_uid=video_uid,
          clip_id=c.clip_id,
          timestamp_sec=c.timestamp_sec,
          reason=reason,
          detail=detail,
        )
      )

  def finish(records):
    outcome["clips_written"] = len(records)
    outcome["status"] = (
      "ok" if len(records) == len(plans) else ("partial" if records else "skipped")
    )
    return records, outcome

  if not os.path.isfile(video_path):
    skip_all(VIDEO_MISSING, f"{video_path} does not exist", plans)
    return finish([])
  if os.path.getsize(video_path) == 0:
    skip_all(VIDEO_EMPTY, f"{video_path} has 0 bytes", plans)
    return finish([])
  # one FFmpeg decode thread: parallelism comes from processes (pool workers / Beam workers)
  cap = cv2.VideoCapture(video_path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
  try:
    if not cap.isOpened():
      skip_all(VIDEO_UNREADABLE, f"OpenCV cannot open {video_path}", plans)
      return finish([])
    fps = cap.get(cv2.CAP_PROP_FPS)
    if fps and math.isfinite(fps) and fps > 0:
      outcome["fps_source"] = "container"
    else:
      fps, outcome["fps_source"] = cfg.source_fps, "flag"
    num_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if num_frames <= 0:
      skip_all(VIDEO_UNREADABLE, f"{video_path}: container reports {num_frames} frames", plans)
      return finish([])
    duration = num_frames / fps
    outcome.update(fps=float(fps), num_frames=num_frames, duration_sec=duration)

    wanted: list[tuple[ClipPlan, list[float], list[int]]] = []
    for c in plans:
      if not 0.0 <= c.timestamp_sec <= duration:
        outcome["skips"].append(
          dict(
            video_uid=video_uid,
            clip_id=c.clip_id,
            timestamp_sec=c.timestamp_sec,
            reason=OUT_OF_RANGE,
            detail=f"timestamp {c.timestamp_sec:.3f}s outside [0, {duration:.3f}]s",
          )
        )
        continue
      if duration + 1e-6 < cfg.clip_seconds:
        outcome["skips"].append(
          dict(
            video_uid=video_uid,
            clip_id=c.clip_id,
            timestamp_sec=c.timestamp_sec,
            reason=VIDEO_TOO_SHORT,
            detail=f"video lasts {duration:.3f}s < clip {cfg.clip_seconds}s",
          )
        )
        continue
      _, times = clip_frame_times(c.timestamp_sec, duration, cfg)
      idx = [min(int(round(t * fps)), num_frames - 1) for t in times]
      wanted.append((c, times, idx))

    needed = sorted({i for _, _, idx in wanted for i in idx})
    jpegs: dict[int, bytes] = {}
    pos, stopped_at = 0, None
    seek_gap = cfg.seek_gap_sec * fps if cfg.seek_gap_sec > 0 else None
    outcome["seeks"] = 0
    for target in needed:
      if (
        seek_gap is not None
        and target - pos > seek_gap
        and cap.set(cv2.CAP_PROP_POS_FRAMES, target)
      ):
        pos = target  # OpenCV's FFmpeg seek: to the keyframe before, then decodes up to target
        outcome["seeks"] += 1
      while pos < target:
        if not cap.grab():
          stopped_at = pos
          break
        pos += 1
      if stopped_at is not None:
        break
      ok, frame = cap.read()
      if not ok or frame is None:
        stopped_at = pos
        break
      pos += 1
      jpegs[target] = _encode(frame, cfg)

    records = []
    for c, _times, idx in wanted:
      if not all(i in jpegs for i in idx):
        outcome["skips"].append(
          dict(
            video_uid=video_uid,
            clip_id=c.clip_id,
            timestamp_sec=c.timestamp_sec,
            reason=VIDEO_TRUNCATED,
            detail=f"decoding stopped at frame {stopped_at} of {num_frames}",
          )
        )
        continue
      records.append(
        dict(
          clip_id=c.clip_id,
          video_uid=video_uid,
          narration=c.narration,
          timestamp_sec=float(c.timestamp_sec),
          frame_times=[float(i / fps) for i in idx],
          frames=[jpegs[i] for i in idx],
        )
      )
    return finish(records)
  finally:
    cap.release()


def video_path_for(video_dir: str, video_uid: str) -> str:
  """The video file of a uid.

  Args:
    video_dir: the video folder.
    video_uid: the uid.

  Returns:
    ``video_dir/<video_uid>.mp4``.
  """
  return os.path.join(video_dir, f"{video_uid}.mp4")


# ---------------------------------------------------------------------------------- one shard


def shard_sidecar(path: str) -> str:
  """The sidecar JSON of a shard.

  Args:
    path: the shard file.

  Returns:
    ``path + ".json"``.
  """
  return path + ".json"


def shard_done(out_dir: str, name: str) -> bool:
  """A shard is done when its file and its sidecar (written after the rename) both exist.

  Args:
    out_dir: the dataset directory.
    name: the shard file name.

  Returns:
    Whether both exist.
  """
  p = os.path.join(out_dir, name)
  return os.path.isfile(p) and os.path.isfile(shard_sidecar(p))


def write_shard(out_dir: str, name: str, results: list[tuple[list[dict], dict]]) -> dict[str, Any]:
  """Write the records of the shard's videos (in the given, uid-sorted order) + sidecar json.

  Args:
    out_dir: the dataset directory.
    name: the shard file name.
    results: `process_video`'s ``(records, outcome)`` of each of the shard's videos.

  Returns:
    The sidecar dict: file, num_records, num_frames, sha256, record_ids, videos (the outcomes).
  """
  path = os.path.join(out_dir, name)
  clip_ids = []
  with rec.ShardWriter(path) as w:
    for records, _ in results:
      for r in records:
        w.write(r)
        clip_ids.append(r["clip_id"])
  info = dict(
    file=name,
    num_records=len(clip_ids),
    num_frames=sum(len(r["frames"]) for rs, _ in results for r in rs),
    sha256=rec.sha256_file(path),
    record_ids=clip_ids,
    videos=[o for _, o in results],
  )
  rec.write_json_atomic(shard_sidecar(path), info)
  return info


def read_sidecar(out_dir: str, name: str) -> dict[str, Any]:
  """A written shard's sidecar.

  Args:
    out_dir: the dataset directory.
    name: the shard file name.

  Returns:
    The dict `write_shard` stored.
  """
  with open(shard_sidecar(os.path.join(out_dir, name))) as f:
    return json.load(f)
