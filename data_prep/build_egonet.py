"""Build EgoNet (Vi-PRoM's dataset) from an Ego4D download into ArrayRecord shards.

    python -m data_prep.build_egonet --ego4d_dir=DIR --output_dir=DIR [--workers=N] [--runner=local|beam]

Output (see vipro_jax/data/records.py for the record schema):
    DIR/egonet-train.array_record-XXXXX-of-YYYYY   clips (tf.train.Example), written as .tmp, renamed when whole
    DIR/egonet-train.array_record-XXXXX-of-YYYYY.json   per-shard sidecar (clip ids, sha256, per-video outcome)
    DIR/dataset_info.json, DIR/features.json   TFDS metadata: tfds.builder_from_directory(DIR).as_data_source()
    DIR/build_plan.json   config + shard assignment (fixed at the first run; a resume must match it)
    DIR/manifest.json     written last: counts, shards, per-video outcome, every skip with its reason
    DIR/narration_embeddings.npy, DIR/narration_embeddings.ids.npz   (with --embed_narrations)
        sentence embeddings of the narrations and the clip ids of their rows

A build that cuts no clip (every video unreadable, say) still writes manifest.json with every skip
and its reason, then exits with status 1.

Resuming: re-run the same command; finished shards (file + sidecar) are kept, the rest are rebuilt
from the same plan, so the records equal those of an uninterrupted build.
Runners: ``local`` = multiprocessing pool of ``--workers`` processes (default); ``beam`` = an Apache
Beam pipeline over the same per-video function (``--beam_options="--runner=DirectRunner
--direct_num_workers=2"``; other runners via their pipeline options, with --output_dir on a file
system every worker can write).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from collections import Counter
from typing import Any, Callable

from data_prep import egonet_lib as lib
from vipro_jax.data import records as rec

PLAN_FILE = "build_plan.json"


def _process_task(args):
  uid, plans, path, cfg = args
  return lib.process_video(uid, plans, path, cfg)


def _init_worker():
  import cv2

  from vipro_jax import cli

  cli.ignore_sigint()  # the parent alone reports a Ctrl-C

  cv2.setNumThreads(1)  # one decode thread per worker process; parallelism comes from the pool


def make_plan(
  ego4d_dir: str,
  output_dir: str,
  cfg: lib.BuildConfig,
  narration_file: str | None = None,
  video_dir: str | None = None,
) -> dict[str, Any]:
  """Plans the build (clips per video, videos per shard) and records it in the output dir.

  Args:
    ego4d_dir: the Ego4D download root (narration file and videos are found under it).
    output_dir: the dataset directory; created when absent.
    cfg: the build config.
    narration_file: overrides the narration JSON found under `ego4d_dir`.
    video_dir: overrides the video directory found under `ego4d_dir`.

  Returns:
    The plan dict (config, inputs, counts, planning skips, ``shards`` [{file, videos}]) plus
    ``"_plans"`` {video uid: planned clips}; ValueError when nothing is usable or `output_dir`
    holds a build with another config or other inputs.
  """
  narration_file, video_dir = lib.find_inputs(ego4d_dir, narration_file, video_dir)
  narrations = lib.load_narration_file(narration_file)
  plans, skips, counts = lib.plan_all(narrations, cfg.passes, cfg.cross_pass_window_sec)
  on_disk = {f[:-4] for f in os.listdir(video_dir) if f.endswith(".mp4")}
  counts["videos_on_disk"] = len(on_disk)
  counts["videos_on_disk_without_narrations"] = len(on_disk - set(narrations))
  if not plans:
    raise ValueError(
      f"{narration_file}: no usable narration in {len(narrations)} video entries "
      f"({len(skips)} problems, e.g. {skips[:2]}); nothing to build"
    )
  groups = lib.assign_shards(plans, cfg.shard_size)
  names = [rec.shard_name(cfg.prefix, i, len(groups)) for i in range(len(groups))]
  plan = dict(
    config=cfg.to_json(),
    narration_file=os.path.abspath(narration_file),
    video_dir=os.path.abspath(video_dir),
    counts=counts,
    planning_skips=skips,
    shards=[dict(file=n, videos=g) for n, g in zip(names, groups)],
  )
  path = os.path.join(output_dir, PLAN_FILE)
  if os.path.isfile(path):
    with open(path) as f:
      old = json.load(f)
    if old["config"] != plan["config"] or old["shards"] != plan["shards"]:
      raise ValueError(
        f"{output_dir} holds a build with a different config or inputs ({path}); "
        "use a fresh --output_dir or delete it to rebuild"
      )
  else:
    os.makedirs(output_dir, exist_ok=True)
    rec.write_json_atomic(path, plan)
  return dict(plan, _plans=plans)


def _tasks_for(shard: dict, plan: dict, cfg: lib.BuildConfig):
  return [
    (uid, plan["_plans"][uid], lib.video_path_for(plan["video_dir"], uid), cfg)
    for uid in shard["videos"]
  ]


def run_local(
  plan: dict,
  output_dir: str,
  cfg: lib.BuildConfig,
  workers: int,
  pending: list[dict],
  progress: bool = True,
) -> None:
  """Cuts, decodes and writes the pending shards with a local process pool.

  Args:
    plan: what `make_plan` returned.
    output_dir: the dataset directory.
    cfg: the build config.
    workers: processes (1 or less: in this process).
    pending: the plan's shard entries still to write.
    progress: show a tqdm bar.
  """
  from tqdm import tqdm

  tasks, owner = [], []
  for s in pending:
    t = _tasks_for(s, plan, cfg)
    tasks.extend(t)
    owner.extend([s["file"]] * len(t))
  remaining = Counter(owner)
  buffers: dict[str, list] = {s["file"]: [] for s in pending}
  bar = tqdm(
    total=len(tasks), desc="EgoNet videos", unit="video", disable=not progress, dynamic_ncols=True
  )
  written = 0

  def consume(results):
    nonlocal written
    for name, res in zip(owner, results):
      buffers[name].append(res)
      remaining[name] -= 1
      bar.update(1)
      if remaining[name] == 0:
        info = lib.write_shard(output_dir, name, buffers.pop(name))
        written += info["num_records"]
        bar.set_postfix(clips=written, shard=name.split("-")[1])

  if workers <= 1:
    import cv2

    cv2.setNumThreads(1)
    consume(map(_process_task, tasks))
  else:
    ctx = mp.get_context("spawn")  # fork is unsafe once OpenCV/JAX threads exist
    with ctx.Pool(workers, initializer=_init_worker) as pool:
      consume(pool.imap(_process_task, tasks, chunksize=1))
  bar.close()


def run_beam(
  plan: dict, output_dir: str, cfg: lib.BuildConfig, pending: list[dict], beam_options: str
) -> None:
  """Cuts, decodes and writes the pending shards with an Apache Beam pipeline.

  Args:
    plan: what `make_plan` returned.
    output_dir: the dataset directory (reachable by every Beam worker).
    cfg: the build config.
    pending: the plan's shard entries still to write.
    beam_options: Beam pipeline flags, space separated ("" = ``--runner=DirectRunner``).
  """
  import apache_beam as beam
  from apache_beam.options.pipeline_options import PipelineOptions

  items = []
  for s in pending:
    for i, t in enumerate(_tasks_for(s, plan, cfg)):
      items.append((s["file"], i, t))

  def process(item):
    name, i, task = item
    return name, (i, _process_task(task))

  def write(kv):
    name, results = kv
    results = [r for _, r in sorted(results, key=lambda x: x[0])]
    info = lib.write_shard(output_dir, name, results)
    return name, info["num_records"]

  options = PipelineOptions(beam_options.split() if beam_options else ["--runner=DirectRunner"])
  with beam.Pipeline(options=options) as p:
    _ = (
      p
      | "Videos" >> beam.Create(items)
      | "Spread" >> beam.Reshuffle()
      | "CutDecodeEncode" >> beam.Map(process)
      | "ByShard" >> beam.GroupByKey()
      | "WriteShard" >> beam.Map(write)
    )


def assemble_manifest(output_dir: str, plan: dict, cfg: lib.BuildConfig) -> dict[str, Any]:
  """The dataset manifest from the plan and every shard's sidecar.

  Args:
    output_dir: the dataset directory, every shard written.
    plan: what `make_plan` returned.
    cfg: the build config.

  Returns:
    The manifest dict: format, config, inputs, counts, skip reasons, fps notes, shards (with
    record counts and sha256), per-video status, skips, record keys and creation time.
  """
  shards, videos, skips = [], {}, list(plan["planning_skips"])
  for s in plan["shards"]:
    info = lib.read_sidecar(output_dir, s["file"])
    shards.append(
      dict(
        file=s["file"],
        num_records=info["num_records"],
        num_frames=info["num_frames"],
        sha256=info["sha256"],
        videos=s["videos"],
      )
    )
    for o in info["videos"]:
      skips.extend(o["skips"])
      videos[o["video_uid"]] = {k: v for k, v in o.items() if k != "skips"} | {
        "num_skips": len(o["skips"])
      }
  for s in plan["planning_skips"]:
    if s["video_uid"] not in videos and s["reason"] in (
      lib.MALFORMED_VIDEO_ENTRY,
      lib.NO_NARRATIONS,
    ):
      videos[s["video_uid"]] = dict(
        video_uid=s["video_uid"], status="skipped", clips_planned=0, clips_written=0, num_skips=1
      )
  status = Counter(v["status"] for v in videos.values())
  fps_notes = Counter(f"{v['fps']:g} ({v['fps_source']})" for v in videos.values() if v.get("fps"))
  counts = dict(
    plan["counts"],
    videos_ok=status["ok"],
    videos_partial=status["partial"],
    videos_skipped=status["skipped"],
    clips_planned=sum(len(v) for v in plan["_plans"].values()),
    clips_written=sum(s["num_records"] for s in shards),
    frames_written=sum(s["num_frames"] for s in shards),
    skips=len(skips),
  )
  return dict(
    format=rec.FORMAT_EGONET,
    config=cfg.to_json(),
    narration_file=plan["narration_file"],
    video_dir=plan["video_dir"],
    counts=counts,
    skip_reasons=dict(Counter(s["reason"] for s in skips)),
    video_fps=dict(fps_notes),
    shards=shards,
    videos=videos,
    skips=skips,
    record_keys=list(rec.EGONET_KEYS),
    created_unix=time.time(),
  )


def build(
  ego4d_dir: str,
  output_dir: str,
  cfg: lib.BuildConfig = lib.BuildConfig(),
  *,
  workers: int = 0,
  runner: str = "local",
  beam_options: str = "",
  max_shards: int | None = None,
  narration_file: str | None = None,
  video_dir: str | None = None,
  progress: bool = True,
  embed_narrations: bool = False,
  embed_fn: Callable | None = None,
  log: Callable = print,
) -> dict[str, Any] | None:
  """Build (or resume) EgoNet: shards already written are kept, the manifest is written last.

  Args:
    ego4d_dir: the Ego4D download root.
    output_dir: the dataset directory.
    cfg: the build config.
    workers: local worker processes (0 = one per CPU).
    runner: "local" or "beam" (else ValueError).
    beam_options: Beam pipeline flags for ``runner="beam"``.
    max_shards: write at most this many pending shards, then stop (resume by re-running).
    narration_file: overrides the narration JSON found under `ego4d_dir`.
    video_dir: overrides the video directory found under `ego4d_dir`.
    progress: show a progress bar (local runner).
    embed_narrations: also build the narration text-embedding cache.
    embed_fn: ``texts -> f32[N, D]`` for that cache (None: `text.minilm_embed_fn`).
    log: called with each progress line.

  Returns:
    The manifest, or None when stopped early by `max_shards`.
  """
  plan = make_plan(ego4d_dir, output_dir, cfg, narration_file, video_dir)
  done = [s for s in plan["shards"] if lib.shard_done(output_dir, s["file"])]
  pending = [s for s in plan["shards"] if not lib.shard_done(output_dir, s["file"])]
  c = plan["counts"]
  log(
    f"[build_egonet] {c['videos_in_narration_file']} videos, {c['narrations_raw']} narrations "
    f"in passes {list(cfg.passes)} -> {c['narrations_unique']} clips planned; "
    f"{len(plan['shards'])} shards ({len(done)} already done); "
    f"{cfg.frames_per_clip} frames per {cfg.clip_seconds:g}s clip"
  )
  stopped = False
  if max_shards is not None and len(pending) > max_shards:
    pending, stopped = pending[:max_shards], True
  if pending:
    if runner == "local":
      run_local(plan, output_dir, cfg, workers or os.cpu_count() or 1, pending, progress)
    elif runner == "beam":
      run_beam(plan, output_dir, cfg, pending, beam_options)
    else:
      raise ValueError(f"--runner={runner!r}: expected 'local' or 'beam'")
  if stopped:
    log(f"[build_egonet] stopped after {max_shards} shards (--max_shards); re-run to resume")
    return None
  manifest = assemble_manifest(output_dir, plan, cfg)
  rec.write_tfds_metadata(
    output_dir,
    cfg.prefix,
    "train",
    [s["num_records"] for s in manifest["shards"]],
    "egonet",
    description="EgoNet (Vi-PRoM): one 1 s clip per Ego4D narration, 3 JPEG frames; "
    "built by vipro_jax data_prep.build_egonet",
  )
  rec.write_json_atomic(
    os.path.join(output_dir, rec.MANIFEST), manifest
  )  # last: marks a finished build
  m = manifest["counts"]
  log(
    f"[build_egonet] wrote {m['clips_written']} clips ({m['frames_written']} frames) in "
    f"{len(manifest['shards'])} shards to {output_dir}; skipped: {manifest['skip_reasons'] or 'nothing'}; "
    f"video fps: {manifest['video_fps']}"
  )
  if m["clips_written"] == 0:
    log(
      f"[build_egonet] WARNING: no clip could be cut (see skip_reasons in {output_dir}/manifest.json)"
    )
  elif embed_narrations:
    from vipro_jax.data import text

    text.build_narration_cache(output_dir, embed_fn=embed_fn, log=log)
  return manifest


def main(argv):
  """Builds EgoNet from the flags.

  Args:
    argv: absl's leftover arguments (must be none: SystemExit otherwise).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  from absl import flags

  F = flags.FLAGS
  if len(argv) > 1:
    raise SystemExit(f"unexpected arguments: {argv[1:]}")
  cfg = lib.BuildConfig(
    clip_seconds=F.clip_seconds,
    source_fps=F.source_fps,
    temporal_stride=F.stride,
    short_side=F.short_side,
    jpeg_quality=F.jpeg_quality,
    shard_size=F.shard_size,
    seek_gap_sec=F.seek_gap_sec,
    narration_pass=F.narration_pass,
    cross_pass_window_sec=F.cross_pass_window_sec,
  )
  try:
    manifest = build(
      F.ego4d_dir,
      F.output_dir,
      cfg,
      workers=F.workers,
      runner=F.runner,
      beam_options=F.beam_options,
      max_shards=F.max_shards,
      narration_file=F.narration_file,
      video_dir=F.video_dir,
      embed_narrations=F.embed_narrations,
    )
  except (FileNotFoundError, ValueError) as e:
    print(f"build_egonet: error: {e}", file=sys.stderr)
    sys.exit(2)
  if manifest is not None and manifest["counts"]["clips_written"] == 0:
    print(
      f"build_egonet: error: no clip could be cut (skipped: {manifest['skip_reasons']}); "
      f"every skip is listed in {os.path.join(F.output_dir, rec.MANIFEST)}",
      file=sys.stderr,
    )
    sys.exit(1)


