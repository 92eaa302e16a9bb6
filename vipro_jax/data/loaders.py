"""grain pipelines over EgoNet / image-folder shards (`frame_loader`, `clip_loader`, `r3m_loader`):
checkpointable iterators of uint8 batches (host: decode + resize + crop or pad; augmentation on
device).
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Iterator, Sequence

import cv2
import grain
import numpy as np

from vipro_jax.data import records as rec
from vipro_jax.data import text

# Modules the map functions use, imported by every loader worker process before its threads start:
# Python 3.11 can deadlock when several threads import one package for the first time at once.
_WORKER_MODULES = ("cv2", "numpy", "array_record.python.array_record_module", "grain")

# ---------------------------------------------------------------------------------- dataset index


class DatasetIndex:
  """What a loader needs to know about a built dataset directory."""

  def __init__(self, data_dir: str):
    self.data_dir = data_dir
    self.manifest = rec.load_manifest(data_dir)
    self.paths = rec.shard_paths(data_dir, self.manifest)
    self.kind = "imagefolder" if self.manifest["format"] == rec.FORMAT_IMAGEFOLDER else "egonet"
    cfg = self.manifest.get("config", {})
    self.frames_per_record = 1 if self.kind == "imagefolder" else int(cfg.get("frames_per_clip", 3))
    self.num_records = sum(s["num_records"] for s in self.manifest["shards"])
    if self.num_records == 0:
      raise ValueError(
        f"{data_dir}: the dataset has no records (manifest counts: {self.manifest.get('counts')})"
      )

  def record_ids(self) -> np.ndarray:
    """Every record's id, in dataset order (from the shard sidecars).

    Returns:
      str[R]; ValueError when the sidecars do not list exactly `num_records` ids.
    """
    ids: list[str] = []
    for s in self.manifest["shards"]:
      if s["num_records"] == 0:
        continue
      with open(os.path.join(self.data_dir, s["file"] + ".json")) as f:
        ids.extend(json.load(f)["record_ids"])
    if len(ids) != self.num_records:
      raise ValueError(
        f"{self.data_dir}: sidecars list {len(ids)} ids for {self.num_records} records"
      )
    return np.asarray(ids, dtype=str)

  def video_index(self) -> np.ndarray:
    """Index of each record's video uid (EgoNet), in dataset order.

    Returns:
      int32[R], indices into the sorted set of the manifest's video uids.
    """
    vids = [v for s in self.manifest["shards"] if s["num_records"] for v in s["videos"]]
    uid_to_i = {u: i for i, u in enumerate(sorted(set(vids)))}
    ids = self.record_ids()
    # clip ids are f"{video_uid}_{ms:010d}_{hash8}"
    return np.asarray([uid_to_i[c.rsplit("_", 2)[0]] for c in ids], np.int32)


# ----------------------------------------------------------------------------------- image work


def _reduce_factor(h: int, w: int, target_short: int) -> int:
  s = min(h, w)
  for f in (8, 4, 2):
    if s // f >= target_short:
      return f
  return 1


def _jpeg_size(data: bytes) -> tuple[int, int]:
  """(H, W) from a JPEG's SOF marker without decoding (0, 0 if not found)."""
  i, n = 2, len(data)
  while i + 9 < n:
    if data[i] != 0xFF:
      i += 1
      continue
    marker = data[i + 1]
    if marker in (0xC0, 0xC1, 0xC2):
      return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
    if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
      i += 2
      continue
    i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
  return 0, 0


def decode_resize(data: bytes, resize_size: int) -> np.ndarray:
  """JPEG -> RGB uint8 with short side == resize_size (reduced-scale decode when possible).

  Args:
    data: the JPEG's bytes.
    resize_size: the short side wanted.

  Returns:
    uint8 [H, W, 3] with min(H, W) == resize_size.
  """
  h, w = _jpeg_size(data)
  f = _reduce_factor(h, w, resize_size) if h else 1
  img = rec.decode_jpeg(data, f)
  return rec.resize_short_side(img, resize_size)


FULL_FRAME = "none"  # crop mode: whole frames, padded to one shape, true size alongside
MAX_ASPECT = 16 / 9  # default padded shape: (short side, ceil(short side x 16 / 9)), Ego4D's frames


