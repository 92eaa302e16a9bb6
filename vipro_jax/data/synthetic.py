"""Generated data for tiny runs and tests (coloured shapes moving over a smooth background): no
files, batches in the layouts of `vipro_jax.data`, deterministic in (seed, step, process).
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

NUM_CLASSES = 6


def _canvas(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
  yy, xx = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size), indexing="ij")
  base = rng.uniform(40, 120, (n, 1, 1, 3))
  tilt = rng.uniform(-40, 40, (n, 1, 1, 3))
  return base + tilt * (xx[None, :, :, None] * 0.6 + yy[None, :, :, None] * 0.4)


_COLOURS = np.array(
  [[230, 60, 50], [50, 200, 80], [60, 90, 230], [230, 210, 50], [200, 60, 210], [240, 240, 240]],
  np.float64,
)


def _draw(img: np.ndarray, label: int, cx: float, cy: float, r: float) -> None:
  size = img.shape[0]
  yy, xx = np.mgrid[0:size, 0:size]
  dx, dy = xx - cx, yy - cy
  shape = label % 3
  if shape == 0:
    m = (np.abs(dx) < r) & (np.abs(dy) < r)
  elif shape == 1:
    m = dx**2 + dy**2 < r**2
  else:
    m = ((np.abs(dx) < r / 3) & (np.abs(dy) < r)) | ((np.abs(dy) < r / 3) & (np.abs(dx) < r))
  img[m] = _COLOURS[label % len(_COLOURS)]


def images(rng: np.random.Generator, n: int, size: int, num_classes: int = NUM_CLASSES):
  """Still images: one shape (square, disc or cross) and colour per class.

  Args:
    rng: numpy generator.
    n: images.
    size: side in pixels.
    num_classes: classes.

  Returns:
    ``(uint8[n, size, size, 3], label int32[n])``.
  """
  out = _canvas(rng, n, size)
  labels = rng.integers(0, num_classes, n).astype(np.int32)
  for i in range(n):
    r = rng.uniform(0.15, 0.3) * size
    cx, cy = rng.uniform(r, size - r, 2)
    _draw(out[i], int(labels[i]), cx, cy, r)
  return np.clip(out, 0, 255).astype(np.uint8), labels


def clips(
  rng: np.random.Generator, n: int, num_frames: int, size: int, num_classes: int = NUM_CLASSES
):
  """Shapes moving along a straight line, so frame order is recoverable from the image alone.

  Args:
    rng: numpy generator.
    n: clips.
    num_frames: T.
    size: side in pixels.
    num_classes: classes.

  Returns:
    ``(uint8[n, T, size, size, 3] in temporal order, label int32[n])``.
  """
  bg = _canvas(rng, n, size)
  labels = rng.integers(0, num_classes, n).astype(np.int32)
  out = np.repeat(bg[:, None], num_frames, axis=1)
  for i in range(n):
    r = rng.uniform(0.12, 0.2) * size
    start = rng.uniform(r, size - r, 2)
    # Always move left-to-right (with a random vertical drift) so that order is learnable.
    end = np.array([size - r, rng.uniform(r, size - r)])
    start[0] = r
    for t in range(num_frames):
      a = t / max(num_frames - 1, 1)
      cx, cy = start * (1 - a) + end * a
      _draw(out[i, t], int(labels[i]), cx, cy, r)
  return np.clip(out, 0, 255).astype(np.uint8), labels


def batches(
  kind: str,
  batch_size: int,
  image_size: int,
  seed: int = 0,
  start_step: int = 0,
  process_index: int = 0,
  num_frames: int = 3,
  num_classes: int = NUM_CLASSES,
  lang_dim: int = 16,
) -> Iterator[dict]:
  """Endless deterministic batches; batch ``s`` depends only on (seed, s, process_index), so a
  resumed run sees exactly the batches an uninterrupted one would.

  Args:
    kind: ``"frames"`` (``{"image", "label"}``), ``"clips"`` (``{"frames", "order",
      "pseudo_label"}``) or ``"r3m"`` (``{"frames", "lang", "label"}``).
    batch_size: B.
    image_size: side in pixels.
    seed: data seed.
    start_step: first batch index.
    process_index: this process (multi-host).
    num_frames: frames per clip.
    num_classes: classes.
    lang_dim: width of the fake narration embedding.

  Returns:
    An iterator of batch dicts.
  """
  if kind not in ("frames", "clips", "r3m"):
    raise ValueError(f"synthetic data kind must be frames|clips|r3m, got {kind!r}")
  step = start_step
  lang_table = (
    np.random.default_rng(seed + 7).standard_normal((num_classes, lang_dim)).astype(np.float32)
  )
  while True:
    rng = np.random.default_rng([seed, step, process_index])
    if kind == "frames":
      x, y = images(rng, batch_size, image_size, num_classes)
      yield {"image": x, "label": y}
    elif kind == "clips":
      x, y = clips(rng, batch_size, num_frames, image_size, num_classes)
      order = np.stack([rng.permutation(num_frames) for _ in range(batch_size)]).astype(np.int32)
      shuffled = np.take_along_axis(x, order[:, :, None, None, None], axis=1)
      yield {"frames": shuffled, "order": order, "pseudo_label": y}
    else:
      x, y = clips(rng, batch_size, num_frames, image_size, num_classes)
      yield {"frames": x, "lang": lang_table[y], "label": y}
    step += 1
