"""Pseudo-labels for Vi-PRoM's visual-semantics loss (paper Sec. III-C-1, Eq. 2): every stored frame
of a record set labelled by a teacher (an ImageNet classifier or k-means over an encoder's
features), written as OUT/labels.npz + labels.json for `vipro_jax.data.loaders.load_pseudo_labels`.
"""

from __future__ import annotations

import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from vipro_jax import atomic_io
from vipro_jax.data import loaders as L
from vipro_jax.data import records as rec

KMEANS_TEMPERATURE = 0.1


class TeacherError(ValueError):
  """The teacher spec or file cannot be used; the message says what to supply."""


_HELP = (
  "supply an ImageNet-supervised torchvision ResNet-101 state dict (torchvision's "
  "resnet101-63fe2227.pth or resnet101-cd907fc2.pth) as --teacher=torchvision:resnet101:FILE, "
  "or use the documented fallback --teacher=kmeans:K --kmeans_encoder=SPEC"
)


# ------------------------------------------------------------------------------------------ frames
def iter_shard_frames(path: str, resize_size: int, image_size: int, batch_size: int):
  """Yield (record_ids, frame_index, uint8[b, S, S, 3]) batches over one shard, dataset order.

  Same host transform as the loaders' centre crop (`decode_resize` then the centre square).

  Args:
    path: one ArrayRecord shard.
    resize_size: short side after decoding.
    image_size: S, the centre crop.
    batch_size: frames per batch (the last may be smaller).

  Yields:
    ``(record_ids, frame_index, uint8[b, S, S, 3])``.
  """
  ids, fidx, imgs = [], [], []
  for raw in rec.read_shard(path):
    r = rec.deserialize(raw)
    rid = rec.record_id(r)
    for f, jpg in enumerate(r["frames"]):
      img = L.decode_resize(jpg, resize_size)
      y, x = L.crop_offsets(img.shape[0], img.shape[1], image_size, "center", None)
      imgs.append(img[y : y + image_size, x : x + image_size])
      ids.append(rid)
      fidx.append(f)
      if len(imgs) == batch_size:
        yield ids, np.asarray(fidx, np.int32), np.stack(imgs)
        ids, fidx, imgs = [], [], []
  if imgs:
    yield ids, np.asarray(fidx, np.int32), np.stack(imgs)


def _padded(fn: Callable, images: np.ndarray, batch_size: int) -> np.ndarray:
  """Run a fixed-shape jitted fn on a possibly short last batch (pad, then drop)."""
  n = images.shape[0]
  if n < batch_size:
    images = np.concatenate([images, np.zeros((batch_size - n,) + images.shape[1:], images.dtype)])
  return np.asarray(fn(images))[:n]


def _atomic_savez(path: str, **arrays) -> None:
  with atomic_io.atomic_path(path) as tmp, open(tmp, "wb") as f:
    np.savez(f, **arrays)


def map_shards(
  data_dir: str,
  parts_dir: str,
  tag: str,
  fn: Callable,
  *,
  resize_size: int,
  image_size: int,
  batch_size: int,
  progress: bool = True,
) -> list[str]:
  """For each shard, apply fn(uint8 batch) -> dict of per-frame arrays; save
  ``parts_dir/<tag>_i.npz`` (skipped when present, so an interrupted run resumes).

  Args:
    data_dir: a built dataset.
    parts_dir: where the per-shard parts go.
    tag: part file prefix.
    fn: ``uint8[b, S, S, 3] -> {name: per-frame array}``.
    resize_size, image_size, batch_size: as in `iter_shard_frames`.
    progress: show a progress bar.

  Returns:
    The part paths in dataset order.
  """
  index = L.DatasetIndex(data_dir)
  os.makedirs(parts_dir, exist_ok=True)
  out = []
  total = index.num_records * index.frames_per_record
  bar = tqdm(total=total, desc=f"{tag}", unit="frame", disable=not progress, dynamic_ncols=True)
  for i, path in enumerate(index.paths):
    part = os.path.join(parts_dir, f"{tag}_{i:05d}.npz")
    out.append(part)
    if os.path.exists(part):
      with np.load(part) as z:
        bar.update(len(z["record_ids"]))
      continue
    cols: dict[str, list] = {"record_ids": [], "frame_index": []}
    for ids, fidx, imgs in iter_shard_frames(path, resize_size, image_size, batch_size):
      res = fn(imgs)
      cols["record_ids"].extend(ids)
      cols["frame_index"].append(fidx)
      for k, v in res.items():
        cols.setdefault(k, []).append(v)
      bar.update(len(ids))
    arrays = {
      k: (np.asarray(v, dtype=str) if k == "record_ids" else np.concatenate(v))
      for k, v in cols.items()
      if len(v)
    }
    if not arrays.get("record_ids", np.zeros(0)).size:
      arrays = {"record_ids": np.zeros(0, str), "frame_index": np.zeros(0, np.int32)}
    _atomic_savez(part, **arrays)
  bar.close()
  return out