def default_frame_shape(short_side: int) -> tuple[int, int]:
  """(H, W) every full frame is padded to when no ``frame_shape`` is given: landscape up to 16:9.

  Args:
    short_side: the resized short side.

  Returns:
    ``(short_side, ceil(short_side x 16/9))``.
  """
  return int(short_side), int(np.ceil(round(short_side * MAX_ASPECT, 6)))


def fit_and_pad(img: np.ndarray, frame_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
  """Place a frame in a fixed ``frame_shape`` array: (uint8[H, W, 3], true size int32[2]).

  A frame larger than ``frame_shape`` in either side is first shrunk (aspect kept) to fit; the
  rest is filled by repeating the last row / column (edge padding), so the resampler's border taps
  of a crop touching the frame's edge see the edge pixels, as torchvision's crop-then-resize does.

  Args:
    img: uint8 [h, w, 3].
    frame_shape: (H, W).

  Returns:
    ``(uint8[H, W, 3], true size int32[2])``.
  """
  H, W = int(frame_shape[0]), int(frame_shape[1])
  h, w = img.shape[:2]
  if h > H or w > W:
    s = min(H / h, W / w)
    nh, nw = max(1, min(H, int(round(h * s)))), max(1, min(W, int(round(w * s))))
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    h, w = nh, nw
  if (h, w) != (H, W):
    img = np.pad(img, ((0, H - h), (0, W - w), (0, 0)), mode="edge")
  return np.ascontiguousarray(img), np.asarray([h, w], np.int32)


def crop_offsets(
  h: int, w: int, size: int, crop: str, rng: np.random.Generator | None
) -> tuple[int, int]:
  """Top-left corner of a ``size`` x ``size`` crop of an ``h`` x ``w`` image.

  Args:
    h: image height.
    w: image width.
    size: crop side (at most min(h, w), else ValueError).
    crop: "center" or "random" (uniform over every valid corner).
    rng: the generator "random" draws from.

  Returns:
    (top, left).
  """
  if h < size or w < size:
    raise ValueError(f"image {h}x{w} smaller than crop {size}")
  if crop == "center":
    return (h - size) // 2, (w - size) // 2
  if crop == "random":
    return int(rng.integers(0, h - size + 1)), int(rng.integers(0, w - size + 1))
  raise ValueError(f"crop={crop!r}: expected 'random', 'center' or {FULL_FRAME!r}")


def r3m_frame_indices(num_frames: int, rng: np.random.Generator, alpha: float = 0.2) -> np.ndarray:
  """R3M's draws over a clip of ``num_frames`` frames (its Ego4D loader, 1-based there, 0-based
  here): int64[5] = (start, s0, s1, s2, end) with start in the first ``alpha`` of the clip, end in
  the last ``alpha`` (never the very last frame, as R3M), and s0 < s1 <= s2 (s1 never the first
  or last frame). Needs at least 3 frames.

  Args:
    num_frames: frames in the clip.
    rng: numpy generator.
    alpha: start / end fraction.

  Returns:
    int64[5] frame indices.
  """
  n = int(num_frames)
  if n < 3:
    raise ValueError(f"R3M's frame sampling needs clips of >= 3 frames, got {n}")
  start = rng.integers(1, 2 + int(alpha * n))
  end = rng.integers(max(1, int((1 - alpha) * n) - 1), n)
  s1 = rng.integers(2, n)
  s0 = rng.integers(1, s1)
  s2 = rng.integers(s1, n + 1)
  return np.asarray([start, s0, s1, s2, end], np.int64) - 1


# ----------------------------------------------------------------------------------- pseudo labels


def load_pseudo_labels(path: str, index: DatasetIndex, mode: str = "hard") -> dict[str, np.ndarray]:
  """Join ``labels.npz`` (record_ids, frame_index, top1, topk_idx, topk_prob) to dataset order.

  Returns per stored frame (flat index ``r * F + f``): ``top1`` int32[R*F] (-1 if unlabelled) and,
  for ``mode="soft"``, ``topk_idx`` int32[R*F, k], ``topk_prob`` f32[R*F, k] and ``num_classes`` K
  (from labels.json, else max index + 1); loaders scatter them into ``pseudo_probs`` f32[K].

  Args:
    path: ``labels.npz`` or its directory.
    index: the dataset's `DatasetIndex`.
    mode: ``"hard"`` or ``"soft"``.

  Returns:
    The dict above.
  """
  p = path if path.endswith(".npz") else os.path.join(path, "labels.npz")
  if not os.path.isfile(p):
    raise FileNotFoundError(f"pseudo labels {p} not found (written by experiments.pseudo_labels)")
  z = np.load(p)
  for k in ("record_ids", "frame_index", "top1"):
    if k not in z:
      raise ValueError(f"{p}: missing key {k!r} (has {sorted(z.files)})")
  ids = index.record_ids()
  order = np.argsort(ids)
  sorted_ids = ids[order]
  lab_ids = z["record_ids"].astype(str)
  pos = np.searchsorted(sorted_ids, lab_ids)
  pos = np.clip(pos, 0, len(sorted_ids) - 1)
  found = sorted_ids[pos] == lab_ids
  if not found.all():
    bad = lab_ids[~found][:3]
    raise ValueError(
      f"{p}: {int((~found).sum())} labelled record ids are not in {index.data_dir} (e.g. {list(bad)})"
    )
  F = index.frames_per_record
  fi = z["frame_index"].astype(np.int64)
  if ((fi < 0) | (fi >= F)).any():
    raise ValueError(f"{p}: frame_index outside [0, {F})")
  flat = order[pos] * F + fi
  top1 = np.full(index.num_records * F, -1, np.int32)
  top1[flat] = z["top1"].astype(np.int32)
  out = {"top1": top1}
  if mode == "soft":
    for k in ("topk_idx", "topk_prob"):
      if k not in z:
        raise ValueError(f"{p}: pseudo_mode='soft' needs key {k!r}")
    meta_p = os.path.join(os.path.dirname(p), "labels.json")
    k_classes = None
    if os.path.isfile(meta_p):
      with open(meta_p) as f:
        k_classes = json.load(f).get("num_classes")
    k_classes = int(k_classes or int(z["topk_idx"].max()) + 1)
    k = z["topk_idx"].shape[1]
    # sparse per frame (top-k), made dense per sample: a dense [R*F, K] table would not fit at scale
    idx = np.zeros((index.num_records * F, k), np.int32)
    prob = np.zeros((index.num_records * F, k), np.float32)
    idx[flat], prob[flat] = z["topk_idx"].astype(np.int32), z["topk_prob"].astype(np.float32)
    out.update(topk_idx=idx, topk_prob=prob, num_classes=k_classes)
  elif mode != "hard":
    raise ValueError(f"pseudo_mode={mode!r}: expected 'hard' or 'soft'")
  return out


def _dense_probs(labels: dict[str, Any], flat: int) -> np.ndarray:
  p = np.zeros(labels["num_classes"], np.float32)
  np.add.at(p, labels["topk_idx"][flat], labels["topk_prob"][flat])
  return p


# ----------------------------------------------------------------------------------- transforms


class _Reader:
  """Picklable random-access reader. The ArrayRecord files are opened when the reader is made and
  again when a worker process unpickles it, never lazily from a prefetch thread."""

  def __init__(self, paths: Sequence[str]):
    self.paths = list(paths)
    self._src = grain.sources.ArrayRecordDataSource(self.paths)

  def __getitem__(self, i: int) -> dict[str, Any]:
    return rec.deserialize(self._src[int(i)])

  def __getstate__(self):
    return {"paths": self.paths}

  def __setstate__(self, state):
    self.__init__(state["paths"])


def _init_worker(worker_index: int, worker_count: int) -> None:
  """grain's per-process initialiser: imports what the map functions need in the main thread."""
  del worker_index, worker_count
  import importlib

  for name in _WORKER_MODULES:
    importlib.import_module(name)


class _FrameMap:
  def __init__(
    self,
    reader,
    F,
    image_size,
    resize_size,
    crop,
    labels,
    with_ids,
    is_imagefolder,
    frame_shape=None,
  ):
    self.reader, self.F = reader, F
    self.image_size, self.resize_size, self.crop = image_size, resize_size, crop
    self.frame_shape = frame_shape
    self.labels, self.with_ids, self.is_imagefolder = labels, with_ids, is_imagefolder

  def __call__(self, flat: int, rng: np.random.Generator) -> dict[str, Any]:
    r, f = divmod(int(flat), self.F)
    record = self.reader[r]
    img = decode_resize(record["frames"][f], self.resize_size)
    if self.crop == FULL_FRAME:
      image, hw = fit_and_pad(img, self.frame_shape)
      out = {"image": image, "image_hw": hw}
    else:
      y, x = crop_offsets(img.shape[0], img.shape[1], self.image_size, self.crop, rng)
      out = {"image": np.ascontiguousarray(img[y : y + self.image_size, x : x + self.image_size])}
    if self.is_imagefolder:
      out["label"] = np.int32(record["label"])
    if self.with_ids:
      out["record_id"] = np.asarray(rec.record_id(record))
      out["frame_index"] = np.int32(f)
    if self.labels is not None:
      if "topk_idx" in self.labels:
        out["pseudo_probs"] = _dense_probs(self.labels, flat)
      else:
        out["pseudo_label"] = self.labels["top1"][flat]
    return out


class _ClipMap:
  """Clip sampling for Vi-PRoM stage 2 (shuffled order) and R3M (temporal order + language)."""

  def __init__(
    self,
    reader,
    F,
    image_size,
    resize_size,
    crop,
    num_frames,
    mode,
    labels=None,
    lang=None,
    video_index=None,
    with_ids=False,
    frame_shape=None,
    alpha=0.2,
  ):
    self.reader, self.F, self.num_frames, self.mode = reader, F, num_frames, mode
    self.image_size, self.resize_size, self.crop = image_size, resize_size, crop
    self.labels, self.lang, self.video_index, self.with_ids = labels, lang, video_index, with_ids
    self.frame_shape, self.alpha = frame_shape, alpha

  def _frames(self, record, idx, rng, out):
    imgs = [decode_resize(record["frames"][i], self.resize_size) for i in idx]
    if self.crop == FULL_FRAME:  # whole frames; the clip's crop is drawn on device
      placed = [fit_and_pad(im, self.frame_shape) for im in imgs]
      out["image_hw"] = placed[0][1]
      if any((hw != out["image_hw"]).any() for _, hw in placed):
        raise ValueError(f"clip {rec.record_id(record)}: frames of different sizes")
      return np.stack([im for im, _ in placed])
    y, x = crop_offsets(
      imgs[0].shape[0], imgs[0].shape[1], self.image_size, self.crop, rng
    )  # one crop per clip
    s = self.image_size
    return np.stack([im[y : y + s, x : x + s] for im in imgs])

  def __call__(self, r: int, rng: np.random.Generator) -> dict[str, Any]:
    r = int(r)
    record = self.reader[r]
    F, N = len(record["frames"]), self.num_frames
    out: dict[str, Any] = {}
    if self.mode == "order":
      idx = np.sort(rng.choice(F, N, replace=False)) if N < F else np.arange(F)
      perm = rng.permutation(N)
      frames = self._frames(record, idx, rng, out)
      out["frames"] = frames[perm]
      out["order"] = perm.astype(np.int32)
      if self.labels is not None:
        # Unlabelled frames (top1 -1) are masked, their label slot holds 0: a -1 would index
        # class K-1 in the loss.
        flat = r * self.F + idx
        lab = self.labels["top1"][flat]
        valid = lab >= 0
        mid = len(idx) // 2
        out["pseudo_mask"] = np.bool_(valid[mid])
        out["frame_pseudo_mask"] = valid[perm]
        if "topk_idx" in self.labels:
          probs = np.stack([_dense_probs(self.labels, int(f)) for f in flat])
          out["pseudo_probs"] = probs[mid]
          out["frame_pseudo_probs"] = probs[perm]
        else:
          lab = np.maximum(lab, 0).astype(np.int32)
          out["pseudo_label"] = lab[mid]
          out["frame_pseudo_label"] = lab[perm]
    else:  # r3m: R3M's (start, s0, s1, s2, end) draws
      idx = r3m_frame_indices(F, rng, self.alpha)
      out["frames"] = self._frames(record, idx, rng, out)
      out["times"] = np.asarray(record["frame_times"], np.float32)[idx]
      out["frame_index"] = idx.astype(np.int32)
      out["lang"] = np.asarray(self.lang.get(r), np.float32)
      out["video_index"] = np.int32(self.video_index[r])
    if self.with_ids:
      out["record_id"] = np.asarray(rec.record_id(record))
    return out


class _LazyMemmap:
  """Picklable handle to a per-record .npy array, memory-mapped in each worker."""

  def __init__(self, path: str):
    self.path, self._a = path, None

  def get(self, i: int) -> np.ndarray:
    if self._a is None:
      self._a = np.load(self.path, mmap_mode="r")
    return self._a[i]

  def __getstate__(self):
    return {"path": self.path, "_a": None}


def _stack(items: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
  return {k: np.stack([it[k] for it in items]) for k in items[0]}


# ----------------------------------------------------------------------------------- pipelines


def _host(process_index, process_count):
  if process_index is None or process_count is None:
    import jax

    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
  if not 0 <= process_index < process_count:
    raise ValueError(f"process_index={process_index} not in [0, {process_count})")
  return process_index, process_count


def _pipeline(
  n: int,
  fn,
  batch_size: int,
  seed: int,
  num_epochs,
  process_index,
  process_count,
  num_workers: int,
  buffer: int,
  shuffle: bool = True,
  drop_remainder: bool = True,
):
  pi, pc = _host(process_index, process_count)
  ds = grain.MapDataset.range(n)[pi::pc]
  if len(ds) < batch_size and drop_remainder:
    raise ValueError(f"host {pi}/{pc} holds {len(ds)} samples, fewer than batch_size={batch_size}")
  if shuffle:
    ds = ds.shuffle(seed=seed)
  ds = ds.repeat(num_epochs)
  ds = ds.random_map(fn, seed=seed)
  ds = ds.batch(batch_size, drop_remainder=drop_remainder, batch_fn=_stack)
  it = ds.to_iter_dataset()
  if num_workers > 0:
    it = it.mp_prefetch(
      grain.MultiprocessingOptions(num_workers=num_workers, per_worker_buffer_size=buffer),
      worker_init_fn=_init_worker,
    )
  return iter(it)


def frame_loader(
  data_dir: str,
  batch_size: int,
  image_size: int,
  seed: int,
  *,
  resize_size: int | None = None,
  crop: str = "random",
  num_epochs: int | None = None,
  process_index: int | None = None,
  process_count: int | None = None,
  num_workers: int = 0,
  per_worker_buffer_size: int = 2,
  pseudo_labels: str | None = None,
  pseudo_mode: str = "hard",
  with_ids: bool = False,
  shuffle: bool = True,
  drop_remainder: bool = True,
  frame_shape: tuple[int, int] | None = None,
) -> Iterator[dict[str, np.ndarray]]:
  """Single frames (MoCo-v3, MAE, supervised ImageNet); the sample space is every stored frame.

  Batches: ``{"image": uint8[B, H, W, 3], "image_hw": int32[B, 2] (crop="none"), "record_id":
  str[B] and "frame_index": int32[B] (with_ids), "label": int32[B] (image folders),
  "pseudo_label": int32[B] | "pseudo_probs": f32[B, K] (with pseudo_labels)}``.

  Common to the three loaders: deterministic order for a given ``seed`` (a fresh shuffle per
  epoch); disjoint per-host shards (``process_index`` / ``process_count``, default
  ``jax.process_index()`` / ``jax.process_count()``); ``num_workers`` decode processes (0 = in the
  calling thread); ``num_epochs=None`` iterates forever; batches drop the remainder unless
  ``drop_remainder=False`` (frame_loader only). Host-side work is a decode + resize (short side ->
  ``resize_size``, default ``image_size``) and either a crop to ``image_size`` square
  (``crop="random"`` or ``"center"``) or, with ``crop="none"``, the whole frame edge-padded to
  ``frame_shape`` (default `default_frame_shape`; larger frames are shrunk to fit) with its true
  size in ``"image_hw"``. The result is a grain ``DatasetIterator``: ``it.get_state()`` /
  ``it.set_state(state)`` make it checkpointable.

  For a labelling / feature pass over every frame once: ``num_epochs=1, shuffle=False,
  drop_remainder=False, crop="center", with_ids=True`` (the last batch is then smaller).
  ``crop="none"``: whole frames (short side ``resize_size``) padded to ``frame_shape`` with
  ``"image_hw"`` alongside, for crops drawn over the whole frame on device.

  Args:
    data_dir: a built EgoNet or image-folder dataset.
    batch_size: B, this process's batch.
    image_size: crop side.
    seed: shuffle seed.
    resize_size: short side after decoding (default ``image_size``).
    crop: ``"random"``, ``"center"`` or ``"none"``.
    num_epochs: passes over the data (None: forever).
    process_index, process_count: this host's shard (default jax's).
    num_workers: decode processes (0: in the calling thread).
    per_worker_buffer_size: grain's prefetch per worker.
    pseudo_labels: a ``labels.npz`` (or its directory) to attach.
    pseudo_mode: ``"hard"`` (top-1) or ``"soft"`` (top-k probabilities).
    with_ids: add ``record_id`` / ``frame_index``.
    shuffle: shuffle each epoch.
    drop_remainder: drop a last partial batch.
    frame_shape: (H, W) of the padded frames with ``crop="none"``.

  Returns:
    The checkpointable batch iterator.
  """
  index = DatasetIndex(data_dir)
  labels = load_pseudo_labels(pseudo_labels, index, pseudo_mode) if pseudo_labels else None
  resize = resize_size or image_size
  fn = _FrameMap(
    _Reader(index.paths),
    index.frames_per_record,
    image_size,
    resize,
    _check_crop(crop),
    labels,
    with_ids,
    index.kind == "imagefolder",
    _frame_shape(frame_shape, resize),
  )
  n = index.num_records * index.frames_per_record
  if labels is not None:  # only labelled frames
    keep = np.flatnonzero(labels["top1"] >= 0)
    fn = _Subset(fn, keep)
    n = len(keep)
  return _pipeline(
    n,
    fn,
    batch_size,
    seed,
    num_epochs,
    process_index,
    process_count,
    num_workers,
    per_worker_buffer_size,
    shuffle,
    drop_remainder,
  )


def _check_crop(crop: str) -> str:
  if crop not in ("random", "center", FULL_FRAME):
    raise ValueError(f"crop={crop!r}: expected 'random', 'center' or {FULL_FRAME!r}")
  return crop


def _frame_shape(frame_shape, resize: int) -> tuple[int, int]:
  if not frame_shape:
    return default_frame_shape(resize)
  if len(frame_shape) != 2 or min(frame_shape) < 8:
    raise ValueError(f"frame_shape={tuple(frame_shape)}: expected (H, W), both >= 8")
  return int(frame_shape[0]), int(frame_shape[1])


class _Subset:
  def __init__(self, fn, keep):
    self.fn, self.keep = fn, keep

  def __call__(self, i, rng):
    return self.fn(int(self.keep[int(i)]), rng)


def clip_loader(
  data_dir: str,
  batch_size: int,
  image_size: int,
  num_frames: int,
  seed: int,
  pseudo_labels: str | None = None,
  *,
  pseudo_mode: str = "hard",
  resize_size: int | None = None,
  crop: str = "random",
  num_epochs: int | None = None,
  process_index: int | None = None,
  process_count: int | None = None,
  num_workers: int = 0,
  per_worker_buffer_size: int = 2,
  with_ids: bool = False,
  frame_shape: tuple[int, int] | None = None,
) -> Iterator[dict[str, np.ndarray]]:
  """Whole clips, frames shuffled, with their order labels (Vi-PRoM stage 2).

  N = ``num_frames`` frames are sampled in order from one clip, then shuffled. Batches:
  ``{"frames": uint8[B, N, H, W, 3]`` (shuffled), ``"order": int32[B, N]`` (``frames[b, i]`` is
  frame ``order[b, i]`` of the N sampled ones), ``"pseudo_label": int32[B]`` (label of the clip's
  middle stored frame) and ``"frame_pseudo_label": int32[B, N]`` aligned with ``frames``, with
  ``"pseudo_mask": bool[B]`` / ``"frame_pseudo_mask": bool[B, N]`` (False: no label, slot holds 0);
  or ``"pseudo_probs": f32[B, K]`` / ``"frame_pseudo_probs": f32[B, N, K]`` with
  ``pseudo_mode="soft"``; ``"image_hw": int32[B, 2]`` with ``crop="none"``}``. Sharding, order,
  cropping and checkpointing as in `frame_loader`.

  Args:
    data_dir: a built EgoNet dataset.
    num_frames: N, 2 <= N <= stored frames per clip.
    pseudo_labels: a ``labels.npz`` (or its directory) to attach.
    batch_size, image_size, seed, pseudo_mode, resize_size, crop, num_epochs, process_index,
      process_count, num_workers, per_worker_buffer_size, with_ids, frame_shape: as in
      `frame_loader`.

  Returns:
    The checkpointable batch iterator.
  """
  index = DatasetIndex(data_dir)
  if index.kind != "egonet":
    raise ValueError(f"clip_loader needs an EgoNet dataset; {data_dir} is an image folder")
  if not 2 <= num_frames <= index.frames_per_record:
    raise ValueError(
      f"num_frames={num_frames}: clips of {data_dir} hold {index.frames_per_record} frames"
    )
  labels = load_pseudo_labels(pseudo_labels, index, pseudo_mode) if pseudo_labels else None
  resize = resize_size or image_size
  fn = _ClipMap(
    _Reader(index.paths),
    index.frames_per_record,
    image_size,
    resize,
    _check_crop(crop),
    num_frames,
    "order",
    labels=labels,
    with_ids=with_ids,
    frame_shape=_frame_shape(frame_shape, resize),
  )
  return _pipeline(
    index.num_records,
    fn,
    batch_size,
    seed,
    num_epochs,
    process_index,
    process_count,
    num_workers,
    per_worker_buffer_size,
  )


def r3m_loader(
  data_dir: str,
  batch_size: int,
  image_size: int,
  seed: int,
  *,
  num_frames: int = 5,
  embed_fn: Callable | None = None,
  resize_size: int | None = None,
  crop: str = "random",
  num_epochs: int | None = None,
  process_index: int | None = None,
  process_count: int | None = None,
  num_workers: int = 0,
  per_worker_buffer_size: int = 2,
  with_ids: bool = False,
  frame_shape: tuple[int, int] | None = None,
  alpha: float = 0.2,
  min_clip_frames: int = 3,
) -> Iterator[dict[str, np.ndarray]]:
  """R3M's five frames per clip (``r3m_frame_indices``) + narration embeddings. Builds the
  embedding cache if absent (with ``embed_fn``, default MiniLM; see vipro_jax.data.text).
  ``min_clip_frames``: refuse a build with fewer stored frames per clip (R3M's time-contrastive
  draws need a dense clip: build with a smaller ``--stride``).

  Batches: ``{"frames": uint8[B, 5, H, W, 3]`` (R3M's start, s0, s1, s2, end draws),
  ``"times": f32[B, 5]`` (seconds in the video), ``"frame_index": int32[B, 5]``, ``"lang":
  f32[B, D]`` (cached narration embedding), ``"video_index": int32[B]}``. Sharding, order,
  cropping and checkpointing as in `frame_loader`.

  Args:
    data_dir: a built EgoNet dataset.
    num_frames: frames drawn per clip (R3M: 5).
    embed_fn: narration embedder used when the cache must be built.
    alpha: start / end fraction of the clip (`r3m_frame_indices`).
    min_clip_frames: see above.
    batch_size, image_size, seed, resize_size, crop, num_epochs, process_index, process_count,
      num_workers, per_worker_buffer_size, with_ids, frame_shape: as in `frame_loader`.

  Returns:
    The checkpointable batch iterator.
  """
  index = DatasetIndex(data_dir)
  if index.kind != "egonet":
    raise ValueError(f"r3m_loader needs an EgoNet dataset; {data_dir} is an image folder")
  if num_frames != 5:
    raise ValueError(f"num_frames={num_frames}: R3M samples 5 frames (start, s0, s1, s2, end)")
  need = max(3, int(min_clip_frames))
  if index.frames_per_record < need:
    raise ValueError(
      f"{data_dir}: clips hold {index.frames_per_record} frames, R3M's sampling here needs >= "
      f"{need} (build EgoNet with a denser --stride, e.g. --stride=3 for 10 frames per 1 s clip)"
    )
  if not 0.0 < alpha <= 0.5:
    raise ValueError(f"alpha={alpha}: R3M's start / end window must be in (0, 0.5]")
  if not os.path.isfile(os.path.join(data_dir, text.CACHE)):
    text.build_narration_cache(data_dir, embed_fn)
  ids, _ = text.cache_ids(data_dir)
  if not np.array_equal(ids, index.record_ids()):
    raise ValueError(
      f"{data_dir}/{text.CACHE} does not match the shards (stale cache: delete it to rebuild)"
    )
  resize = resize_size or image_size
  fn = _ClipMap(
    _Reader(index.paths),
    index.frames_per_record,
    image_size,
    resize,
    _check_crop(crop),
    num_frames,
    "r3m",
    lang=_LazyMemmap(text.embeddings_path(data_dir)),
    video_index=index.video_index(),
    with_ids=with_ids,
    frame_shape=_frame_shape(frame_shape, resize),
    alpha=alpha,
  )
  return _pipeline(
    index.num_records,
    fn,
    batch_size,
    seed,
    num_epochs,
    process_index,
    process_count,
    num_workers,
    per_worker_buffer_size,
  )
