"""Turn an ImageNet-style folder (one sub-folder per class) into labelled ArrayRecord shards.

    python -m data_prep.build_imagefolder --input_dir=DIR/train --output_dir=OUT [--short_side=256]

Output is a TFDS directory like EgoNet's (``<prefix>-<split>.array_record-XXXXX-of-YYYYY`` +
dataset_info.json, features.json) plus manifest.json. Records: ``{record_id: "<class>/<file>", label: int, label_name: str, frames: [JPEG]}`` (see
vipro_jax/data/records.py). Labels are the indices of the sorted class-folder names (the
torchvision ImageFolder convention, so ImageNet synsets get their usual 0..999). Files are sorted
and cut into shards of ``shard_size`` files, a deterministic plan, so a killed build resumes to the
same records (finished shards = file + sidecar). Unreadable images are skipped and listed in
``manifest.json`` with the reason.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from collections import Counter
from typing import Any

from vipro_jax import cli
from vipro_jax.data import records as rec

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".jpe")
PLAN_FILE = "build_plan.json"


def scan(input_dir: str) -> tuple[list[str], list[tuple[str, int]]]:
  """Lists an image folder ``DIR/<class>/<image>``.

  Args:
    input_dir: the folder; FileNotFoundError when it is not a directory, ValueError when it has
      no class sub-folders or no images with an `IMAGE_EXTS` extension.

  Returns:
    ``(classes, files)``: the sorted class names (label = index) and ``[(class/file, label)]``
    sorted by class then file name.
  """
  if not os.path.isdir(input_dir):
    raise FileNotFoundError(f"--input_dir={input_dir!r} is not a directory")
  classes = sorted(d for d in os.listdir(input_dir) if os.path.isdir(os.path.join(input_dir, d)))
  if not classes:
    raise ValueError(
      f"--input_dir={input_dir!r} has no class sub-folders (expected DIR/<class>/<image>)"
    )
  files = []
  for label, c in enumerate(classes):
    for fn in sorted(os.listdir(os.path.join(input_dir, c))):
      if fn.lower().endswith(IMAGE_EXTS):
        files.append((f"{c}/{fn}", label))
  if not files:
    raise ValueError(f"--input_dir={input_dir!r}: no images with extensions {IMAGE_EXTS}")
  return classes, files


def process_image(args) -> tuple[dict | None, dict | None]:
  """Decodes, resizes and re-encodes one image (a pool task).

  Args:
    args: ``(input_dir, rel, label, label_name, short_side, quality)``: the image at
      ``input_dir/rel``, its label and class name, the target short side in pixels and the JPEG
      quality.

  Returns:
    ``(record, None)`` with the record fields `records.serialize` describes, or ``(None, skip)``
    with ``skip = {record_id, reason="image_unreadable", detail}``.
  """
  input_dir, rel, label, label_name, short_side, quality = args
  import numpy as np

  path = os.path.join(input_dir, rel)
  try:
    data = np.fromfile(path, np.uint8)
  except OSError as e:
    return None, dict(record_id=rel, reason="image_unreadable", detail=str(e))
  try:
    img = rec.decode_jpeg(data, bgr=True)
  except ValueError:
    return None, dict(
      record_id=rel,
      reason="image_unreadable",
      detail=f"{path}: {'0 bytes' if data.size == 0 else 'OpenCV cannot decode it'}",
    )
  img = rec.resize_short_side(img, short_side)
  jpeg = rec.encode_jpeg(img, quality, bgr=True)
  return dict(record_id=rel, label=int(label), label_name=label_name, frames=[jpeg]), None


def build(
  input_dir: str,
  output_dir: str,
  *,
  short_side: int = 256,
  jpeg_quality: int = 90,
  shard_size: int = 1024,
  workers: int = 0,
  prefix: str = "images",
  split: str = "train",
  max_shards: int | None = None,
  progress: bool = True,
  log=print,
) -> dict[str, Any] | None:
  """Builds (or resumes) an image-folder dataset: shards already written are kept.

  Args:
    input_dir: the image folder ``DIR/<class>/<image>`` (see `scan`).
    output_dir: the dataset directory; created when absent. ValueError when it holds a build of
      another config or input.
    short_side: images are resized so their short side is this many pixels.
    jpeg_quality: JPEG quality of the re-encoded images.
    shard_size: images per shard.
    workers: worker processes (0 = one per CPU).
    prefix: shard file name prefix.
    split: the split name in the shard names and TFDS metadata.
    max_shards: write at most this many pending shards, then stop (resume by re-running).
    progress: show a tqdm bar.
    log: called with each progress line.

  Returns:
    The manifest, or None when stopped early by `max_shards`.
  """
  from tqdm import tqdm

  classes, files = scan(input_dir)
  groups = [files[i : i + shard_size] for i in range(0, len(files), shard_size)]
  names = [rec.shard_name(prefix, i, len(groups), split) for i in range(len(groups))]
  config = dict(
    short_side=short_side,
    jpeg_quality=jpeg_quality,
    shard_size=shard_size,
    prefix=prefix,
    split=split,
  )
  plan = dict(
    config=config,
    input_dir=os.path.abspath(input_dir),
    classes=classes,
    num_files=len(files),
    shards=names,
  )
  os.makedirs(output_dir, exist_ok=True)
  plan_path = os.path.join(output_dir, PLAN_FILE)
  if os.path.isfile(plan_path):
    with open(plan_path) as f:
      old = json.load(f)
    if {k: old[k] for k in ("config", "classes", "num_files", "shards")} != {
      k: plan[k] for k in ("config", "classes", "num_files", "shards")
    }:
      raise ValueError(
        f"{output_dir} holds a different build ({plan_path}); use a fresh --output_dir"
      )
  else:
    rec.write_json_atomic(plan_path, plan)
  pending = [
    i
    for i, n in enumerate(names)
    if not (
      os.path.isfile(os.path.join(output_dir, n))
      and os.path.isfile(os.path.join(output_dir, n + ".json"))
    )
  ]
  log(
    f"[build_imagefolder] {len(files)} images, {len(classes)} classes, {len(names)} shards "
    f"({len(names) - len(pending)} already done)"
  )
  stopped = max_shards is not None and len(pending) > max_shards
  if stopped:
    pending = pending[:max_shards]
  workers = workers or os.cpu_count() or 1
  pool = (
    mp.get_context("spawn").Pool(workers, initializer=cli.ignore_sigint)
    if workers > 1 and pending
    else None
  )
  bar = tqdm(
    total=sum(len(groups[i]) for i in pending), desc="images", unit="img", disable=not progress
  )
  try:
    for i in pending:
      tasks = [
        (input_dir, rel, lab, classes[lab], short_side, jpeg_quality) for rel, lab in groups[i]
      ]
      results = pool.imap(process_image, tasks, chunksize=16) if pool else map(process_image, tasks)
      path = os.path.join(output_dir, names[i])
      ids, skips = [], []
      with rec.ShardWriter(path) as w:
        for r, skip in results:
          bar.update(1)
          if r is None:
            skips.append(skip)
            continue
          w.write(r)
          ids.append(r["record_id"])
      rec.write_json_atomic(
        path + ".json",
        dict(
          file=names[i],
          num_records=len(ids),
          num_frames=len(ids),
          sha256=rec.sha256_file(path),
          record_ids=ids,
          skips=skips,
        ),
      )
  finally:
    bar.close()
    if pool:
      pool.close()
      pool.join()
  if stopped:
    log(f"[build_imagefolder] stopped after {max_shards} shards; re-run to resume")
    return None
  shards, skips, per_class = [], [], Counter()
  for n in names:
    with open(os.path.join(output_dir, n + ".json")) as f:
      side = json.load(f)
    shards.append(
      dict(
        file=n,
        num_records=side["num_records"],
        num_frames=side["num_frames"],
        sha256=side["sha256"],
      )
    )
    skips.extend(side["skips"])
    per_class.update(r.split("/", 1)[0] for r in side["record_ids"])
  manifest = dict(
    format=rec.FORMAT_IMAGEFOLDER,
    config=config,
    input_dir=plan["input_dir"],
    classes=classes,
    counts=dict(
      files=len(files),
      records_written=sum(s["num_records"] for s in shards),
      frames_written=sum(s["num_frames"] for s in shards),
      skips=len(skips),
      num_classes=len(classes),
    ),
    per_class={c: per_class[c] for c in classes},
    skip_reasons=dict(Counter(s["reason"] for s in skips)),
    shards=shards,
    skips=skips,
    record_keys=list(rec.IMAGEFOLDER_KEYS),
    created_unix=time.time(),
  )
  rec.write_tfds_metadata(
    output_dir,
    prefix,
    split,
    [s["num_records"] for s in shards],
    "imagefolder",
    classes,
    description=f"image folder {plan['input_dir']} built by vipro_jax data_prep.build_imagefolder",
  )
  rec.write_json_atomic(os.path.join(output_dir, rec.MANIFEST), manifest)
  log(
    f"[build_imagefolder] wrote {manifest['counts']['records_written']} images to {output_dir}; "
    f"skipped: {manifest['skip_reasons'] or 'nothing'}"
  )
  return manifest


def main(argv):
  """Builds an image-folder dataset from the flags.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  from absl import flags

  F = flags.FLAGS
  try:
    build(
      F.input_dir,
      F.output_dir,
      short_side=F.short_side,
      jpeg_quality=F.jpeg_quality,
      shard_size=F.shard_size,
      workers=F.workers,
      prefix=F.prefix,
      split=F.split,
      max_shards=F.max_shards,
    )
  except (FileNotFoundError, ValueError) as e:
    print(f"build_imagefolder: error: {e}", file=sys.stderr)
    sys.exit(2)


