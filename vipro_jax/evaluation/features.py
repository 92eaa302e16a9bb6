"""Frozen-encoder features: `embed_frames` (uint8[T, H, W, 3] -> f32[T, D]), a per-episode cache for
demonstration frames (`FeatureCache`), and one ordered pass over a record set (`extract_features`).
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Callable, Sequence

import jax
import numpy as np

from vipro_jax import atomic_io, deploy


def embed_frames(
  embed_fn: Callable,
  frames: np.ndarray,
  batch_size: int = 64,
  progress: bool = False,
  desc: str = "embed",
) -> np.ndarray:
  """Embeds frames in fixed-size batches (the last one padded: one compilation per shape).

  Args:
    embed_fn: the frozen embedder (`vipro_jax.deploy.frozen_embed_fn`; inference mode).
    frames: uint8[T, H, W, 3].
    batch_size: frames per call.
    progress: show a progress bar.
    desc: its label.

  Returns:
    f32[T, D].
  """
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
  """sha256 hex of (spec, preprocess, parameter bytes), so a changed checkpoint at the same path
  never reuses stale features.

  Args:
    spec: the encoder spec.
    variables: its variables.
    preprocess: its `Preprocess`.

  Returns:
    The hex digest.
  """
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
  """Per-episode feature store under ``root``; ``root=None``: no disk.

  Keyed by demonstration episode (encoder fingerprint, suite, task, camera, episode file name +
  size + mtime, image size), so the 5-, 10- and 25-demo sets of a task share their common
  episodes; each entry is written atomically and reused by later cells, runs and shards.
  """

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
    """Where one episode's features live under ``root``.

    Args:
      encoder_fp: `encoder_fingerprint`.
      suite, task, camera: the demo set.
      episode_path: the episode file (its name, size and mtime enter the key).
      image_size: render size.

    Returns:
      The ``.npy`` path.
    """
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
    """Features of the listed manifest ``episodes`` of one camera, cached per episode.

    Args:
      embed_fn: the frozen embedder (`embed_frames`).
      encoder_fp: `encoder_fingerprint`.
      demo_root: the demos root.
      suite, task, camera: the demo set.
      episodes: manifest entries (``{"file": ...}``).
      image_size: render size.
      batch_size: frames per embedding call.
      progress: show a progress bar.

    Returns:
      f32[K, T, D].
    """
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


DTYPES = ("float32", "bfloat16")


def _check_data_dir(data_dir: str):
  from vipro_jax.data.loaders import DatasetIndex

  if not data_dir:
    raise ValueError("--data is required (an EgoNet or image-folder build directory)")
  if not os.path.isdir(data_dir):
    raise FileNotFoundError(f"--data={data_dir!r}: no such directory")
  try:
    return DatasetIndex(data_dir)
  except FileNotFoundError as e:
    raise FileNotFoundError(
      f"--data={data_dir!r} is not a record build (data_prep.build_egonet / "
      f"build_imagefolder write a manifest there): {e}"
    ) from e


def extract_features(
  encoder: str,
  data_dir: str,
  output: str,
  *,
  batch_size: int = 64,
  dtype: str = "float32",
  image_size: int = 0,
  allow_torchscript: bool = False,
  num_workers: int = 0,
  seed: int = 0,
  progress: bool = True,
  forward: str = "deployed",
) -> dict[str, Any]:
  """Embeds every stored frame of a record set with a frozen encoder, in dataset order.

  One ordered pass (record r, frame f at flat index ``r * F + f``) of ``frame_loader``: each
  frame's shorter side resized to the encoder's ``resize_size``, the centre square taken, then
  the encoder's centre crop and normalisation (the protocol's resize-256 / centre-crop-224
  transform scaled to the checkpoint). The last, smaller batch is padded (one compile).

  Args:
    encoder: any ``vipro_jax.convert.load_encoder`` spec.
    data_dir: an EgoNet or image-folder build.
    output: the ``.npz`` to write (atomically): ``record_ids`` str[N], ``frame_index`` int32[N],
      ``features`` f32[N, D], ``labels`` int32[N] (image folders only) and ``meta`` (JSON: spec,
      data dir, preprocess, num_features, dtype, count).
    batch_size: frames per forward.
    dtype: compute dtype, one of ``DTYPES``.
    image_size: encoder input size option (ViT: resampled positions); 0 = native.
    allow_torchscript: allow TorchScript checkpoints (they execute code).
    num_workers: grain decode processes (0 = in this thread).
    seed: seed of a ``scratch:ARCH`` initialisation.
    progress: show a progress bar.
    forward: ``"deployed"``: `vipro_jax.deploy.frozen_embed_fn` by the deployed policy's rule
      (BatchNorm folded for float32 ResNets; on a CPU XLA's kernels and Winograd 3x3s);
      ``"plain"``: the model's own forward (``meta["forward"]`` names the one that ran).

  Returns:
    The arrays written, and ``meta`` as a dict.

  Raises:
    ValueError: a bad spec, dtype, batch size or output name, or a directory that is not a build.
    FileNotFoundError: a missing data directory, before any compile.
  """
  import jax.numpy as jnp
  from tqdm import tqdm

  from vipro_jax.convert import load_encoder
  from vipro_jax.convert.spec import parse_spec
  from vipro_jax.data import frame_loader

  if batch_size < 1:
    raise ValueError(f"--batch_size must be >= 1, got {batch_size}")
  if dtype not in DTYPES:
    raise ValueError(f"--dtype={dtype!r}: expected one of {DTYPES}")
  if forward not in ("deployed", "plain"):
    raise ValueError(f"--forward={forward!r}: expected 'deployed' or 'plain'")
  if not output.endswith(".npz"):
    raise ValueError(f"--output={output!r}: must end with .npz")
  parse_spec(encoder)  # a bad spec fails here, before the data is touched
  index = _check_data_dir(data_dir)
  out_dir = os.path.dirname(os.path.abspath(output))
  os.makedirs(out_dir, exist_ok=True)

  options: dict[str, Any] = {}
  if image_size:
    options["image_size"] = int(image_size)
  if dtype != "float32":
    options["dtype"] = jnp.bfloat16
  model, variables, pre = load_encoder(
    encoder, seed=seed, allow_torchscript=allow_torchscript, **options
  )
  choice = deploy.choose_forward(model) if forward == "deployed" else deploy.forward.PLAIN
  embed = deploy.frozen_embed_fn(model, variables, pre, choice)
  size = int(pre.resize_size)

  total = index.num_records * index.frames_per_record
  it = frame_loader(
    data_dir,
    batch_size,
    size,
    seed=0,
    resize_size=size,
    crop="center",
    num_epochs=1,
    shuffle=False,
    drop_remainder=False,
    with_ids=True,
    process_index=0,
    process_count=1,
    num_workers=num_workers,
  )
  ids, frames, feats, labels = [], [], [], []
  with tqdm(total=total, desc=f"features {encoder}", unit="frame", disable=not progress) as bar:
    for batch in it:
      x = batch["image"]
      n = x.shape[0]
      if n < batch_size:  # pad the last batch: one compiled shape
        x = np.concatenate([x, np.zeros((batch_size - n,) + x.shape[1:], x.dtype)])
      f = np.asarray(embed(x))[:n]
      if not np.all(np.isfinite(f)):
        raise FloatingPointError(
          f"{encoder}: non-finite features for records {list(batch['record_id'][:3])}..."
        )
      feats.append(f.astype(np.float32))
      ids.append(np.asarray(batch["record_id"]).astype(str))
      frames.append(np.asarray(batch["frame_index"], np.int32))
      if "label" in batch:
        labels.append(np.asarray(batch["label"], np.int32))
      bar.update(n)
  result = {
    "record_ids": np.concatenate(ids),
    "frame_index": np.concatenate(frames),
    "features": np.concatenate(feats),
  }
  if labels:
    result["labels"] = np.concatenate(labels)
  if len(result["features"]) != total:
    raise RuntimeError(
      f"{data_dir}: embedded {len(result['features'])} frames, the manifest counts {total}"
    )
  meta = {
    "encoder": encoder,
    "data_dir": os.path.abspath(data_dir),
    "kind": index.kind,
    "num_frames": total,
    "frames_per_record": index.frames_per_record,
    "num_features": int(result["features"].shape[1]),
    "dtype": dtype,
    "forward": choice.tag,
    "preprocess": pre.to_dict(),
  }
  with atomic_io.atomic_path(output) as tmp, open(tmp, "wb") as fh:
    np.savez(fh, **result, meta=np.asarray(json.dumps(meta)))
  result["meta"] = meta
  return result
