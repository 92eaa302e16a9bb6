"""EgoNet data throughput: (a) builder vs raw decoding of the same videos, (b) loader frames/s.

    python -m experiments.benchmarks.data_throughput [--num_videos=4 --video_seconds=60 --height=480 --width=640]

Times are CPU seconds of this process by default (``--clock=cpu``: everything runs in this process
with one decode thread, so CPU time = per-core cost even on a busy shared machine; grain's
in-process reader threads are included); ``--clock=wall`` gives elapsed time.
(a) Writes synthetic 30 fps mp4v videos (vipro_jax.data.fake_ego4d) with one narration every
    ``--narration_every`` seconds, then measures on ONE core (one process, cv2 with one thread):
    raw decoding of every frame with the same decoder (``cap.grab()`` only, and ``cap.read()`` =
    decode + colour conversion) against the EgoNet builder (``workers=1``: plan, decode, keep 3
    frames per 1 s clip, resize to short side 256, JPEG, ArrayRecord write), also with
    ``seek_gap_sec`` (seeking over gaps between clips; pays off when narrations are sparse). Reported as video
    seconds processed per second and clips/s per core. Goal: builder >= 0.8x raw decoding.
(b) frame_loader at 224 px (decode JPEG of short side 256, resize, random crop, batch) in the
    calling thread (num_workers=0, i.e. one core): frames/s per core. Goal: >= 500.
Prints one JSON line with every number; the shared machine's load is printed with it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time


def main(argv):
  """Builds fake Ego4D videos, times builder vs raw decoding and the loader, prints one JSON line.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  import cv2
  import numpy as np
  from absl import flags

  from data_prep import build_egonet, egonet_lib
  from vipro_jax.data import fake_ego4d, loaders

  F = flags.FLAGS
  cv2.setNumThreads(1)
  work = F.work_dir or tempfile.mkdtemp(prefix="vipro_bench_")
  root = os.path.join(work, "ego4d")
  vdir = os.path.join(root, "v1", "full_scale")
  os.makedirs(vdir, exist_ok=True)
  os.makedirs(os.path.join(root, "v1", "annotations"), exist_ok=True)
  n_frames = int(F.video_seconds * 30)
  nar = {}
  t0 = time.time()
  for v in range(F.num_videos):
    uid = f"bench_{v:03d}"
    p = os.path.join(vdir, uid + ".mp4")
    if not os.path.isfile(p):
      fake_ego4d.write_video(p, n_frames, F.height, F.width, 30.0, seed=v)
    ts = np.arange(0.5, F.video_seconds - 0.5, F.narration_every)
    nar[uid] = {
      "narration_pass_1": {
        "narrations": [
          {
            "timestamp_sec": float(t),
            "timestamp_frame": int(t * 30),
            "narration_text": f"#C C action {k}",
            "annotation_uid": "a",
          }
          for k, t in enumerate(ts)
        ]
      }
    }
  with open(os.path.join(root, "v1", "annotations", "narration.json"), "w") as f:
    json.dump(nar, f)
  print(
    f"videos ready in {time.time() - t0:.1f}s: {F.num_videos} x {F.video_seconds:g}s {F.width}x{F.height}"
  )

  clock = time.process_time if F.clock == "cpu" else time.perf_counter

  def raw(decode: bool) -> float:
    t = clock()
    n = 0
    for v in range(F.num_videos):
      cap = cv2.VideoCapture(
        os.path.join(vdir, f"bench_{v:03d}.mp4"), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1]
      )  # as the builder: one decode thread
      while cap.read()[0] if decode else cap.grab():
        n += 1
      cap.release()
    assert n == F.num_videos * n_frames, n
    return clock() - t

  video_s = F.num_videos * F.video_seconds
  out = os.path.join(work, "egonet")
  cfg = egonet_lib.BuildConfig(short_side=256, jpeg_quality=90, shard_size=256)

  def build(c=cfg) -> float:
    shutil.rmtree(out, ignore_errors=True)
    t = clock()
    build.manifest = build_egonet.build(
      root, out, c, workers=1, progress=False, log=lambda *_: None
    )
    return clock() - t

  seek_cfg = egonet_lib.BuildConfig(
    short_side=256, jpeg_quality=90, shard_size=256, seek_gap_sec=F.seek_gap_sec
  )

  # interleaved repeats, best of each: the machine is shared, the minimum is the least disturbed
  times = {"grab": [], "read": [], "build": [], "build_seek": []}
  for _ in range(F.repeats):
    times["grab"].append(raw(False))
    times["read"].append(raw(True))
    times["build_seek"].append(build(seek_cfg))
    times["build"].append(build())
  t_grab, t_read, t_build, t_seek = (min(times[k]) for k in ("grab", "read", "build", "build_seek"))
  m = build.manifest
  clips = m["counts"]["clips_written"]

  it = loaders.frame_loader(
    out, F.batch_size, 224, seed=0, resize_size=256, crop="random", process_index=0, process_count=1
  )
  next(it)  # open shards
  nb = max(1, F.loader_frames // F.batch_size)
  t_load = float("inf")
  for _ in range(F.repeats):
    t = clock()
    for _ in range(nb):
      b = next(it)
    t_load = min(t_load, clock() - t)
  assert b["image"].shape == (F.batch_size, 224, 224, 3)

  res = dict(
    videos=F.num_videos,
    video_seconds=F.video_seconds,
    resolution=f"{F.width}x{F.height}",
    narration_every_s=F.narration_every,
    clips=clips,
    raw_grab_video_s_per_s=round(video_s / t_grab, 2),
    raw_read_video_s_per_s=round(video_s / t_read, 2),
    build_video_s_per_s=round(video_s / t_build, 2),
    build_clips_per_s_per_core=round(clips / t_build, 2),
    build_vs_raw_grab=round(t_grab / t_build, 3),
    seek_gap_sec=F.seek_gap_sec,
    build_seek_video_s_per_s=round(video_s / t_seek, 2),
    build_seek_vs_raw_grab=round(t_grab / t_seek, 3),
    build_vs_raw_read=round(t_read / t_build, 3),
    loader_frames_per_s_per_core=round(nb * F.batch_size / t_load, 1),
    clock=F.clock,
    repeats=F.repeats,
    loadavg=os.getloadavg()[0],
    cpus=os.cpu_count(),
    all_times_s={k: [round(x, 2) for x in v] for k, v in times.items()},
  )
  print(json.dumps(res))
  if not F.work_dir:
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
  from absl import app, flags

  flags.DEFINE_integer("num_videos", 4, "Synthetic videos.")
  flags.DEFINE_float("video_seconds", 60.0, "Length of each video.")
  flags.DEFINE_integer("height", 480, "Video height.")
  flags.DEFINE_integer("width", 640, "Video width.")
  flags.DEFINE_float("narration_every", 2.0, "Seconds between narrations (Ego4D: ~13 per minute).")
  flags.DEFINE_integer("batch_size", 64, "Loader batch size.")
  flags.DEFINE_integer("loader_frames", 2048, "Frames to time the loader on.")
  flags.DEFINE_enum(
    "clock",
    "cpu",
    ["cpu", "wall"],
    "cpu: process CPU time (all threads of this process), "
    "i.e. per-core throughput, robust on a shared machine; wall: elapsed time.",
  )
  flags.DEFINE_float("seek_gap_sec", 3.0, "seek_gap_sec of the extra 'build_seek' measurement.")
  flags.DEFINE_integer("repeats", 3, "Timed repeats (best reported).")
  flags.DEFINE_string("work_dir", None, "Keep inputs/outputs here (default: a temp dir, removed).")
  app.run(main)