def _load_parts(paths, keys):
  cols = {k: [] for k in keys}
  for p in paths:
    with np.load(p) as z:
      if not len(z["record_ids"]):
        continue
      for k in keys:
        cols[k].append(z[k])
  return {k: np.concatenate(v) for k, v in cols.items()}


# ----------------------------------------------------------------------------------------- teachers
def parse_teacher(spec: str):
  """Parses ``--teacher``.

  Args:
    spec: ``kmeans:K`` or an encoder spec (a torchvision classifier).

  Returns:
    ``("kmeans", K)`` or ``("encoder", spec)``; TeacherError on anything else or a missing file.
  """
  if spec.startswith("kmeans:"):
    try:
      k = int(spec.split(":", 1)[1])
    except ValueError:
      raise TeacherError(f"--teacher={spec!r}: expected kmeans:K with an integer K") from None
    if k < 2:
      raise TeacherError(f"--teacher={spec!r}: K must be >= 2")
    return "kmeans", k
  if not spec.startswith("torchvision:"):
    raise TeacherError(f"--teacher={spec!r} is not a classifier teacher: {_HELP}")
  parts = spec.split(":", 2)
  if len(parts) != 3 or not parts[2]:
    raise TeacherError(f"--teacher={spec!r}: expected torchvision:ARCH:FILE; {_HELP}")
  if not os.path.isfile(parts[2]):
    raise TeacherError(f"teacher checkpoint {parts[2]!r} not found: {_HELP}")
  return "encoder", spec


def load_classifier(spec: str, num_classes: int | None = None):
  """Loads a torchvision classifier teacher.

  Args:
    spec: ``torchvision:ARCH:FILE``.
    num_classes: K (default: read from the file's ``fc``).

  Returns:
    ``(logits_fn(uint8[B, S, S, 3]) -> f32[B, K] (jitted), preprocess, K)``.
  """
  from vipro_jax.convert import load_encoder
  from vipro_jax.convert.common import CheckpointMismatchError

  path = spec.split(":", 2)[2]
  if num_classes is None:
    num_classes = _fc_classes(path)
  try:
    model, variables, pre = load_encoder(spec, num_classes=num_classes)
  except (CheckpointMismatchError, OSError, RuntimeError, ValueError, KeyError) as e:
    raise TeacherError(
      f"teacher checkpoint {path!r} could not be read as {spec.split(':')[1]} with "
      f"a {num_classes}-way fc head ({type(e).__name__}: {e}); {_HELP}"
    ) from e

  @jax.jit
  def logits_fn(images):
    return model.apply(variables, pre.normalize(images), train=False).astype(jnp.float32)

  return logits_fn, pre, num_classes


def _fc_classes(path: str) -> int:
  """Number of classes of the file's `fc.weight` (a torchvision classifier); TeacherError if none."""
  from vipro_jax.convert.common import load_foreign_state_dict

  try:
    sd = load_foreign_state_dict(path, ("state_dict", "model", "model_state_dict"))
  except Exception as e:  # unreadable file of any kind
    raise TeacherError(
      f"teacher checkpoint {path!r} is unreadable ({type(e).__name__}: {e}); {_HELP}"
    ) from e
  for key in ("fc.weight", "module.fc.weight"):
    if key in sd:
      return int(np.shape(sd[key])[0])
  raise TeacherError(
    f"teacher checkpoint {path!r} has no classifier (fc.weight): pseudo-labels need "
    f"the supervised ImageNet head; {_HELP}"
  )


