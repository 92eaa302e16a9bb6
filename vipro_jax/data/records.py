"""Record schema and shard I/O shared by the dataset builders and the loaders: a dataset directory
is a TFDS directory of ArrayRecord shards of ``tf.train.Example`` records plus our manifest and
sidecars.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
from array_record.python import array_record_module

from vipro_jax import atomic_io
from vipro_jax.data.example_proto import Example

MANIFEST = "manifest.json"
FILE_FORMAT = "array_record"
WRITER_OPTIONS = "group_size:1"
FORMAT_EGONET = "vipro-egonet-v1"
FORMAT_IMAGEFOLDER = "vipro-imagefolder-v1"

EGONET_KEYS = ("clip_id", "video_uid", "narration", "timestamp_sec", "frame_times", "frames")
IMAGEFOLDER_KEYS = ("record_id", "label", "label_name", "frames")
_STR_KEYS = {"clip_id", "video_uid", "narration", "record_id", "label_name"}
_FLOAT_KEYS = {"timestamp_sec": True, "frame_times": False}  # key -> scalar?
_INT_KEYS = {"label"}
_BYTES_KEYS = {"frames"}

# TFDS filename template (tfds.core.ShardedFileTemplate default layout)
TFDS_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"


def shard_name(prefix: str, index: int, count: int, split: str = "train") -> str:
  """The file name of shard ``index`` of ``count``.

  Args:
    prefix: dataset prefix (e.g. "egonet").
    index: the shard index.
    count: the number of shards.
    split: the split name.

  Returns:
    ``<prefix>-<split>.array_record-<index>-of-<count>`` (5-digit numbers).
  """
  return f"{prefix}-{split}.{FILE_FORMAT}-{index:05d}-of-{count:05d}"


def serialize(record: dict[str, Any]) -> bytes:
  """Record dict -> serialized tf.train.Example (deterministic bytes).

  Record fields (TFDS features in brackets). EgoNet clip: ``clip_id`` str [Text], ``video_uid``
  str [Text], ``narration`` str [Text], ``timestamp_sec`` float [Scalar float32], ``frame_times``
  float[F] [Tensor (None,) float32], ``frames`` F JPEG bytes [Sequence(Image jpeg)]. Image folder:
  ``record_id`` str [Text], ``label`` int [ClassLabel], ``label_name`` str [Text], ``frames``
  [1 JPEG]. Floats are stored as float32 (exact timestamps in ms are part of ``clip_id``).

  Args:
    record: a dict with the fields above.

  Returns:
    The serialized bytes.
  """
  ex = Example()
  feat = ex.features.feature
  for k, v in record.items():
    if k in _STR_KEYS:
      feat[k].bytes_list.value.append(v.encode("utf-8"))
    elif k in _FLOAT_KEYS:
      feat[k].float_list.value.extend([float(v)] if _FLOAT_KEYS[k] else [float(x) for x in v])
    elif k in _INT_KEYS:
      feat[k].int64_list.value.append(int(v))
    elif k in _BYTES_KEYS:
      feat[k].bytes_list.value.extend(v)
    else:
      raise ValueError(
        f"record {record.get('clip_id', record.get('record_id'))!r}: unknown key {k!r}"
      )
  return ex.SerializeToString(deterministic=True)


def deserialize(data: bytes) -> dict[str, Any]:
  """Serialized tf.train.Example -> record dict.

  Args:
    data: bytes written by `serialize`.

  Returns:
    The record (str / float / list of float / list of JPEG bytes / int values); frames stay JPEG
    bytes, decoded only where needed.
  """
  ex = Example.FromString(data)
  out: dict[str, Any] = {}
  for k, f in ex.features.feature.items():
    if k in _STR_KEYS:
      out[k] = f.bytes_list.value[0].decode("utf-8")
    elif k in _FLOAT_KEYS:
      vals = list(f.float_list.value)
      out[k] = vals[0] if _FLOAT_KEYS[k] else vals
    elif k in _INT_KEYS:
      out[k] = int(f.int64_list.value[0])
    else:
      out[k] = list(f.bytes_list.value)
  return out


def tfds_features(kind: str, classes: Sequence[str] | None = None):
  """The TFDS FeaturesDict matching :func:`serialize`.

  Args:
    kind: ``"egonet"`` or ``"imagefolder"``.
    classes: class names (image folders).

  Returns:
    A ``tfds.features.FeaturesDict``.
  """
  import tensorflow_datasets as tfds

  frames = tfds.features.Sequence(
    tfds.features.Image(shape=(None, None, 3), encoding_format="jpeg")
  )
  if kind == "egonet":
    return tfds.features.FeaturesDict(
      {
        "clip_id": tfds.features.Text(),
        "video_uid": tfds.features.Text(),
        "narration": tfds.features.Text(),
        "timestamp_sec": tfds.features.Scalar(np.float32),
        "frame_times": tfds.features.Tensor(shape=(None,), dtype=np.float32),
        "frames": frames,
      }
    )
  return tfds.features.FeaturesDict(
    {
      "record_id": tfds.features.Text(),
      "label": tfds.features.ClassLabel(names=list(classes)),
      "label_name": tfds.features.Text(),
      "frames": frames,
    }
  )


def write_tfds_metadata(
  data_dir: str,
  prefix: str,
  split: str,
  shard_lengths: Sequence[int],
  kind: str,
  classes: Sequence[str] | None = None,
  description: str = "",
) -> None:
  """Write dataset_info.json + features.json so that tfds.builder_from_directory(data_dir) works.

  Args:
    data_dir: the dataset directory.
    prefix: dataset name (shard prefix).
    split: split name.
    shard_lengths: records per shard, in order.
    kind: ``"egonet"`` or ``"imagefolder"``.
    classes: class names (image folders).
    description: free text for dataset_info.json.

  Returns:
    None.
  """
  import tensorflow_datasets as tfds
  from tensorflow_datasets.core import naming

  template = naming.ShardedFileTemplate(
    data_dir=data_dir, template=TFDS_TEMPLATE, dataset_name=prefix, filetype_suffix=FILE_FORMAT
  )
  num_bytes = sum(
    os.path.getsize(os.path.join(data_dir, shard_name(prefix, i, len(shard_lengths), split)))
    for i in range(len(shard_lengths))
  )
  tfds.folder_dataset.write_metadata(
    data_dir=data_dir,
    features=tfds_features(kind, classes),
    filename_template=template,
    check_data=False,
    split_infos=[
      tfds.core.SplitInfo(name=split, shard_lengths=list(shard_lengths), num_bytes=num_bytes)
    ],
    description=description,
  )


def record_id(record: dict[str, Any]) -> str:
  """The id of a record of either kind.

  Args:
    record: a deserialized record.

  Returns:
    Its EgoNet ``clip_id`` or image-folder ``record_id``.
  """
  if "clip_id" in record:
    return record["clip_id"]
  return record["record_id"]


def validate_record(record: dict[str, Any]) -> None:
  """Raise ValueError naming the key when a record does not follow the schema.

  Args:
    record: an EgoNet or image-folder record dict (see `serialize`).

  Returns:
    None.
  """
  keys = EGONET_KEYS if "clip_id" in record else IMAGEFOLDER_KEYS
  for k in keys:
    if k not in record:
      raise ValueError(
        f"record {record.get('clip_id', record.get('record_id'))!r}: missing key {k!r}"
      )
  frames = record["frames"]
  if not isinstance(frames, list) or not frames or not all(isinstance(f, bytes) for f in frames):
    raise ValueError(f"record {record_id(record)!r}: 'frames' must be a non-empty list of bytes")
  if "frame_times" in record and len(record["frame_times"]) != len(frames):
    raise ValueError(
      f"record {record_id(record)!r}: {len(record['frame_times'])} frame_times for {len(frames)} frames"
    )


def sha256_file(path: str, chunk: int = 1 << 22) -> str:
  """Hex SHA-256 of a file, read in chunks.

  Args:
    path: the file.
    chunk: bytes read at a time.

  Returns:
    The hex digest.
  """
  h = hashlib.sha256()
  with open(path, "rb") as f:
    while True:
      b = f.read(chunk)
      if not b:
        return h.hexdigest()
      h.update(b)


class ShardWriter:
  """Writes records to ``path + '.tmp'`` and renames to ``path`` on :meth:`close`.

  Use as a context manager; on an exception the temporary file is removed and nothing with the
  final name appears.
  """

  def __init__(self, path: str):
    self.path = path
    self.tmp_path = path + ".tmp"
    if os.path.exists(self.tmp_path):
      os.remove(self.tmp_path)  # left by a killed run
    self._writer = array_record_module.ArrayRecordWriter(self.tmp_path, WRITER_OPTIONS)
    self.num_records = 0

  def write(self, record: dict[str, Any]) -> None:
    """Appends one record.

    Args:
      record: a record dict with the fields `serialize` describes.
    """
    self._writer.write(serialize(record))
    self.num_records += 1

  def close(self) -> None:
    self._writer.close()
    os.replace(self.tmp_path, self.path)

  def abort(self) -> None:
    """Closes and removes the temporary file; nothing with the final name appears."""
    self._writer.close()
    if os.path.exists(self.tmp_path):
      os.remove(self.tmp_path)

  def __enter__(self) -> "ShardWriter":
    return self

  def __exit__(self, exc_type, exc, tb) -> None:
    if exc_type is None:
      self.close()
    else:
      self.abort()


def read_shard(path: str) -> list[bytes]:
  """All raw records of one shard, in order.

  Args:
    path: an ArrayRecord shard.

  Returns:
    The serialized records (bytes).
  """
  reader = array_record_module.ArrayRecordReader(path)
  try:
    return list(reader.read_all())
  finally:
    reader.close()


def write_json_atomic(path: str, obj: Any) -> None:
  """Atomically write ``obj`` as indented, key-sorted JSON (manifests, plans, sidecars).

  Args:
    path: the destination file.
    obj: a JSON-serialisable object.

  Returns:
    None.
  """
  atomic_io.write_json(path, obj, indent=1, sort_keys=True)


def load_manifest(data_dir: str) -> dict[str, Any]:
  """Read ``data_dir/manifest.json``; a clear error when the directory is not a built dataset.

  A built directory holds ArrayRecord shards ``<prefix>-<split>.array_record-XXXXX-of-YYYYY``
  (``tfds.builder_from_directory(DIR).as_data_source()`` reads them, no TensorFlow needed), TFDS's
  ``dataset_info.json`` / ``features.json``, ``build_plan.json``, a sidecar ``<shard>.json`` per
  shard (record ids in order, sha256) and ``manifest.json`` (written last: counts, shards, skips).

  Args:
    data_dir: the dataset directory.

  Returns:
    The manifest dict.
  """
  path = os.path.join(data_dir, MANIFEST)
  if not os.path.isfile(path):
    raise FileNotFoundError(
      f"{path} not found: {data_dir!r} is not a finished dataset directory "
      "(build it with `python -m data_prep.build_egonet` or `python -m data_prep.build_imagefolder`)"
    )
  with open(path) as f:
    return json.load(f)


def shard_paths(data_dir: str, manifest: dict[str, Any] | None = None) -> list[str]:
  """Absolute shard paths in manifest order (only non-empty shards).

  Args:
    data_dir: the dataset directory.
    manifest: its manifest (default: read it).

  Returns:
    The paths; FileNotFoundError when the manifest lists a missing shard.
  """
  manifest = manifest if manifest is not None else load_manifest(data_dir)
  paths = [os.path.join(data_dir, s["file"]) for s in manifest["shards"] if s["num_records"] > 0]
  missing = [p for p in paths if not os.path.isfile(p)]
  if missing:
    raise FileNotFoundError(f"{data_dir}: manifest lists shards that are missing: {missing[:5]}")
  return paths


def encode_jpeg(image: np.ndarray, quality: int, *, bgr: bool = False) -> bytes:
  """Encode one frame as JPEG (OpenCV's libjpeg, deterministic for a given build).

  Args:
    image: uint8 [H, W, 3], RGB (or BGR, OpenCV's order, with ``bgr=True``).
    quality: JPEG quality in [1, 100].
    bgr: whether ``image`` is in OpenCV's BGR channel order.

  Returns:
    The JPEG file's bytes.
  """
  image = np.asarray(image)
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"encode_jpeg wants uint8 [H, W, 3], got {image.dtype} {image.shape}")
  if not 1 <= int(quality) <= 100:
    raise ValueError(f"encode_jpeg: quality must lie in [1, 100], got {quality}")
  pixels = image if bgr else image[..., ::-1]
  ok, buf = cv2.imencode(
    ".jpg", np.ascontiguousarray(pixels), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
  )
  if not ok:
    raise ValueError(f"JPEG encoding failed for an image of shape {image.shape}")
  return buf.tobytes()


def decode_jpeg(data: bytes | np.ndarray, reduce: int = 1, *, bgr: bool = False) -> np.ndarray:
  """Decode a JPEG (or any image file OpenCV reads) to a uint8 frame.

  Args:
    data: the file's bytes (or a uint8 buffer holding them).
    reduce: 1, 2, 4 or 8: decode at 1/reduce scale (libjpeg's fast DCT scaling).
    bgr: return OpenCV's BGR channel order instead of RGB.

  Returns:
    uint8 [H, W, 3]. Raises ValueError when the bytes do not decode.
  """
  flag = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
  }[reduce]
  buf = np.frombuffer(data, np.uint8)
  img = cv2.imdecode(buf, flag) if buf.size else None
  if img is None:
    raise ValueError("could not decode JPEG bytes")
  return img if bgr else img[..., ::-1]


def resize_short_side(img: np.ndarray, short_side: int) -> np.ndarray:
  """Resize so that min(H, W) == short_side, keeping the aspect ratio.

  Shrinking halves the image with exact 2x area averaging while it stays >= 2x the target, then
  finishes with bilinear (a remaining factor < 2): within ~1 grey level of a full INTER_AREA
  resize and 4-10x faster (OpenCV's INTER_AREA is slow for non-integer factors).

  Args:
    img: uint8 [H, W, 3].
    short_side: target of min(H, W).

  Returns:
    The resized image (the input itself when already at size or ``short_side <= 0``).
  """
  h, w = img.shape[:2]
  if short_side <= 0 or min(h, w) == short_side:
    return img
  s = short_side / min(h, w)
  nh, nw = (
    (short_side, max(short_side, int(round(w * s))))
    if h <= w
    else (max(short_side, int(round(h * s))), short_side)
  )
  if s > 1:
    return cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)
  while min(img.shape[:2]) >= 2 * short_side:
    img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
  if img.shape[:2] == (nh, nw):
    return img
  return cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)


def iter_records(paths: Sequence[str]) -> Iterable[dict[str, Any]]:
  """Every record of the shards, in order.

  Args:
    paths: shard files.

  Returns:
    An iterator of deserialised record dicts.
  """
  for p in paths:
    for raw in read_shard(p):
      yield deserialize(raw)
