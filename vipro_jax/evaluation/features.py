"""Frozen-encoder feature cache for demonstration frames.

Contract
- ``embed_frames(embed_fn, frames uint8[T, H, W, 3], batch_size)`` -> f32[T, D]: fixed-size jitted
  batches (the last one padded, so one compilation per shape); ``embed_fn`` is
  ``vipro_jax.convert.make_embed_fn(...)`` (resize 256 -> centre crop 224 -> the encoder's
  normalisation, frozen, inference mode).
- ``encoder_fingerprint(spec, variables, preprocess)``: sha256 over the spec, the preprocessing and
  every parameter's bytes, so a changed checkpoint at the same path never reuses stale features.
- ``FeatureCache(root).demo_features(...)`` caches per demonstration *episode* (key = encoder
  fingerprint, suite, task, camera, episode file name + size + mtime, image size), so the 5-, 10-
  and 25-demo sets of a task share the episodes they have in common; each entry is written
  atomically (``.npy`` via rename) and reused by later cells, runs and shards.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Callable, Sequence

import jax
import numpy as np

from vipro_jax import atomic_io


def embed_frames(
  embed_fn: Callable,
  frames: np.ndarray,
  batch_size: int = 64,
  progress: bool = False,
  desc: str = "embed",
) -> np.ndarray:
  """Embeds ``frames`` uint8[T, H, W, 3] in batches of ``batch_size`` -> f32[T, D]."""
  from tqdm.auto import tqdm

  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(
      f"embed_frames: want uint8[T, H, W, 3], got {frames.dtype}{list(frames.shape)}"
    )
  t = len(frames)
  outs = []
  for start in tqdm(range(0, t, batch_size), desc=desc, disable=not progress, leave=False):
    chunk = frames[start : start + batch_size]
    n = len(chunk)
    if n < batch_size:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch_size - n, 0)])
    outs.append(embed_fn(chunk)[:n])  # dispatched asynchronously; gathered below
  return (
    np.concatenate([np.asarray(o, np.float32) for o in outs])
    if outs
    else np.zeros((0, 0), np.float32)
  )


def _hash_update_tree(h, tree) -> None:
  leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
  for path, leaf in leaves:
    a = np.ascontiguousarray(np.asarray(leaf))
    h.update(jax.tree_util.keystr(path).encode())
    h.update(str(a.dtype).encode() + str(a.shape).encode())
    h.update(a.tobytes())


def encoder_fingerprint(spec: str, variables: Any, preprocess: Any = None) -> str:
  """sha256 hex of (spec, preprocess, parameter bytes)."""
  h = hashlib.sha256()
  h.update(str(spec).encode())
  if preprocess is not None:
    pre = preprocess.to_dict() if hasattr(preprocess, "to_dict") else repr(preprocess)
    h.update(json.dumps(pre, sort_keys=True, default=str).encode())
  _hash_update_tree(h, variables)
  return h.hexdigest()


def _file_tag(path: str) -> str:
  st = os.stat(path)
  return hashlib.sha256(
    f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}".encode()
  ).hexdigest()[:16]


class FeatureCache:
  """Per-episode feature store under ``root`` (see module docstring). ``root=None``: no disk."""

  def __init__(self, root: str | None):
    self.root = root
    self.hits = 0
    self.misses = 0

  def entry_path(
    self,
    encoder_fp: str,
    suite: str,
    task: str,
    camera: str,
    episode_path: str,
    image_size: int | None,
  ) -> str:
    name = os.path.splitext(os.path.basename(episode_path))[0]
    tag = _file_tag(episode_path)
    return os.path.join(
      self.root, encoder_fp[:20], suite, task, camera, f"{name}_{tag}_{image_size or 0}.npy"
    )

  def demo_features(
    self,
    embed_fn: Callable,
    encoder_fp: str,
    demo_root: str,
    suite: str,
    task: str,
    camera: str,
    episodes: Sequence[dict],
    *,
    image_size: int | None = None,
    batch_size: int = 64,
    progress: bool = False,
  ) -> np.ndarray:
    """Features f32[K, T, D] of the listed manifest ``episodes`` (``{"file": ...}``) of one camera."""
    from vipro_jax.data.demos import task_dir

    tdir = task_dir(demo_root, suite, task)
    feats = []
    for ep in episodes:
      path = os.path.join(tdir, ep["file"])
      if not os.path.exists(path):
        raise FileNotFoundError(f"{suite}/{task}: demo episode {path} is missing")
      cpath = (
        self.entry_path(encoder_fp, suite, task, camera, path, image_size) if self.root else None
      )
      if cpath and os.path.exists(cpath):
        try:
          feats.append(np.load(cpath))
          self.hits += 1
          continue
        except (OSError, ValueError):
          pass  # a corrupt entry is recomputed below
      with np.load(path) as z:
        key = f"pixels_{camera}"
        if key not in z.files:
          raise ValueError(f"{path} has no {key} (camera {camera!r}); keys: {sorted(z.files)}")
        frames = z[key]
      f = embed_frames(
        embed_fn, frames, batch_size, progress=progress, desc=f"embed {task}/{camera}/{ep['file']}"
      )
      self.misses += 1
      if cpath:
        atomic_io.write_with(cpath, lambda t, a=f: np.save(t, a))
      feats.append(f)
    lengths = {len(f) for f in feats}
    if len(lengths) != 1:
      raise ValueError(f"{suite}/{task}: demo episodes differ in length {sorted(lengths)}")
    return np.stack(feats)