def interrupt_message(output_dir: str, command: str) -> str:
  """The line a Ctrl-C of a build ends with: how many shards are finished and kept, what to run.

  Args:
    output_dir: the build's ``--output_dir``.
    command: the command that started it (`vipro_jax.cli.resume_command`).

  Returns:
    ``build_egonet: interrupted; K of N shards are finished and kept in DIR ...; to resume:
    COMMAND``; with nothing finished yet (or no plan written), "to start again".
  """
  try:
    with open(os.path.join(output_dir, PLAN_FILE)) as f:
      names = [s["file"] for s in json.load(f)["shards"]]
  except (OSError, ValueError, KeyError, TypeError):
    names = []
  done = sum(lib.shard_done(output_dir, n) for n in names)
  if not done:
    return f"build_egonet: interrupted; no shard was finished yet; to start again: {command}"
  return (
    f"build_egonet: interrupted; {done} of {len(names)} shards are finished and kept in "
    f"{output_dir} (the others are rebuilt from the same plan); to resume: {command}"
  )


def _interrupt_message() -> str:
  from absl import flags

  from vipro_jax import cli

  return interrupt_message(flags.FLAGS.output_dir, cli.resume_command())


def _define_flags():
  from absl import flags

  flags.DEFINE_string(
    "ego4d_dir",
    None,
    "Ego4D root (holds narration.json or v1/annotations/narration.json "
    "and v1/full_scale/<video_uid>.mp4).",
    required=True,
  )
  flags.DEFINE_string("output_dir", None, "Where shards and manifest.json go.", required=True)
  flags.DEFINE_string("narration_file", None, "Override the narration.json location.")
  flags.DEFINE_string("video_dir", None, "Override the video folder.")
  flags.DEFINE_float(
    "clip_seconds", 1.0, "Clip length around each narration (paper: 1 s).", lower_bound=1e-3
  )
  flags.DEFINE_float(
    "source_fps",
    30.0,
    "Nominal Ego4D fps: defines the stride in seconds "
    "(stride/source_fps); each video's real fps is read from its container.",
  )
  flags.DEFINE_integer(
    "stride",
    10,
    "Temporal down-sampling (paper: 10x -> 3 frames per 1 s clip; R3M's build: 3 -> 10 frames).",
  )
  flags.DEFINE_enum(
    "narration_pass",
    "1",
    list(lib.NARRATION_PASS_CHOICES),
    "Ego4D narration pass(es) to cut clips from: 1 (default: one clip per narrated moment), 2, or "
    "both (two annotators' narrations of the same moments, pooled).",
  )
  flags.DEFINE_float(
    "cross_pass_window_sec",
    0.0,
    "With --narration_pass=both: drop a pass-2 narration within this many seconds of a pass-1 "
    "one (0: keep both unless time and text are identical).",
  )
  flags.DEFINE_integer(
    "short_side", 256, "Resize frames so the short side has this many pixels (0: keep)."
  )
  flags.DEFINE_integer(
    "jpeg_quality", 90, "JPEG quality of the stored frames.", lower_bound=1, upper_bound=100
  )
  flags.DEFINE_integer("shard_size", 1024, "Target clips per shard.", lower_bound=1)
  flags.DEFINE_float(
    "seek_gap_sec",
    0.0,
    "Seek (instead of decoding through) gaps between clips longer than "
    "this many seconds; 0 = always decode sequentially (exact for any video).",
  )
  flags.DEFINE_integer("workers", 0, "Local decode processes (0: all cores).", lower_bound=0)
  flags.DEFINE_enum("runner", "local", ["local", "beam"], "Process pool or Apache Beam pipeline.")
  flags.DEFINE_string(
    "beam_options", "--runner=DirectRunner", "Beam pipeline options (space separated)."
  )
  flags.DEFINE_integer(
    "max_shards", None, "Stop after this many new shards (partial build; re-run resumes)."
  )
  flags.DEFINE_bool(
    "embed_narrations",
    True,
    "Also cache MiniLM sentence embeddings of the narrations (for R3M) next to the shards.",
  )


if __name__ == "__main__":
  _define_flags()
  from vipro_jax import cli

  cli.run(main, on_interrupt=_interrupt_message)
