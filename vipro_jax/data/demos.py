"""Expert demonstrations on disk under ``DIR/<suite>/<task>/`` (``episode_<k>.npz`` + an atomically
rewritten ``manifest.json``): format, resumable writer and `load_demos`.
"""

from __future__ import annotations

import json
import os
import zlib
from typing import Any, Sequence

import numpy as np

from vipro_jax import atomic_io

MANIFEST = "manifest.json"
ARRAY_KEYS = ("proprio", "state", "actions", "rewards", "success")
_SEED_TAG = 0xDE305  # keeps demo seeds apart from evaluation-rollout seed streams


def episode_seed(seed: int, suite: str, task: str, attempt: int) -> int:
  """Deterministic start seed of attempt `attempt` of (suite, task) under `seed`.

  An attempt becomes a demo only if its episode succeeds, so the same seed yields the same demos
  regardless of batch size or interruptions.

  Args:
    seed: the demo-set seed.
    suite, task: the task.
    attempt: attempt index a = 0, 1, ...

  Returns:
    A uint32 seed (as int).
  """
  ss = np.random.SeedSequence(
    [int(seed), zlib.crc32(f"{suite}/{task}".encode()), int(attempt), _SEED_TAG]
  )
  return int(ss.generate_state(1, np.uint32)[0])


def task_dir(root: str, suite: str, task: str) -> str:
  """The demo directory of one (suite, task).

  Args:
    root: the demos root.
    suite: the suite.
    task: the task.

  Returns:
    ``root/suite/task``.
  """
  return os.path.join(root, suite, task)


def episode_file(k: int) -> str:
  """The file name of episode ``k``.

  Args:
    k: the episode index.

  Returns:
    ``episode_<k>.npz``.
  """
  return f"episode_{k}.npz"


def write_manifest(path: str, manifest: dict) -> None:
  """Atomically write a task's demo manifest.

  Args:
    path: the manifest file.
    manifest: the dict from :func:`new_manifest`.
  """
  atomic_io.write_json(path, manifest, indent=1)


def read_manifest(tdir: str) -> dict | None:
  """A task directory's manifest.

  Args:
    tdir: the task's demo directory.

  Returns:
    The manifest dict, or None when there is none yet.
  """
  p = os.path.join(tdir, MANIFEST)
  if not os.path.exists(p):
    return None
  with open(p) as f:
    return json.load(f)


def write_episode(path: str, episode: dict[str, np.ndarray], compress: bool = True) -> None:
  """Writes one episode npz atomically (np.savez_compressed by default).

  Args:
    path: the ``episode_<k>.npz`` file.
    episode: ``pixels_<camera>`` uint8[T, H, W, 3] (observation before action t; absent without
      pixels), ``proprio`` f32[T, P], ``state`` f32[T, S], ``actions`` f32[T, A], ``rewards``
      f32[T], ``success`` bool[T] (the per-step flag after action t); episodes imported from RLDS
      also hold ``is_first`` / ``is_last`` / ``is_terminal`` bool[T], ``discounts`` f32[T] and
      ``language`` (a 0-d str array) when the source has them.
    compress: use ``np.savez_compressed``.

  Returns:
    None.
  """

  def w(tmp):
    with open(tmp, "wb") as f:
      (np.savez_compressed if compress else np.savez)(f, **episode)

  atomic_io.write_with(path, w)


def new_manifest(
  suite: str,
  task: str,
  seed: int,
  num_demos: int,
  cameras: Sequence[str],
  image_size: int,
  pixels: bool,
  horizon: int,
) -> dict[str, Any]:
  """The manifest of a demo set about to be recorded (no episodes yet).

  Args:
    suite: the suite.
    task: the task.
    seed: the demo seed.
    num_demos: episodes planned.
    cameras: cameras rendered.
    image_size: rendered image size.
    pixels: whether episodes store pixels.
    horizon: steps per episode.

  Returns:
    The manifest dict.
  """
  return {
    "suite": suite,
    "task": task,
    "seed": int(seed),
    "num_demos": int(num_demos),
    "attempts": 0,
    "failures": 0,
    "failed_seeds": [],
    "cameras": list(cameras),
    "image_size": int(image_size),
    "pixels": bool(pixels),
    "horizon": int(horizon),
    "complete": False,
    "episodes": [],
  }


def check_resume(manifest: dict, **expected) -> None:
  """Raises ValueError when an existing manifest was written with different settings.

  Args:
    manifest: the manifest on disk.
    **expected: manifest keys and the values this run uses.

  Returns:
    None.
  """
  for k, v in expected.items():
    have = manifest.get(k)
    if isinstance(v, (list, tuple)):
      have, v = list(have or []), list(v)
    if have != v:
      raise ValueError(
        f"demos in this directory were made with {k}={have!r}, not {v!r}: use "
        "another --output_dir or the same settings to resume"
      )


