"""Re-read every record of a built dataset and check it against its manifest.

    python -m data_prep.verify --dir=DIR [--decode_frames=true]

Checks: every shard of the manifest exists with its sha256 and record count; every record
deserialises, follows the schema (vipro_jax/data/records.py), has the id listed in the shard's
sidecar at that position, ids are unique across the dataset, every frame decodes as a JPEG (with
``--decode_frames``) with the short side of the build config; the manifest's totals equal the sums; TFDS's dataset_info.json lists the same shard lengths.
Exit status 0 when everything matches, 1 otherwise (each problem printed on its own line).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from vipro_jax.data import records as rec


def verify(data_dir: str, decode_frames: bool = True, progress: bool = True) -> list[str]:
  """Checks a built dataset against its manifest.

  Shard presence and sha256, sidecars, record counts and ids (unique, matching the sidecars),
  sorted frame times, manifest counts, TFDS metadata and the narration-embedding cache's row
  count.

  Args:
    data_dir: the dataset directory.
    decode_frames: also decode every JPEG and check its short side against the config.
    progress: show a tqdm bar.

  Returns:
    The problems found, one line each (empty when the dataset is whole); a missing or unparsable
    manifest is reported as the only problem.
  """
  from tqdm import tqdm

  problems: list[str] = []
  try:
    manifest = rec.load_manifest(data_dir)
  except (FileNotFoundError, json.JSONDecodeError) as e:
    return [str(e)]
  cfg = manifest.get("config", {})
  short = int(cfg.get("short_side", 0) or 0)
  seen: set[str] = set()
  total_records = total_frames = 0
  shards = manifest.get("shards", [])
  bar = tqdm(
    total=sum(s["num_records"] for s in shards), desc="verify", unit="rec", disable=not progress
  )
  for s in shards:
    path = os.path.join(data_dir, s["file"])
    where = s["file"]
    if not os.path.isfile(path):
      problems.append(f"{where}: shard missing")
      continue
    if s.get("sha256") and rec.sha256_file(path) != s["sha256"]:
      problems.append(f"{where}: sha256 differs from the manifest")
    side = path + ".json"
    ids = None
    if os.path.isfile(side):
      with open(side) as f:
        ids = json.load(f).get("record_ids")
    else:
      problems.append(f"{where}: sidecar {os.path.basename(side)} missing")
    try:
      raws = rec.read_shard(path)
    except Exception as e:  # a damaged ArrayRecord file raises from the C++ reader
      problems.append(f"{where}: cannot read ({type(e).__name__}: {e})")
      continue
    if len(raws) != s["num_records"]:
      problems.append(f"{where}: {len(raws)} records, manifest says {s['num_records']}")
    nframes = 0
    for i, raw in enumerate(raws):
      bar.update(1)
      try:
        r = rec.deserialize(raw)
        rec.validate_record(r)
      except Exception as e:
        problems.append(f"{where}[{i}]: bad record ({type(e).__name__}: {e})")
        continue
      rid = rec.record_id(r)
      if ids is not None and (i >= len(ids) or ids[i] != rid):
        problems.append(f"{where}[{i}]: id {rid!r} differs from sidecar")
      if rid in seen:
        problems.append(f"{where}[{i}]: duplicate id {rid!r}")
      seen.add(rid)
      nframes += len(r["frames"])
      if "frame_times" in r and list(r["frame_times"]) != sorted(r["frame_times"]):
        problems.append(f"{where}[{i}] {rid}: frame_times not increasing")
      if decode_frames:
        for k, jpg in enumerate(r["frames"]):
          try:
            img = rec.decode_jpeg(jpg)
          except ValueError:
            problems.append(f"{where}[{i}] {rid}: frame {k} is not a decodable JPEG")
            continue
          if short and min(img.shape[:2]) != short:
            problems.append(
              f"{where}[{i}] {rid}: frame {k} short side {min(img.shape[:2])} != {short}"
            )
    if "num_frames" in s and nframes != s["num_frames"]:
      problems.append(f"{where}: {nframes} frames, manifest says {s['num_frames']}")
    total_records += len(raws)
    total_frames += nframes
  bar.close()
  if not total_records:  # a build that cut nothing is not a dataset
    problems.append("the dataset holds no records (see the build's skip reasons in manifest.json)")
  counts = manifest.get("counts", {})
  for key, got in (
    ("clips_written", total_records),
    ("records_written", total_records),
    ("frames_written", total_frames),
  ):
    if key in counts and counts[key] != got:
      problems.append(f"manifest counts.{key}={counts[key]} but the shards hold {got}")
  info_path = os.path.join(data_dir, "dataset_info.json")
  if not os.path.isfile(info_path):
    problems.append("dataset_info.json missing (TFDS metadata)")
  else:
    with open(info_path) as f:
      info = json.load(f)
    lengths = [int(x) for sp in info.get("splits", []) for x in sp.get("shardLengths", [])]
    if lengths != [s["num_records"] for s in shards]:
      problems.append(f"dataset_info.json shard lengths {lengths[:8]} differ from the manifest")
  emb = os.path.join(data_dir, "narration_embeddings.npy")
  if os.path.isfile(emb):
    a = np.load(emb, mmap_mode="r")
    if a.shape[0] != total_records:
      problems.append(f"narration_embeddings.npy has {a.shape[0]} rows for {total_records} records")
  return problems


def main(argv):
  """Verifies ``--dir``; exits with status 1 after listing the problems on stderr.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  from absl import flags

  F = flags.FLAGS
  problems = verify(F.dir, decode_frames=F.decode_frames)
  for p in problems:
    print(f"verify: {p}", file=sys.stderr)
  if problems:
    print(f"verify: {F.dir}: {len(problems)} problem(s)", file=sys.stderr)
    sys.exit(1)
  m = rec.load_manifest(F.dir)
  print(
    f"verify: {F.dir}: OK ({sum(s['num_records'] for s in m['shards'])} records in {len(m['shards'])} shards)"
  )


if __name__ == "__main__":
  from absl import flags

  flags.DEFINE_string("dir", None, "Dataset directory (holds manifest.json).", required=True)
  flags.DEFINE_bool("decode_frames", True, "Also decode every JPEG frame.")
  from vipro_jax import cli

  cli.run(main)
