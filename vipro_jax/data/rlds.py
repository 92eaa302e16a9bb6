"""RLDS datasets (TFDS directories of episodes with a ``steps`` Dataset feature) in and out, with no
TensorFlow for the ArrayRecord format: `iter_episodes` reads any RLDS builder directory into
per-episode numpy arrays; `write_dataset` writes one that ``tfds.builder_from_directory`` loads.
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Iterator, Sequence

import cv2
import numpy as np

from vipro_jax.data.example_proto import Example

TF_EXTRA = "rlds-tf"
DEFAULT_NAME = "vipro_demos"
TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
FILE_FORMAT = "array_record"
# Step fields that are not observations; `export` writes all of them, `iter_episodes` reads the
# ones present.
STEP_FLAGS = ("is_first", "is_last", "is_terminal")


def _split_keys(keys: str | Sequence[str] | None) -> list[str] | None:
  if keys is None:
    return None
  if isinstance(keys, str):
    keys = keys.split(",")
  return [k.strip() for k in keys if k.strip()]


def _leaves(feature, prefix: str = "") -> dict[str, Any]:
  """Flat ``path -> feature`` of a (nested) FeaturesDict; a Dataset / Sequence is one leaf."""
  import tensorflow_datasets as tfds

  out: dict[str, Any] = {}
  if isinstance(feature, tfds.features.FeaturesDict):
    for k, v in feature.items():
      out.update(_leaves(v, f"{prefix}{k}/"))
  else:
    out[prefix.rstrip("/")] = feature
  return out


def _describe(feature) -> str:
  name = type(feature).__name__
  shape = getattr(feature, "shape", None)
  dtype = getattr(feature, "np_dtype", None)
  return (
    f"{name}{tuple(shape) if shape is not None else ''} {np.dtype(dtype).name if dtype else ''}"
  )


class RLDSKeyError(KeyError, ValueError):
  """A requested key is not a feature of the dataset; the message lists the ones that are."""

  def __str__(self) -> str:
    return str(self.args[0])


def step_features(builder) -> tuple[dict[str, Any], dict[str, Any]]:
  """The flat step and episode-level features of an RLDS builder.

  Args:
    builder: a ``tfds`` builder (``tfds.builder_from_directory``).

  Returns:
    (``{"observation/image": feature, "action": feature, ...}``, ``{"episode_metadata/x": ...}``).
    Raises ValueError when the dataset has no ``steps`` Dataset feature (not RLDS).
  """
  import tensorflow_datasets as tfds

  top = builder.info.features
  steps = top["steps"] if "steps" in top.keys() else None
  if not isinstance(steps, tfds.features.Dataset):
    raise ValueError(
      f"{builder.data_dir}: not an RLDS dataset (no 'steps' Dataset feature); "
      f"top-level features: {sorted(top.keys())}"
    )
  episode = {k: v for k, v in _leaves(top).items() if k != "steps"}
  return _leaves(steps.feature), episode


def _key_listing(steps: dict, episode: dict) -> str:
  lines = [f"  steps/{k}: {_describe(v)}" for k, v in sorted(steps.items())]
  lines += [f"  {k}: {_describe(v)}" for k, v in sorted(episode.items())]
  return "\n".join(lines)


def _resolve(key: str, steps: dict, episode: dict, what: str, where: str, step_only: bool) -> str:
  """A user key -> the flat step path (or ``episode:<path>``); tries ``observation/<key>`` first."""
  key = key.strip("/")
  if key.startswith("steps/"):
    key = key[len("steps/") :]
  for cand in (f"observation/{key}", key):
    if cand in steps:
      return cand
  if not step_only and key in episode:
    return f"episode:{key}"
  for cand in (f"observation/{key}", key):
    parts = sorted(k for k in steps if k.startswith(cand + "/"))
    if parts:
      raise RLDSKeyError(
        f"{where}: {what} key {key!r} is a group of step features ({', '.join(parts)}); "
        f"pass the ones to use, comma-separated (they are concatenated in that order)"
      )
  raise RLDSKeyError(
    f"{where}: {what} key {key!r} is not a feature of this dataset (looked for "
    f"'steps/observation/{key}' and 'steps/{key}'"
    + ("" if step_only else f" and '{key}'")
    + f"). Its features:\n{_key_listing(steps, episode)}"
  )


def find_step_key(builder, key: str, what: str = "step") -> str:
  """The flat step path of a user key (``observation/<key>`` first, then ``<key>``).

  Args:
    builder: the tfds builder.
    key: the key.
    what: what it is for, for the error.

  Returns:
    The path in ``steps``; RLDSKeyError listing the dataset's keys when it is not there.
  """
  steps, episode = step_features(builder)
  return _resolve(key, steps, episode, what, str(builder.data_dir), True)


def resolve_keys(
  builder,
  image_keys: str | Sequence[str] | None = None,
  proprio_key: str | Sequence[str] | None = None,
  action_key: str | Sequence[str] | None = None,
  language_key: str | None = None,
  state_key: str | None = None,
) -> dict[str, Any]:
  """Checks the requested keys against the dataset's features, filling defaults; every key that
  is not there is named in one error.

  Defaults (what `export` writes, and the common RLDS names): images: every 3-channel uint8 Image
  under ``steps/observation`` (an empty list or string: no cameras, for state-only data); proprio: ``observation/proprio`` else ``observation/state``; action:
  ``action``; language: ``language_instruction`` when present, else none. Comma-separated proprio
  or action keys are concatenated along the last axis in the given order.

  Args:
    builder: the tfds builder.
    image_keys, proprio_key, action_key, language_key: as for `iter_episodes`.
    state_key: a further step key to check (`data_prep.import_rlds`'s ``--state_key``).

  Returns:
    {"cameras": {camera: step path}, "proprio": [paths], "actions": [paths], "language": path or
    None (``episode:<path>`` for an episode-level feature), "steps": flat step features}.
    Raises RLDSKeyError (listing the real keys) for a missing key, ValueError for a feature of the
    wrong kind.
  """
  import tensorflow_datasets as tfds

  steps, episode = step_features(builder)
  where = str(builder.data_dir)

  def is_rgb(f):
    return (
      isinstance(f, tfds.features.Image) and f.shape[-1] == 3 and np.dtype(f.np_dtype) == np.uint8
    )

  missing: list[str] = []  # every wrong key at once, not the first one only

  def attempt(fn, *args):
    try:
      return fn(*args)
    except RLDSKeyError as e:
      missing.append(str(e).split(" Its features:")[0].split(f"{where}: ", 1)[-1])
      return None

  img = _split_keys(image_keys)  # [] (an explicit empty list or "") means no cameras
  if img is None:
    paths = sorted(k for k, f in steps.items() if k.startswith("observation/") and is_rgb(f))
    if not paths:
      raise RLDSKeyError(
        f"{where}: no RGB uint8 Image under steps/observation; pass image_keys. "
        f"Its features:\n{_key_listing(steps, episode)}"
      )
  else:
    paths = [
      p for p in (attempt(_resolve, k, steps, episode, "image", where, True) for k in img) if p
    ]
  cameras: dict[str, str] = {}
  for p in paths:
    if not is_rgb(steps[p]):
      raise ValueError(
        f"{where}: image key {p!r} is {_describe(steps[p])}, not an RGB uint8 Image "
        "(shape [H, W, 3])"
      )
    cam = p.split("/")[-1]
    if cam in cameras:
      raise ValueError(
        f"{where}: image keys {cameras[cam]!r} and {p!r} give the same camera {cam!r}"
      )
    cameras[cam] = p

  def tensors(keys, default, what):
    ks = _split_keys(keys)
    if not ks:
      for d in default:
        if d in steps or any(k.startswith(d + "/") for k in steps):
          ks = [d]
          break
      else:
        missing.append(
          f"no default {what} feature ({' or '.join('steps/' + d for d in default)}); "
          f"pass {what}_key"
        )
        return []
    out = [p for p in (attempt(_resolve, k, steps, episode, what, where, True) for k in ks) if p]
    for p in out:
      f = steps[p]
      numeric = np.issubdtype(np.dtype(getattr(f, "np_dtype", object)), np.number) or (
        np.dtype(getattr(f, "np_dtype", object)) == np.bool_
      )
      if not isinstance(f, tfds.features.Tensor) or len(f.shape) > 1 or not numeric:
        raise ValueError(
          f"{where}: {what} key {p!r} is {_describe(f)}; wanted a numeric scalar or vector Tensor"
        )
    return out

  proprio = tensors(proprio_key, ("observation/proprio", "observation/state"), "proprio")
  actions = tensors(action_key, ("action",), "action")
  if language_key is None:
    language = "language_instruction" if "language_instruction" in steps else None
  else:
    language = attempt(_resolve, language_key, steps, episode, "language", where, False)
  if state_key:
    attempt(_resolve, state_key, steps, episode, "state", where, True)
  if missing:
    raise RLDSKeyError(
      f"{where}: " + "; ".join(missing) + f". Its features:\n{_key_listing(steps, episode)}"
    )
  return {
    "cameras": cameras,
    "proprio": proprio,
    "actions": actions,
    "language": language,
    "steps": steps,
  }


def load_builder(builder_dir: str):
  """``tfds.builder_from_directory`` with a clear error for a missing directory.

  Args:
    builder_dir: a TFDS dataset directory (holding dataset_info.json).

  Returns:
    The builder.
  """
  import tensorflow_datasets as tfds

  builder_dir = os.path.expanduser(builder_dir)
  if not os.path.isfile(os.path.join(builder_dir, "dataset_info.json")):
    raise FileNotFoundError(
      f"{builder_dir}: no dataset_info.json; pass the TFDS dataset directory "
      "(DIR/<name>/<version> for a downloaded dataset)"
    )
  return tfds.builder_from_directory(builder_dir)


def _episode_source(builder, split: str):
  """(number of episodes, getter for episodes start..) without TF for random-access formats."""
  import tensorflow_datasets as tfds
  from tensorflow_datasets.core import file_adapters

  if split not in builder.info.splits:
    raise ValueError(
      f"{builder.data_dir}: no split {split!r}; splits: {sorted(builder.info.splits.keys())}"
    )
  n = builder.info.splits[split].num_examples
  fmt = builder.info.file_format
  if fmt in file_adapters.FileFormat.with_random_access():
    src = builder.as_data_source(split)

    def episodes(start):
      for i in range(start, len(src)):
        yield src[i]

    return len(src), episodes
  try:
    import tensorflow  # noqa: F401  pylint: disable=unused-import
  except ImportError as e:
    raise ImportError(
      f"{builder.data_dir} is stored as {getattr(fmt, 'value', fmt) or 'tfrecord'}, which TFDS "
      "reads only through TensorFlow (not installed). Install the optional extra: "
      f"pip install 'vipro-jax[{TF_EXTRA}]' (tensorflow-cpu)"
    ) from e

  def episodes(start):
    ds = builder.as_dataset(split=split, shuffle_files=False)
    yield from tfds.as_numpy(ds.skip(start))

  return n, episodes


def _get(tree: dict, path: str):
  for p in path.split("/"):
    tree = tree[p]
  return tree


def _stack_steps(steps) -> dict[str, np.ndarray]:
  """Nested step records (an indexable data source or an iterable) -> flat path -> [T, ...]."""
  try:  # a random-access data source (no TF) ...
    items = [steps[i] for i in range(len(steps))]
  except TypeError:  # ... or an iterable of numpy steps (tfds.as_numpy of a nested tf.data)
    items = list(steps)
  if not items:
    return {}
  flat: dict[str, list] = {}

  def walk(d, prefix):
    for k, v in d.items():
      if isinstance(v, dict):
        walk(v, f"{prefix}{k}/")
      else:
        flat.setdefault(f"{prefix}{k}", []).append(v)

  for s in items:
    walk(s, "")
  return {k: np.stack([np.asarray(x) for x in v]) for k, v in flat.items()}


def _text(v) -> str | None:
  if isinstance(v, np.ndarray):
    v = v.reshape(-1)[0] if v.size else b""
  if isinstance(v, bytes):
    v = v.decode("utf-8")
  v = str(v)
  return v or None


def iter_episodes(
  builder_dir: str,
  split: str = "train",
  image_keys: str | Sequence[str] | None = None,
  proprio_key: str | Sequence[str] | None = None,
  action_key: str | Sequence[str] | None = None,
  language_key: str | None = None,
  start: int = 0,
) -> Iterator[dict[str, Any]]:
  """Yields the episodes of an RLDS dataset directory as numpy arrays, in split order.

  ArrayRecord datasets are read through ``builder.as_data_source`` (no TensorFlow); TFRecord ones
  need TensorFlow (the ``rlds-tf`` extra) and raise ImportError naming it when it is missing. Keys
  are step feature paths, looked up under ``steps/observation/`` first, then ``steps/``; with no
  key arguments the dataset written by `write_dataset` is read whole (see `resolve_keys`).

  Args:
    builder_dir: the TFDS dataset directory.
    split: the split.
    image_keys: camera image keys (list or comma-separated); the camera name is the last path part.
    proprio_key: proprio key(s), concatenated.
    action_key: action key(s), concatenated.
    language_key: a step (first step's value) or episode-level text feature.
    start: skip the first `start` episodes of the split.

  Yields:
    {"images": {camera: uint8[T, H, W, 3]}, "proprio": f32[T, P], "actions": f32[T, A],
    "language": str or None, plus "rewards": f32[T] or None, "discounts": f32[T] or None,
    "is_first" / "is_last" / "is_terminal": bool[T] or None, "steps": {step path: [T, ...]}
    (every step field that is not an image), "index": the episode's index in the split,
    "num_episodes": the split's size}.
    Raises RLDSKeyError listing the dataset's keys before reading anything when a key is wrong.
  """
  builder = load_builder(builder_dir)
  keys = resolve_keys(builder, image_keys, proprio_key, action_key, language_key)
  n, episodes = _episode_source(builder, split)
  for i, ep in enumerate(episodes(int(start)), start=int(start)):
    yield _episode_arrays(ep, keys, f"{builder_dir} {split}[{i}]") | {"index": i, "num_episodes": n}


def _episode_arrays(ep: dict, keys: dict, where: str) -> dict[str, Any]:
  """One decoded RLDS episode -> the arrays `iter_episodes` yields (without index / count)."""
  flat = _stack_steps(ep["steps"])
  if not flat:
    raise ValueError(f"{where}: episode has no steps")
  T = len(next(iter(flat.values())))

  def vec(paths):
    return np.concatenate([flat[p].astype(np.float32).reshape(T, -1) for p in paths], axis=1)

  def opt(k, dtype):
    return flat[k].astype(dtype) if k in flat else None

  lang, lk = None, keys["language"]
  if lk is not None:
    lang = _text(_get(ep, lk[len("episode:") :]) if lk.startswith("episode:") else flat[lk])
  images = set(keys["cameras"].values())
  return {
    "images": {c: np.asarray(flat[p], np.uint8) for c, p in keys["cameras"].items()},
    "proprio": vec(keys["proprio"]),
    "actions": vec(keys["actions"]),
    "language": lang,
    "rewards": opt("reward", np.float32),
    "discounts": opt("discount", np.float32),
    **{f: opt(f, bool) for f in STEP_FLAGS},
    "steps": {k: v for k, v in flat.items() if k not in images},
  }


# ---------------------------------------------------------------------------------------------
# Writing


def features_spec(
  cameras: dict[str, tuple[int, int]], proprio_dim: int, state_dim: int, action_dim: int
):
  """The TFDS FeaturesDict `write_dataset` writes (an RLDS episode).

  Args:
    cameras: camera name -> (H, W) of its PNG frames.
    proprio_dim, state_dim, action_dim: vector sizes.

  Returns:
    A ``tfds.features.FeaturesDict``: ``steps`` Dataset of {observation: {camera: Image,
    proprio, state}, action, reward, discount, is_first, is_last, is_terminal,
    language_instruction, success} and ``episode_metadata`` {suite, task, episode_index, seed,
    file_path}.
  """
  import tensorflow_datasets as tfds

  F = tfds.features
  for c in cameras:
    if c in ("proprio", "state"):
      raise ValueError(f"camera name {c!r} clashes with an observation field")
  obs = {c: F.Image(shape=(h, w, 3), encoding_format="png") for c, (h, w) in cameras.items()}
  obs["proprio"] = F.Tensor(shape=(proprio_dim,), dtype=np.float32)
  obs["state"] = F.Tensor(shape=(state_dim,), dtype=np.float32)
  step = {
    "observation": F.FeaturesDict(obs),
    "action": F.Tensor(shape=(action_dim,), dtype=np.float32),
    "reward": F.Scalar(np.float32),
    "discount": F.Scalar(np.float32),
    "is_first": F.Scalar(np.bool_),
    "is_last": F.Scalar(np.bool_),
    "is_terminal": F.Scalar(np.bool_),
    "language_instruction": F.Text(),
    "success": F.Scalar(np.bool_),
  }
  meta = {
    "suite": F.Text(),
    "task": F.Text(),
    "episode_index": F.Scalar(np.int64),
    "seed": F.Scalar(np.int64),
    "file_path": F.Text(),
  }
  return F.FeaturesDict({"steps": F.Dataset(step), "episode_metadata": F.FeaturesDict(meta)})


def encode_png(image: np.ndarray) -> bytes:
  """Lossless PNG of an RGB uint8 [H, W, 3] frame (what TFDS's Image feature decodes).

  Args:
    image: uint8[H, W, 3] RGB.

  Returns:
    The PNG bytes; ValueError when OpenCV cannot encode it.
  """
  ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.asarray(image, np.uint8)[..., ::-1]))
  if not ok:
    raise ValueError(f"PNG encoding failed for an image of shape {image.shape}")
  return buf.tobytes()


def serialize_episode(episode: dict[str, Any]) -> bytes:
  """One RLDS episode -> a serialized ``tf.train.Example`` in TFDS's layout for `features_spec`.

  TFDS stores a Dataset feature as its step fields flattened over steps under ``steps/<path>``
  (bools and ints as int64 lists, text and images as bytes lists).

  Args:
    episode: {"pixels": {camera: uint8[T, H, W, 3]}, "proprio": f32[T, P], "state": f32[T, S],
      "actions": f32[T, A], "rewards": f32[T], "discounts": f32[T], "is_first", "is_last",
      "is_terminal", "success": bool[T], "language": str, "suite", "task": str,
      "episode_index", "seed": int, "file_path": str}.

  Returns:
    The bytes.
  """
  ex = Example()
  f = ex.features.feature
  T = len(episode["actions"])
  for c, frames in episode["pixels"].items():
    if len(frames) != T:
      raise ValueError(f"camera {c!r}: {len(frames)} frames for {T} actions")
    f[f"steps/observation/{c}"].bytes_list.value.extend(encode_png(x) for x in frames)
  floats = {
    "steps/observation/proprio": "proprio",
    "steps/observation/state": "state",
    "steps/action": "actions",
    "steps/reward": "rewards",
    "steps/discount": "discounts",
  }
  for k, src in floats.items():
    a = np.asarray(episode[src], np.float32)
    if len(a) != T:
      raise ValueError(f"{src}: {len(a)} steps for {T} actions")
    f[k].float_list.value.extend(a.reshape(-1).tolist())
  for k in (*STEP_FLAGS, "success"):
    f[f"steps/{k}"].int64_list.value.extend(np.asarray(episode[k], bool).astype(int).tolist())
  f["steps/language_instruction"].bytes_list.value.extend([episode["language"].encode()] * T)
  for k in ("suite", "task", "file_path"):
    f[f"episode_metadata/{k}"].bytes_list.value.append(str(episode[k]).encode())
  for k in ("episode_index", "seed"):
    f[f"episode_metadata/{k}"].int64_list.value.append(int(episode[k]))
  return ex.SerializeToString(deterministic=True)


_CRC32C_TABLE: list[int] = []


def crc32c(data: bytes) -> int:
  """CRC-32C (Castagnoli) of `data`, as TFRecord framing uses it.

  ``google_crc32c`` (C) when importable, else a table-driven pure-Python loop (slow: ~MB/s).

  Args:
    data: the bytes.

  Returns:
    The unsigned 32-bit checksum.
  """
  try:
    import google_crc32c  # pylint: disable=import-outside-toplevel

    return int(google_crc32c.value(bytes(data)))
  except ImportError:
    pass
  if not _CRC32C_TABLE:
    for i in range(256):
      c = i
      for _ in range(8):
        c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
      _CRC32C_TABLE.append(c)
  crc = 0xFFFFFFFF
  for byte in data:
    crc = _CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
  return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> bytes:
  c = crc32c(data)
  return ((((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF).to_bytes(4, "little")


class TFRecordWriter:
  """Writes TFRecord files without TensorFlow: per record u64 length, masked CRC-32C of the
  length, the payload, masked CRC-32C of the payload (little-endian)."""

  def __init__(self, path: str):
    self._f = open(path, "wb")

  def write(self, record: bytes) -> None:
    """Appends one record (length, its masked CRC-32C, the bytes, their masked CRC-32C).

    Args:
      record: the serialized record.
    """
    n = len(record).to_bytes(8, "little")
    self._f.write(n + _masked_crc(n) + record + _masked_crc(record))

  def close(self) -> None:
    self._f.close()


def write_dataset(
  out_dir: str,
  episodes: Iterable[dict[str, Any]],
  num_episodes: int,
  features,
  name: str = DEFAULT_NAME,
  split: str = "train",
  episodes_per_shard: int = 100,
  description: str = "",
  progress=None,
  file_format: str = FILE_FORMAT,
) -> list[int]:
  """Writes serialized episodes as ArrayRecord or TFRecord shards + TFDS metadata (written last).

  Each shard is written to a temporary name and renamed when complete; ``dataset_info.json`` and
  ``features.json`` appear only after every shard, so ``tfds.builder_from_directory`` never sees
  a partial dataset. ArrayRecord is read by ``builder.as_data_source`` (no TensorFlow); TFRecord by
  ``builder.as_dataset`` (tf.data, what TensorFlow-based RLDS loaders call).

  Args:
    out_dir: the dataset directory.
    episodes: episode dicts for `serialize_episode`, exactly `num_episodes` of them.
    num_episodes: how many.
    features: `features_spec(...)`.
    name: dataset name (shard prefix).
    split: split name.
    episodes_per_shard: shard size.
    description: dataset_info.json description.
    progress: called with 1 after each episode (e.g. a tqdm bar's update).
    file_format: ``"array_record"`` or ``"tfrecord"``.

  Returns:
    Episodes per shard.
  """
  import tensorflow_datasets as tfds
  from array_record.python import array_record_module
  from tensorflow_datasets.core import naming

  if file_format not in (FILE_FORMAT, "tfrecord"):
    raise ValueError(f"file_format must be 'array_record' or 'tfrecord', got {file_format!r}")
  if num_episodes < 1:
    raise ValueError("write_dataset: no episodes to write")
  os.makedirs(out_dir, exist_ok=True)
  n_shards = -(-num_episodes // max(1, int(episodes_per_shard)))
  per = -(-num_episodes // n_shards)
  paths = [
    os.path.join(out_dir, f"{name}-{split}.{file_format}-{s:05d}-of-{n_shards:05d}")
    for s in range(n_shards)
  ]
  lengths: list[int] = []
  it = iter(episodes)
  for path in paths:
    tmp = path + ".tmp"
    if file_format == FILE_FORMAT:
      w = array_record_module.ArrayRecordWriter(tmp, "group_size:1")
    else:
      w = TFRecordWriter(tmp)
    count = 0
    try:
      for _ in range(min(per, num_episodes - sum(lengths))):
        w.write(serialize_episode(next(it)))
        count += 1
        if progress is not None:
          progress(1)
      w.close()
    except BaseException:
      w.close()
      os.remove(tmp)
      raise
    os.replace(tmp, path)
    lengths.append(count)
  template = naming.ShardedFileTemplate(
    data_dir=out_dir, template=TEMPLATE, dataset_name=name, filetype_suffix=file_format
  )
  tfds.folder_dataset.write_metadata(
    data_dir=out_dir,
    features=features,
    filename_template=template,
    check_data=False,
    split_infos=[
      tfds.core.SplitInfo(
        name=split, shard_lengths=lengths, num_bytes=sum(os.path.getsize(p) for p in paths)
      )
    ],
    description=description,
  )
  return lengths