def finished_shards(output_dir: str) -> tuple[int, int] | None:
  """How far a build in `output_dir` got, from its plan.

  Args:
    output_dir: the dataset directory.

  Returns:
    ``(finished, planned)`` shard counts (a shard is finished when its file and sidecar exist),
    or None before the plan is written.
  """
  try:
    with open(os.path.join(output_dir, PLAN_FILE)) as f:
      names = json.load(f)["shards"]
  except (OSError, ValueError, KeyError):
    return None
  done = sum(
    os.path.isfile(os.path.join(output_dir, n))
    and os.path.isfile(os.path.join(output_dir, n + ".json"))
    for n in names
  )
  return done, len(names)


def interrupt_message(output_dir: str, command: str) -> str:
  """The line a Ctrl-C of a build ends with: how many shards are finished and kept, what to run.

  Args:
    output_dir: the build's ``--output_dir``.
    command: the command that started it (`vipro_jax.cli.resume_command`).

  Returns:
    ``build_imagefolder: interrupted; K of N shards are finished and kept in DIR; to resume:
    COMMAND``; with nothing finished yet (or no plan written), "to start again".
  """
  got = finished_shards(output_dir)
  if not got or not got[0]:  # nothing to resume from: the same command starts again
    return f"build_imagefolder: interrupted; no shard was finished yet; to start again: {command}"
  return (
    f"build_imagefolder: interrupted; {got[0]} of {got[1]} shards are finished and kept in "
    f"{output_dir}; to resume: {command}"
  )


def _interrupt_message() -> str:
  from absl import flags

  return interrupt_message(flags.FLAGS.output_dir, cli.resume_command())


if __name__ == "__main__":
  from absl import flags

  flags.DEFINE_string(
    "input_dir", None, "ImageNet-style folder: DIR/<class>/<image>.", required=True
  )
  flags.DEFINE_string("output_dir", None, "Where shards and manifest.json go.", required=True)
  flags.DEFINE_integer(
    "short_side", 256, "Resize so the short side has this many pixels (0: keep)."
  )
  flags.DEFINE_integer("jpeg_quality", 90, "JPEG quality.", lower_bound=1, upper_bound=100)
  flags.DEFINE_integer("shard_size", 1024, "Images per shard.", lower_bound=1)
  flags.DEFINE_integer("workers", 0, "Decode processes (0: all cores).", lower_bound=0)
  flags.DEFINE_string(
    "prefix", "images", "Dataset name: shard file prefix and TFDS dataset name (e.g. imagenet)."
  )
  flags.DEFINE_string("split", "train", "Split name (TFDS): one split per --output_dir.")
  flags.DEFINE_integer("max_shards", None, "Stop after this many new shards (re-run resumes).")
  cli.run(main, on_interrupt=_interrupt_message)
