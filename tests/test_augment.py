"""Augmentations: determinism by key, hand-computed geometry/photometry, recipe shapes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vipro_jax import augment as A
from vipro_jax.models import preprocess


@pytest.fixture(scope="module")
def images():
  return np.random.default_rng(0).integers(0, 256, (6, 40, 48, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def two_views_fn():
  return jax.jit(A.mocov3_two_views, static_argnums=(2,))


def test_two_views_deterministic_and_shaped(images, two_views_fn):
  v1, v2 = two_views_fn(jax.random.key(0), images, 32)
  assert v1.shape == v2.shape == (6, 32, 32, 3) and v1.dtype == jnp.float32
  w1, w2 = two_views_fn(jax.random.key(0), images, 32)
  np.testing.assert_array_equal(np.asarray(v1), np.asarray(w1))
  np.testing.assert_array_equal(np.asarray(v2), np.asarray(w2))
  u1, _ = two_views_fn(jax.random.key(1), images, 32)
  assert not np.allclose(np.asarray(u1), np.asarray(v1))
  # Examples get independent keys: identical inputs give different views.
  same = np.repeat(images[:1], 6, axis=0)
  s1, _ = two_views_fn(jax.random.key(0), same, 32)
  assert not np.allclose(np.asarray(s1[0]), np.asarray(s1[1]))
  # Values are ImageNet-normalised [0,1] images.
  lo = (0 - np.array(preprocess.IMAGENET_MEAN)) / np.array(preprocess.IMAGENET_STD)
  hi = (1 - np.array(preprocess.IMAGENET_MEAN)) / np.array(preprocess.IMAGENET_STD)
  assert np.all(np.asarray(v1) >= lo - 1e-4) and np.all(np.asarray(v1) <= hi + 1e-4)


def test_blur_probability_and_traced_override():
  # Full-image crop, no colour ops, no flip: only the blur differs. sigma (14, 14) at 224 px -> 2 px
  # at 32 px (sigma scales with the view size).
  cfg = A.ViewConfig(
    out_size=32,
    crop_scale=(1.0, 1.0),
    crop_ratio=(1.0, 1.0),
    jitter_p=0.0,
    grayscale_p=0.0,
    blur_p=1.0,
    blur_sigma=(14.0, 14.0),
    flip_p=0.0,
    normalize=False,
  )
  noise = np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8)
  fn = jax.jit(lambda k, im, bp: A.augment_view(k, im, cfg, blur_p=bp))
  key = jax.random.key(3)
  blurred = fn(key, noise, jnp.float32(1.0))
  sharp = fn(key, noise, jnp.float32(0.0))
  np.testing.assert_allclose(np.asarray(sharp), noise / 255.0, atol=1e-5)
  ref = A.pix.gaussian_blur(
    jnp.pad(noise / 255.0, ((6, 6), (6, 6), (0, 0)), mode="reflect"), 2.0, 13, padding="VALID"
  )
  np.testing.assert_allclose(np.asarray(blurred), np.asarray(ref), atol=1e-5)
  # The traced probability (used by mocov3_two_views) equals the static one.
  static = A.augment_view(key, noise, cfg)
  np.testing.assert_allclose(np.asarray(static), np.asarray(blurred), atol=1e-6)


def test_crop_box_obeys_scale_ratio_and_bounds():
  keys = jax.random.split(jax.random.key(0), 512)
  boxes = np.asarray(jax.vmap(lambda k: A.sample_crop_box(k, 40, 60, (0.2, 1.0)))(keys))
  top, left, h, w = boxes.T
  assert np.all(top >= 0) and np.all(left >= 0)
  assert np.all(top + h <= 40) and np.all(left + w <= 60)
  frac = h * w / (40 * 60)
  assert frac.min() >= 0.17 and frac.max() <= 1.0  # rounding of h, w allows a little slack
  asp = w / h
  assert asp.min() >= 3 / 4 * 0.85 and asp.max() <= 4 / 3 * 1.15
  assert len(np.unique(boxes, axis=0)) > 400


def test_crop_box_fallback_is_centre_crop():
  # Scale (2, 3) never fits: torchvision falls back to the centre crop, clamped to the ratio range.
  box = np.asarray(A.sample_crop_box(jax.random.key(0), 20, 60, (2.0, 3.0)))
  np.testing.assert_array_equal(
    box, [0, 16, 20, 27]
  )  # w = round(20 * 4/3) = 27, left = (60 - 27) // 2


def test_crop_and_resize_exact_slice_and_resize():
  img = np.random.default_rng(2).random((24, 32, 3)).astype(np.float32)
  out = A.crop_and_resize(img, jnp.array([4.0, 8.0, 16.0, 16.0]), 16)
  np.testing.assert_allclose(np.asarray(out), img[4:20, 8:24], atol=1e-5)
  down = A.crop_and_resize(img, jnp.array([4.0, 8.0, 16.0, 16.0]), 8)
  ref = jax.image.resize(img[4:20, 8:24], (8, 8, 3), "linear", antialias=True)
  # Interior pixels match a crop-then-resize; border pixels of the one-pass version also see the
  # real pixels just outside the box (a documented, harmless difference).
  np.testing.assert_allclose(np.asarray(down)[1:-1, 1:-1], np.asarray(ref)[1:-1, 1:-1], atol=1e-5)


def test_photometric_ops_hand_computed():
  x = jnp.full((4, 4, 3), 0.25).at[..., 0].set(0.75)
  np.testing.assert_allclose(A.adjust_brightness(x, 2.0), 2 * x)
  np.testing.assert_allclose(A.solarize(x), jnp.where(x >= 0.5, 1 - x, x), atol=1e-7)
  g = A.to_grayscale(x)
  np.testing.assert_allclose(g[..., 0], 0.2989 * 0.75 + 0.587 * 0.25 + 0.114 * 0.25, rtol=1e-5)
  assert g.shape == x.shape
  # Zero jitter strength is the identity, whatever the order.
  np.testing.assert_allclose(A.color_jitter(jax.random.key(0), x, 0.0, 0.0, 0.0, 0.0), x, atol=1e-5)
  # Jitter stays in range and changes the image.
  y = A.color_jitter(jax.random.key(1), x)
  assert float(y.min()) >= 0 and float(y.max()) <= 1 and not np.allclose(y, x)


def test_blur_keeps_constant_images_and_flip():
  c = jnp.full((16, 16, 3), 0.6)
  np.testing.assert_allclose(A.gaussian_blur(jax.random.key(0), c), c, atol=1e-5)
  img = jnp.arange(2 * 3 * 3, dtype=jnp.float32).reshape(2, 3, 3)
  np.testing.assert_array_equal(A.random_flip(jax.random.key(0), img, 1.0), img[:, ::-1])
  np.testing.assert_array_equal(A.random_flip(jax.random.key(0), img, 0.0), img)


def test_normalize_matches_preprocess():
  im = np.random.default_rng(3).integers(0, 256, (2, 4, 4, 3), dtype=np.uint8)
  np.testing.assert_allclose(A.normalize(A.to_unit_float(im)), preprocess.normalize(im), atol=1e-6)


def test_clip_crop_is_shared_across_frames():
  f = np.random.default_rng(4).integers(0, 256, (2, 1, 24, 24, 3), dtype=np.uint8)
  clip = np.repeat(f, 3, axis=1)  # three identical frames per clip
  out = np.asarray(A.clip_crop_flip(jax.random.key(0), clip, 16))
  assert out.shape == (2, 3, 16, 16, 3)
  np.testing.assert_allclose(out[:, 0], out[:, 2], atol=1e-6)


def test_bad_shapes_raise():
  with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
    A.mocov3_two_views(jax.random.key(0), np.zeros((4, 4, 3), np.uint8), 8)
  with pytest.raises(ValueError, match=r"\[B, N, H, W, 3\]"):
    A.clip_crop_flip(jax.random.key(0), np.zeros((2, 4, 4, 3), np.uint8), 8)


# ---------------------------------------------------------------- crop boxes vs torchvision's


def _torch_get_params(height, width, scale, ratio, gen):
  """torchvision `RandomResizedCrop.get_params`, transcribed (torchvision is not installed beside
  torch 2.13 here): 10 tries of (area, log-uniform aspect), then the clamped centre crop."""
  import torch

  area = height * width
  log_ratio = torch.log(torch.tensor(ratio))
  for _ in range(10):
    target_area = area * torch.empty(1).uniform_(scale[0], scale[1], generator=gen).item()
    aspect = math.exp(
      torch.empty(1).uniform_(float(log_ratio[0]), float(log_ratio[1]), generator=gen).item()
    )
    w = int(round(math.sqrt(target_area * aspect)))
    h = int(round(math.sqrt(target_area / aspect)))
    if 0 < w <= width and 0 < h <= height:
      i = int(torch.randint(0, height - h + 1, size=(1,), generator=gen).item())
      j = int(torch.randint(0, width - w + 1, size=(1,), generator=gen).item())
      return i, j, h, w
  in_ratio = float(width) / float(height)
  if in_ratio < min(ratio):
    w, h = width, int(round(width / min(ratio)))
  elif in_ratio > max(ratio):
    h, w = height, int(round(height * max(ratio)))
  else:
    w, h = width, height
  return (height - h) // 2, (width - w) // 2, h, w


def _stats(boxes, height, width):
  top, left, h, w = (np.asarray(b, np.float64) for b in boxes)
  return {
    "area": h * w / (height * width),
    "aspect": w / h,
    "top": top / np.maximum(height - h, 1),
    "left": left / np.maximum(width - w, 1),
  }


@pytest.mark.parametrize("scale", [(0.08, 1.0), (0.2, 1.0)])
def test_crop_box_distribution_matches_torchvision_on_a_16_9_frame(scale):
  import torch
  from scipy import stats

  height, width, n = 256, 455, 8000
  ratio = (3 / 4, 4 / 3)
  keys = jax.random.split(jax.random.key(11), n)
  fn = jax.jit(jax.vmap(lambda k: A.random_resized_crop_box(k, height, width, scale, ratio)))
  ours = [np.asarray(x) for x in fn(keys)]
  assert all(x.dtype == np.int32 for x in ours)
  top, left, h, w = ours
  assert np.all((top >= 0) & (left >= 0) & (top + h <= height) & (left + w <= width))
  gen = torch.Generator().manual_seed(0)
  ref = np.array([_torch_get_params(height, width, scale, ratio, gen) for _ in range(n)]).T
  a, b = _stats(ours, height, width), _stats(ref, height, width)
  for k in a:
    p = stats.ks_2samp(a[k], b[k]).pvalue
    assert p > 1e-3, f"{k}: KS p = {p:.2g} (ours q = {np.quantile(a[k], [0.1, 0.5, 0.9])}, " + (
      f"torchvision q = {np.quantile(b[k], [0.1, 0.5, 0.9])})"
    )
  # Whole frame: crops reach beyond a centre square and are wider than tall about half the time.
  assert (w > height).mean() > 0.05 and 0.35 < (w > h).mean() < 0.65
  np.testing.assert_allclose(np.quantile(a["area"], 0.5), np.quantile(b["area"], 0.5), atol=0.03)
  # The same test rejects the old pipeline: a box drawn inside a random 224 x 224 square of the
  # frame covers at most 43 % of it.
  sq = jax.jit(jax.vmap(lambda k: A.random_resized_crop_box(k, 224, 224, scale)))(keys)
  sq = [np.asarray(x) for x in sq]
  old_area = sq[2] * sq[3] / (height * width)
  assert stats.ks_2samp(old_area, b["area"]).pvalue < 1e-6


@pytest.mark.parametrize(
  "hw,scale", [((60, 20), (2.0, 3.0)), ((20, 60), (2.0, 3.0)), ((30, 36), (2.0, 3.0))]
)
def test_crop_box_fallback_branches_match_torchvision(hw, scale):
  import torch

  ratio = (3 / 4, 4 / 3)
  want = _torch_get_params(*hw, scale, ratio, torch.Generator().manual_seed(0))
  got = [int(x) for x in A.random_resized_crop_box(jax.random.key(0), *hw, scale, ratio)]
  assert got == list(want)
  traced = jax.jit(lambda k, h, w: A.random_resized_crop_box(k, h, w, scale, ratio))
  assert [int(x) for x in traced(jax.random.key(0), *hw)] == list(want)


def test_crop_box_traced_size_equals_static_and_stays_inside():
  keys = jax.random.split(jax.random.key(5), 256)
  static = jax.jit(jax.vmap(lambda k: A.random_resized_crop_box(k, 30, 50, (0.2, 1.0))))(keys)
  traced = jax.jit(jax.vmap(lambda k, s: A.random_resized_crop_box(k, s[0], s[1], (0.2, 1.0))))(
    keys, jnp.tile(jnp.array([[30, 50]], jnp.int32), (256, 1))
  )
  for a, b in zip(static, traced):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  top, left, h, w = (np.asarray(x) for x in traced)
  assert np.all((top + h <= 30) & (left + w <= 50) & (h > 0) & (w > 0))
  with pytest.raises(ValueError, match="scale"):
    A.random_resized_crop_box(jax.random.key(0), 8, 8, (1.0, 0.5))


def test_padded_frames_crop_like_the_unpadded_frame():
  # A 24 x 40 frame edge-padded to 32 x 64 (as the loaders do), with its true size: the same key
  # gives the same box, and the crops agree (border taps of the resampler see the edge copies).
  rng = np.random.default_rng(7)
  frames = rng.integers(0, 256, (4, 24, 40, 3), dtype=np.uint8)
  padded = np.pad(frames, ((0, 0), (0, 8), (0, 24), (0, 0)), mode="edge")
  hw = np.tile(np.array([[24, 40]], np.int32), (4, 1))
  cfg = A.ViewConfig(out_size=16, jitter_p=0.0, grayscale_p=0.0, flip_p=0.0, normalize=False)
  key = jax.random.key(2)
  want = np.asarray(A.augment_batch(key, frames, cfg))
  got = np.asarray(jax.jit(lambda k, x, s: A.augment_batch(k, x, cfg, s))(key, padded, hw))
  np.testing.assert_allclose(got[:, 2:-2, 2:-2], want[:, 2:-2, 2:-2], atol=1e-5)
  assert np.abs(got - want).mean() < 0.01
  # One crop per clip: two identical padded frames stay identical.
  clips = np.stack([padded, padded], axis=1)
  out = np.asarray(jax.jit(lambda k, x, s: A.clip_crop_flip(k, x, 16, hw=s))(key, clips, hw))
  assert out.shape == (4, 2, 16, 16, 3)
  np.testing.assert_array_equal(out[:, 0], out[:, 1])
  with pytest.raises(ValueError, match=r"int\[4, 2\]"):
    A.augment_batch(key, padded, cfg, hw[:3])