def topk_from_logits(logits: np.ndarray, k: int) -> dict[str, np.ndarray]:
  """Full-softmax probabilities -> top1, topk_idx (descending), topk_prob.

  Args:
    logits: f[N, K].
    k: top-k kept.

  Returns:
    ``{"top1": int32[N], "topk_idx": int32[N, k], "topk_prob": f32[N, k]}``.
  """
  z = logits - logits.max(axis=1, keepdims=True)
  p = np.exp(z)
  p /= p.sum(axis=1, keepdims=True)
  idx = np.argsort(-p, axis=1, kind="stable")[:, :k].astype(np.int32)
  return {
    "top1": idx[:, 0].copy(),
    "topk_idx": idx,
    "topk_prob": np.take_along_axis(p, idx, axis=1).astype(np.float32),
  }


# ------------------------------------------------------------------------------------------ k-means
def spherical_kmeans(key: jax.Array, x: np.ndarray, k: int, iters: int = 20) -> np.ndarray:
  """Centroids f32[k, D] of L2-normalised x [N, D]: k-means++ seeding (D^2 sampling on
  1 - cos), then Lloyd iterations with re-normalised means; empty clusters keep their centroid.

  Args:
    key: PRNG key of the seeding.
    x: features [N, D] (normalised here), N >= k.
    k: clusters.
    iters: Lloyd iterations.

  Returns:
    f32[k, D] unit centroids.
  """
  if x.shape[0] < k:
    raise ValueError(f"k-means: {x.shape[0]} frames to fit, fewer than K={k}")
  x = jnp.asarray(x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12), jnp.float32)
  keys = jax.random.split(key, k)
  first = jax.random.randint(keys[0], (), 0, x.shape[0])
  cent = jnp.zeros((k, x.shape[1]), jnp.float32).at[0].set(x[first])
  d2 = jnp.maximum(1.0 - x @ cent[0], 0.0)

  def seed_step(i, carry):
    cent, d2 = carry
    j = jax.random.categorical(keys[i], jnp.log(d2 + 1e-12))
    cent = cent.at[i].set(x[j])
    return cent, jnp.minimum(d2, jnp.maximum(1.0 - x @ x[j], 0.0))

  cent, _ = jax.lax.fori_loop(1, k, seed_step, (cent, d2))

  def lloyd(_, cent):
    assign = jnp.argmax(x @ cent.T, axis=1)
    sums = jax.ops.segment_sum(x, assign, num_segments=k)
    norm = jnp.linalg.norm(sums, axis=1, keepdims=True)
    return jnp.where(norm > 0, sums / jnp.maximum(norm, 1e-12), cent)

  return np.asarray(jax.jit(lambda c: jax.lax.fori_loop(0, iters, lloyd, c))(cent))


def kmeans_logits(features: np.ndarray, centroids: np.ndarray) -> np.ndarray:
  """Cosine similarity of each feature row to each centroid over the temperature.

  Args:
    features: f[N, D].
    centroids: f[K, D], unit rows.

  Returns:
    f32[N, K] logits.
  """
  f = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
  return (f @ centroids.T) / KMEANS_TEMPERATURE