def load_demos(
  root: str,
  suite: str,
  task: str,
  cameras: Sequence[str] = (),
  num_demos: int | None = None,
  load_pixels: bool = True,
  pad: bool = False,
) -> dict[str, Any]:
  """Loads the first `num_demos` demos of (suite, task) from `root`, stacked over episodes.

  Episodes of unequal length (imported real demonstrations) are an error unless ``pad=True``:
  then every per-step array is zero-padded (False for ``success``) at the end to the longest
  episode, T = max(lengths), and ``lengths`` gives each episode's true length.

  Args:
    root: the demos root.
    suite, task: the task.
    cameras: cameras whose pixels to load.
    num_demos: K (default every demo).
    load_pixels: load pixels at all.
    pad: pad unequal episodes to the longest instead of raising.

  Returns:
    {"pixels": {camera: uint8[K, T, H, W, 3]} (only the requested cameras), "proprio":
  f32[K, T, P], "state": f32[K, T, S], "actions": f32[K, T, A], "rewards": f32[K, T], "success":
  bool[K, T], "seeds": int64[K] (-1 for imported episodes), "lengths": int32[K], "manifest": dict}.
  Raises FileNotFoundError when there are no demos, ValueError when fewer than `num_demos` exist,
  a camera is missing, or (without `pad`) episode lengths differ.
  """
  tdir = task_dir(root, suite, task)
  man = read_manifest(tdir)
  if man is None:
    raise FileNotFoundError(
      f"no demos for {suite}/{task}: {os.path.join(tdir, MANIFEST)} "
      "missing (make them with `python -m data_prep.make_demos`)"
    )
  eps = man["episodes"]
  k = len(eps) if num_demos is None else int(num_demos)
  if k < 1 or len(eps) < k:
    raise ValueError(
      f"{suite}/{task}: asked for {k} demos, {tdir} has {len(eps)} "
      f"(of {man['num_demos']} requested when made)"
    )
  cameras = [cameras] if isinstance(cameras, str) else list(cameras)
  if cameras and load_pixels:
    if not man.get("pixels", True):
      raise ValueError(
        f"{suite}/{task}: demos in {tdir} were made with --no_pixels; "
        f"camera(s) {cameras} unavailable"
      )
    missing = [c for c in cameras if c not in man["cameras"]]
    if missing:
      raise ValueError(
        f"{suite}/{task}: camera(s) {missing} not in the demos of {tdir}; "
        f"available: {man['cameras']}"
      )
  out: dict[str, list] = {key: [] for key in ARRAY_KEYS}
  pix: dict[str, list] = {c: [] for c in cameras} if load_pixels else {}
  for e in eps[:k]:
    path = os.path.join(tdir, e["file"])
    if not os.path.exists(path):
      raise FileNotFoundError(f"{suite}/{task}: manifest lists {path}, which is missing")
    with np.load(path) as z:
      for key in ARRAY_KEYS:
        out[key].append(z[key])
      for c in pix:
        name = f"pixels_{c}"
        if name not in z.files:
          raise ValueError(f"{path} has no {name}; keys: {sorted(z.files)}")
        pix[c].append(z[name])
  lengths = np.array([len(a) for a in out["actions"]], np.int32)
  if np.any(lengths != lengths[0]):
    if not pad:
      raise ValueError(
        f"{suite}/{task}: episodes have different lengths {sorted(set(lengths.tolist()))} "
        "(load_demos(..., pad=True) pads them to the longest and returns their lengths)"
      )
    out = {key: _pad_to(v, int(lengths.max())) for key, v in out.items()}
    pix = {c: _pad_to(v, int(lengths.max())) for c, v in pix.items()}
  res: dict[str, Any] = {key: np.stack(v) for key, v in out.items()}
  res["pixels"] = {c: np.stack(v) for c, v in pix.items()}
  res["seeds"] = np.array([e.get("seed", -1) for e in eps[:k]], np.int64)
  res["lengths"] = lengths
  res["manifest"] = man
  return res


def _pad_to(arrays: list[np.ndarray], t: int) -> list[np.ndarray]:
  """Each [T_i, ...] array zero-padded at the end of axis 0 to length `t`."""
  out = []
  for a in arrays:
    p = np.zeros((t - len(a),) + a.shape[1:], a.dtype)
    out.append(np.concatenate([a, p]))
  return out