# --------------------------------------------------------------------------------------------- main
def label_dataset(
  teacher: str,
  data_dir: str,
  output_dir: str,
  *,
  kmeans_encoder: str = "",
  topk: int = 5,
  batch_size: int = 64,
  kmeans_iters: int = 20,
  kmeans_fit_max: int = 200_000,
  seed: int = 0,
  image_size: int | None = None,
  progress: bool = True,
) -> dict:
  """Labels every stored frame of ``data_dir`` in dataset order; resumable shard by shard.

  Teachers: ``torchvision:ARCH:FILE`` (the paper's ImageNet ResNet-101, or any torchvision
  classifier with an ``fc`` head; frames resized and centre-cropped as the teacher was evaluated;
  probabilities = softmax(logits)) or ``kmeans:K`` (the documented fallback without ImageNet
  weights: spherical k-means over ``kmeans_encoder``'s features, fitted on at most
  ``kmeans_fit_max`` frames drawn with ``seed``; probabilities = softmax(cos(f, c) / 0.1)).
  Each shard's labels (k-means: features) go to OUT/parts/ once complete; a re-run skips them.

  Args:
    teacher: the teacher spec (see above).
    data_dir: an EgoNet or image-folder build.
    output_dir: where labels.npz (record_ids str[R], frame_index int32[R], top1 int32[R],
      topk_idx int32[R, k], topk_prob f32[R, k]) and labels.json go.
    kmeans_encoder: encoder spec whose features k-means clusters (``kmeans:K`` only).
    topk: probabilities kept per frame.
    batch_size: frames per forward pass.
    kmeans_iters: Lloyd iterations.
    kmeans_fit_max: at most this many frames fit the centroids.
    seed: seed of the k-means fit.
    image_size: the teacher's input size (None: its own).
    progress: show progress bars.

  Returns:
    The labels.json metadata.

  Raises:
    TeacherError: a bad spec or an unreadable/missing teacher file, before any work.
  """
  kind, arg = parse_teacher(teacher)
  L.DatasetIndex(data_dir)  # fails early on a bad data dir
  parts = os.path.join(output_dir, "parts")
  os.makedirs(output_dir, exist_ok=True)
  meta = {
    "teacher": teacher,
    "data_dir": os.path.abspath(data_dir),
    "topk": topk,
    "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
  }
  if kind == "encoder":
    logits_fn, pre, num_classes = load_classifier(arg)
    size = image_size or pre.image_size
    resize = int(round(size * pre.resize_size / pre.image_size))
    if topk > num_classes:
      raise ValueError(f"--topk={topk} > the teacher's {num_classes} classes")
    fn = lambda imgs: topk_from_logits(_padded(logits_fn, imgs, batch_size), topk)
    paths = map_shards(
      data_dir,
      parts,
      "labels",
      fn,
      resize_size=resize,
      image_size=size,
      batch_size=batch_size,
      progress=progress,
    )
    cols = _load_parts(paths, ("record_ids", "frame_index", "top1", "topk_idx", "topk_prob"))
    meta.update(num_classes=num_classes, image_size=size, resize_size=resize, kind="classifier")
  else:
    if not kmeans_encoder:
      raise TeacherError(
        f"--teacher={teacher} needs --kmeans_encoder=SPEC (the encoder whose "
        "features are clustered, e.g. vipro:STAGE1_WORKDIR/encoder)"
      )
    from vipro_jax.convert import load_encoder

    try:
      model, variables, pre = load_encoder(kmeans_encoder)
    except (FileNotFoundError, OSError, ValueError) as e:
      raise TeacherError(f"--kmeans_encoder={kmeans_encoder!r} could not be loaded: {e}") from e
    size = image_size or pre.image_size
    resize = int(round(size * pre.resize_size / pre.image_size))
    embed = jax.jit(
      lambda im: model.apply(variables, pre.normalize(im), train=False).astype(jnp.float32)
    )
    fn = lambda imgs: {"features": _padded(embed, imgs, batch_size).astype(np.float16)}
    fpaths = map_shards(
      data_dir,
      parts,
      "features",
      fn,
      resize_size=resize,
      image_size=size,
      batch_size=batch_size,
      progress=progress,
    )
    feats = _load_parts(fpaths, ("record_ids", "frame_index", "features"))
    x = feats["features"].astype(np.float32)
    rng = np.random.default_rng(seed)
    fit = x if len(x) <= kmeans_fit_max else x[rng.choice(len(x), kmeans_fit_max, replace=False)]
    cent = spherical_kmeans(jax.random.PRNGKey(seed), fit, arg, kmeans_iters)
    if topk > arg:
      raise ValueError(f"--topk={topk} > K={arg}")
    cols = {
      "record_ids": feats["record_ids"],
      "frame_index": feats["frame_index"],
      **topk_from_logits(kmeans_logits(x, cent), topk),
    }
    np.save(os.path.join(output_dir, "centroids.npy"), cent)
    meta.update(
      num_classes=arg,
      image_size=size,
      resize_size=resize,
      kind="kmeans",
      kmeans_encoder=kmeans_encoder,
      kmeans_iters=kmeans_iters,
      kmeans_fit=len(fit),
      kmeans_temperature=KMEANS_TEMPERATURE,
      deviation="k-means clusters of a self-supervised encoder's features replace the "
      "paper's ImageNet ResNet-101 classes (no ImageNet weights available)",
    )
  meta["num_rows"] = int(len(cols["record_ids"]))
  meta["class_histogram_top"] = np.bincount(cols["top1"], minlength=meta["num_classes"]).tolist()[
    :50
  ]
  _atomic_savez(
    os.path.join(output_dir, "labels.npz"),
    record_ids=cols["record_ids"].astype(str),
    frame_index=cols["frame_index"].astype(np.int32),
    top1=cols["top1"].astype(np.int32),
    topk_idx=cols["topk_idx"].astype(np.int32),
    topk_prob=cols["topk_prob"].astype(np.float32),
  )
  rec.write_json_atomic(os.path.join(output_dir, "labels.json"), meta)
  return meta
