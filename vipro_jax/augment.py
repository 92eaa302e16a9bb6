"""Per-example image augmentations on device, driven by explicit PRNG keys: each op maps
``(key, float32 [H, W, 3] in [0, 1])`` to an image of the same kind (same key, same output);
`augment_batch`, `mocov3_two_views` and `clip_crop_flip` vmap them over split keys.
"""

from __future__ import annotations

import dataclasses
import math

import dm_pix as pix
import jax
import jax.numpy as jnp

from vipro_jax.models.preprocess import IMAGENET_MEAN, IMAGENET_STD


# ------------------------------------------------------------------------------------------ crops
def _check_range(name: str, r) -> tuple[float, float]:
  lo, hi = float(r[0]), float(r[1])
  if not 0.0 < lo <= hi:
    raise ValueError(
      f"random_resized_crop_box: {name}={tuple(r)} must be (min, max) with 0 < min <= max"
    )
  return lo, hi


def random_resized_crop_box(
  key: jax.Array,
  height,
  width,
  scale=(0.08, 1.0),
  ratio=(3 / 4, 4 / 3),
  attempts: int = 10,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """torchvision `RandomResizedCrop.get_params` over a `height` x `width` frame.

  Up to `attempts` candidates: area = U(scale) x height x width, aspect w/h = exp(U(log ratio)),
  w = round(sqrt(area x aspect)), h = round(sqrt(area / aspect)) (round half to even, as Python's
  `round`); the first candidate with 0 < w <= width and 0 < h <= height wins, at
  top ~ U{0..height-h}, left ~ U{0..width-w}. If none fits: the centre crop of the whole frame with its aspect clamped to
  `ratio`. The candidates are drawn at once (no data-dependent loop), so it jits and vmaps.

  Args:
    key: PRNG key.
    height, width: frame size, Python ints or traced int scalars (e.g. the true size of a padded
      frame).
    scale: (min, max) fraction of the frame area.
    ratio: (min, max) aspect ratio w / h.
    attempts: candidates before the fallback (torchvision: 10).

  Returns:
    (top, left, crop_h, crop_w), int32 scalars.
  """
  s_lo, s_hi = _check_range("scale", scale)
  r_lo, r_hi = _check_range("ratio", ratio)
  k_area, k_ratio, k_top, k_left = jax.random.split(key, 4)
  hf = jnp.asarray(height, jnp.float32)
  wf = jnp.asarray(width, jnp.float32)
  target = hf * wf * jax.random.uniform(k_area, (attempts,), minval=s_lo, maxval=s_hi)
  aspect = jnp.exp(
    jax.random.uniform(k_ratio, (attempts,), minval=math.log(r_lo), maxval=math.log(r_hi))
  )
  w = jnp.round(jnp.sqrt(target * aspect))
  h = jnp.round(jnp.sqrt(target / aspect))
  ok = (w > 0) & (h > 0) & (w <= wf) & (h <= hf)
  first = jnp.argmax(ok)
  h_i = h[first].astype(jnp.int32)
  w_i = w[first].astype(jnp.int32)
  hi_ = jnp.asarray(height, jnp.int32)
  wi_ = jnp.asarray(width, jnp.int32)
  top = jax.random.randint(k_top, (), 0, hi_ - h_i + 1, dtype=jnp.int32)
  left = jax.random.randint(k_left, (), 0, wi_ - w_i + 1, dtype=jnp.int32)
  # Fallback: centre crop, aspect clamped to the ratio range (torchvision's branches).
  in_ratio = wf / hf
  narrow, wide = in_ratio < r_lo, in_ratio > r_hi
  fh = jnp.where(narrow, jnp.round(wf / r_lo), hf).astype(jnp.int32)
  fw = jnp.where(wide, jnp.round(hf * r_hi), wf).astype(jnp.int32)
  ftop, fleft = (hi_ - fh) // 2, (wi_ - fw) // 2
  any_ok = jnp.any(ok)
  return (
    jnp.where(any_ok, top, ftop),
    jnp.where(any_ok, left, fleft),
    jnp.where(any_ok, h_i, fh),
    jnp.where(any_ok, w_i, fw),
  )


def sample_crop_box(
  key: jax.Array,
  height,
  width,
  scale=(0.08, 1.0),
  ratio=(3 / 4, 4 / 3),
  attempts: int = 10,
) -> jax.Array:
  """`random_resized_crop_box` as one array for `crop_and_resize`.

  Args:
    key, height, width, scale, ratio, attempts: as `random_resized_crop_box`.

  Returns:
    float32[4] (top, left, h, w).
  """
  box = random_resized_crop_box(key, height, width, scale, ratio, attempts)
  return jnp.stack(box).astype(jnp.float32)


def crop_and_resize(
  image: jax.Array, box: jax.Array, out_size: int | tuple[int, int], antialias: bool = True
) -> jax.Array:
  """Crop `box` = (top, left, h, w) of image [H, W, C] and resize it to `out_size` (bilinear).

  One `jax.image.scale_and_translate` call (static output shape, traced box), which maps input
  coordinate y to y * s + t with s = out / h, t = -top * s. When downscaling, the antialiasing
  kernel of the border output pixels also sees the input pixels just outside the box (torchvision
  crops first, so there those pixels are clamped instead): a one-pixel border difference.

  Args:
    image: [H, W, C].
    box: float[4] (top, left, h, w), may be traced.
    out_size: output side, or (height, width).
    antialias: antialias when downscaling.

  Returns:
    float32 [out_h, out_w, C].
  """
  oh, ow = (out_size, out_size) if isinstance(out_size, int) else out_size
  top, left, h, w = box[0], box[1], box[2], box[3]
  scale = jnp.stack([oh / h, ow / w])
  translation = jnp.stack([-top * oh / h, -left * ow / w])
  out = jax.image.scale_and_translate(
    image.astype(jnp.float32),
    (oh, ow, image.shape[-1]),
    (0, 1),
    scale,
    translation,
    method="linear",
    antialias=antialias,
  )
  return out


def random_resized_crop(
  key: jax.Array,
  image: jax.Array,
  out_size: int,
  scale=(0.08, 1.0),
  ratio=(3 / 4, 4 / 3),
  hw=None,
) -> jax.Array:
  """torchvision `RandomResizedCrop(out_size, scale, ratio)` for one image.

  Args:
    key: PRNG key.
    image: [H, W, C].
    out_size: output side.
    scale: (min, max) fraction of the frame area.
    ratio: (min, max) aspect ratio w / h.
    hw: int[2] (may be traced), the true size of a frame padded at the bottom / right to [H, W]
      (the loaders' ``image_hw``); the box is drawn inside it, so padding is only seen by the
      resampler's border taps. None: the whole array.

  Returns:
    float32 [out_size, out_size, C].
  """
  h, w = _frame_hw(image, hw)
  box = sample_crop_box(key, h, w, scale, ratio)
  return crop_and_resize(image, box, out_size)


def _frame_hw(image: jax.Array, hw):
  if hw is None:
    return image.shape[0], image.shape[1]
  hw = jnp.asarray(hw)
  return hw[0], hw[1]


# ------------------------------------------------------------------------------------ photometric
def adjust_brightness(image: jax.Array, factor: jax.Array) -> jax.Array:
  """torchvision brightness: image * factor (dm-pix's `adjust_brightness` is additive).

  Args:
    image: float image.
    factor: scalar multiplier.

  Returns:
    ``image * factor`` (not clipped).
  """
  return image * factor


def color_jitter(
  key: jax.Array,
  image: jax.Array,
  brightness: float = 0.4,
  contrast: float = 0.4,
  saturation: float = 0.2,
  hue: float = 0.1,
) -> jax.Array:
  """torchvision `ColorJitter(brightness, contrast, saturation, hue)` with ops in random order.

  Factors are uniform in [max(0, 1 - b), 1 + b] (likewise contrast, saturation), the hue shift
  uniform in [-h, h] (fraction of the hue circle). Contrast and saturation use dm-pix's TF-style
  definitions (contrast around the per-channel mean, saturation in HSV space), which differ
  slightly from torchvision's grayscale blends.

  Args:
    key: PRNG key.
    image: float32 [H, W, 3] in [0, 1].
    brightness, contrast, saturation, hue: jitter strengths.

  Returns:
    The jittered image, clipped to [0, 1] after each op.
  """
  k_perm, k_b, k_c, k_s, k_h = jax.random.split(key, 5)
  fb = jax.random.uniform(k_b, minval=max(0.0, 1 - brightness), maxval=1 + brightness)
  fc = jax.random.uniform(k_c, minval=max(0.0, 1 - contrast), maxval=1 + contrast)
  fs = jax.random.uniform(k_s, minval=max(0.0, 1 - saturation), maxval=1 + saturation)
  dh = jax.random.uniform(k_h, minval=-hue, maxval=hue)
  ops = [
    lambda x: adjust_brightness(x, fb),
    lambda x: pix.adjust_contrast(x, fc),
    lambda x: pix.adjust_saturation(x, fs),
    lambda x: pix.adjust_hue(x, dh),
  ]
  order = jax.random.permutation(k_perm, 4)
  x = image
  for i in range(4):
    x = jnp.clip(jax.lax.switch(order[i], ops, x), 0.0, 1.0)
  return x


def to_grayscale(image: jax.Array) -> jax.Array:
  """Luma 0.2989 R + 0.587 G + 0.114 B (as torchvision / TF), as torchvision's `RandomGrayscale`.

  Args:
    image: [H, W, 3].

  Returns:
    The luma replicated over 3 channels, same shape.
  """
  return jnp.broadcast_to(pix.rgb_to_grayscale(image, keep_dims=True), image.shape)


def gaussian_blur(
  key: jax.Array, image: jax.Array, sigma=(0.1, 2.0), kernel_size: int | None = None
) -> jax.Array:
  """Gaussian blur with sigma ~ U(sigma) pixels (MoCo-v3 / SimCLR `GaussianBlur([.1, 2.])`).

  kernel_size defaults to the odd size covering +-3 sigma_max (13 for sigma_max = 2); borders are
  reflect-padded (as torchvision's `gaussian_blur`), so a constant image stays constant.

  Args:
    key: PRNG key.
    image: [H, W, C].
    sigma: (min, max) of the blur sigma in pixels.
    kernel_size: odd kernel side (None: covers +-3 sigma_max).

  Returns:
    The blurred image, same shape.
  """
  s = jax.random.uniform(key, minval=sigma[0], maxval=sigma[1])
  if kernel_size is None:
    kernel_size = 2 * math.ceil(3 * sigma[1]) + 1
  # Reflect-pad then blur VALID: dm-pix's SAME padding is zeros, which darkens the borders.
  r = int(kernel_size / 2)
  padded = jnp.pad(image, ((r, r), (r, r), (0, 0)), mode="reflect")
  return pix.gaussian_blur(padded, s, kernel_size, padding="VALID")


def solarize(image: jax.Array, threshold: float = 0.5) -> jax.Array:
  """Invert pixels >= threshold (torchvision `RandomSolarize(threshold=128)` on [0, 1] images).

  Args:
    image: float image in [0, 1].
    threshold: pixels at or above it become ``1 - x``.

  Returns:
    The solarised image.
  """
  return pix.solarize(image, threshold)


def apply_with_probability(key: jax.Array, p: float, fn, image: jax.Array) -> jax.Array:
  """fn(image) with probability p, else image.

  Args:
    key: PRNG key.
    p: probability; Python 0 / 1 are resolved statically, a traced scalar is also accepted.
    fn: image -> image of the same shape.
    image: the input.

  Returns:
    ``fn(image)`` or ``image``.
  """
  if isinstance(p, (int, float)):
    if p <= 0.0:
      return image
    if p >= 1.0:
      return fn(image)
  return jnp.where(jax.random.uniform(key) < p, fn(image), image)


def random_flip(key: jax.Array, image: jax.Array, p: float = 0.5) -> jax.Array:
  """Horizontal flip with probability p (dm-pix).

  Args:
    key: PRNG key.
    image: [H, W, C].
    p: flip probability.

  Returns:
    The (possibly) flipped image.
  """
  return pix.random_flip_left_right(key, image, probability=p)


def normalize(image: jax.Array, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> jax.Array:
  """Per-channel standardisation (ImageNet statistics by default).

  Args:
    image: [..., 3] in [0, 1].
    mean, std: per-channel statistics.

  Returns:
    ``(image - mean) / std``.
  """
  return (image - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


# ----------------------------------------------------------------------------------------- recipes
@dataclasses.dataclass(frozen=True)
class ViewConfig:
  """One augmented view. Probabilities 0 switch an op off at trace time."""

  out_size: int = 224
  crop_scale: tuple[float, float] = (0.2, 1.0)
  crop_ratio: tuple[float, float] = (3 / 4, 4 / 3)
  jitter: tuple[float, float, float, float] = (0.4, 0.4, 0.2, 0.1)
  jitter_p: float = 0.8
  grayscale_p: float = 0.2
  blur_p: float = 0.0
  blur_sigma: tuple[float, float] = (0.1, 2.0)  # pixels at out_size 224, scaled with out_size
  solarize_p: float = 0.0
  flip_p: float = 0.5
  normalize: bool = True


def mocov3_view_configs(
  out_size: int = 224, crop_scale=(0.2, 1.0)
) -> tuple[ViewConfig, ViewConfig]:
  """MoCo-v3's asymmetric pair (docs/pretraining.md): blur p 1.0 / 0.1, solarise p 0 / 0.2.

  Args:
    out_size: view side.
    crop_scale: RandomResizedCrop area range.

  Returns:
    ``(view1, view2)`` `ViewConfig`s.
  """
  v1 = ViewConfig(out_size=out_size, crop_scale=tuple(crop_scale), blur_p=1.0, solarize_p=0.0)
  v2 = ViewConfig(out_size=out_size, crop_scale=tuple(crop_scale), blur_p=0.1, solarize_p=0.2)
  return v1, v2


def to_unit_float(image: jax.Array) -> jax.Array:
  """uint8 [0, 255] -> float32 [0, 1]; float inputs are assumed already in [0, 1].

  Args:
    image: uint8 or float array.

  Returns:
    float32, same shape.
  """
  if image.dtype == jnp.uint8:
    return image.astype(jnp.float32) / 255.0
  return image.astype(jnp.float32)


def augment_view(
  key: jax.Array, image: jax.Array, cfg: ViewConfig, *, blur_p=None, solarize_p=None, hw=None
) -> jax.Array:
  """One augmented view: crop -> jitter -> grayscale -> blur -> solarise -> flip -> normalise.

  Args:
    key: PRNG key.
    image: uint8 or [0, 1] float [H, W, 3].
    cfg: the view's `ViewConfig` (blur sigma given at 224 px, scaled by ``out_size / 224``).
    blur_p, solarize_p: override the config's probabilities with (possibly traced) values, so
      views differing only in them vmap through one trace (`mocov3_two_views`).
    hw: int[2], the true size of a padded frame (`random_resized_crop`).

  Returns:
    float32 [out_size, out_size, 3] (normalised when ``cfg.normalize``).
  """
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"augment_view expects one [H, W, 3] image, got {image.shape}")
  blur_p = cfg.blur_p if blur_p is None else blur_p
  solarize_p = cfg.solarize_p if solarize_p is None else solarize_p
  k_crop, k_jit_p, k_jit, k_gray, k_blur_p, k_blur, k_sol, k_flip = jax.random.split(key, 8)
  x = to_unit_float(image)
  x = random_resized_crop(k_crop, x, cfg.out_size, cfg.crop_scale, cfg.crop_ratio, hw)
  x = jnp.clip(x, 0.0, 1.0)
  x = apply_with_probability(
    k_jit_p, cfg.jitter_p, lambda y: color_jitter(k_jit, y, *cfg.jitter), x
  )
  x = apply_with_probability(k_gray, cfg.grayscale_p, to_grayscale, x)
  # sigma is given in pixels of a 224-px view (MoCo-v3 / BYOL); scaled to the view's size.
  sig = tuple(float(s_) * cfg.out_size / 224.0 for s_ in cfg.blur_sigma)
  x = apply_with_probability(k_blur_p, blur_p, lambda y: gaussian_blur(k_blur, y, sig), x)
  x = apply_with_probability(k_sol, solarize_p, solarize, x)
  x = random_flip(k_flip, x, cfg.flip_p) if cfg.flip_p > 0 else x
  return normalize(x) if cfg.normalize else x


def augment_batch(key: jax.Array, images: jax.Array, cfg: ViewConfig, hw=None) -> jax.Array:
  """`augment_view` over a batch, one independent key per example.

  Args:
    key: PRNG key.
    images: [B, H, W, 3], uint8 or [0, 1] float.
    cfg: the `ViewConfig`.
    hw: optional int[B, 2], the true size of each padded frame; crops stay inside it.

  Returns:
    float32 [B, out_size, out_size, 3].
  """
  if images.ndim != 4:
    raise ValueError(f"augment_batch expects [B, H, W, 3] images, got {images.shape}")
  keys = jax.random.split(key, images.shape[0])
  if hw is None:
    return jax.vmap(lambda k, im: augment_view(k, im, cfg))(keys, images)
  _check_hw(hw, images.shape[0])
  return jax.vmap(lambda k, im, s: augment_view(k, im, cfg, hw=s))(keys, images, hw)


def _check_hw(hw, b: int) -> None:
  if tuple(jnp.shape(hw)) != (b, 2):
    raise ValueError(f"image sizes hw must be int[{b}, 2], got shape {tuple(jnp.shape(hw))}")


def mocov3_two_views(
  key: jax.Array, images_uint8: jax.Array, out_size: int = 224, crop_scale=(0.2, 1.0), hw=None
) -> tuple[jax.Array, jax.Array]:
  """MoCo-v3's two asymmetric views of a batch.

  Both views: RandomResizedCrop(crop_scale) -> ColorJitter(0.4, 0.4, 0.2, 0.1) p 0.8 ->
  grayscale p 0.2 -> blur (sigma in [0.1, 2] px at 224, scaled by out_size / 224) p 1.0 (view 1)
  / p 0.1 (view 2) -> solarise p 0 / 0.2 -> flip p 0.5 -> ImageNet normalisation.

  Args:
    key: PRNG key.
    images_uint8: uint8 [B, H, W, 3].
    out_size: view side.
    crop_scale: RandomResizedCrop area range.
    hw: optional int[B, 2], the true size of each padded frame.

  Returns:
    ``(view1, view2)``, each float32 [B, out_size, out_size, 3], normalised.
  """
  if images_uint8.ndim != 4 or images_uint8.shape[-1] != 3:
    raise ValueError(f"mocov3_two_views expects uint8 [B, H, W, 3], got {images_uint8.shape}")
  c1, c2 = mocov3_view_configs(out_size, crop_scale)
  base = dataclasses.replace(c1, blur_p=0.5, solarize_p=0.5)  # p's below are per view
  blur_p = jnp.array([c1.blur_p, c2.blur_p], jnp.float32)
  sol_p = jnp.array([c1.solarize_p, c2.solarize_p], jnp.float32)
  b = images_uint8.shape[0]
  keys = jax.random.split(key, 2 * b)
  keys = keys.reshape((2, b) + keys.shape[1:])  # [view, example] (raw or typed keys)
  if hw is not None:
    _check_hw(hw, b)
  sizes = jnp.broadcast_to(jnp.asarray(images_uint8.shape[1:3], jnp.int32), (b, 2))
  sizes = sizes if hw is None else jnp.asarray(hw, jnp.int32)

  def one_view(kv, bp, sp):
    return jax.vmap(
      lambda k, im, s: augment_view(
        k, im, base, blur_p=bp, solarize_p=sp, hw=None if hw is None else s
      )
    )(kv, images_uint8, sizes)

  views = jax.vmap(one_view)(keys, blur_p, sol_p)  # one trace for both views
  return views[0], views[1]


def clip_crop_flip(
  key: jax.Array,
  frames: jax.Array,
  out_size: int,
  crop_scale=(0.35, 1.0),
  flip_p: float = 0.5,
  normalize_output: bool = True,
  hw=None,
  crop_ratio=(3 / 4, 4 / 3),
) -> jax.Array:
  """One random resized crop + flip per clip, shared by its N frames (so the frames keep their
  relative motion, the signal of frame-order prediction).

  Args:
    key: PRNG key.
    frames: [B, N, H, W, 3], uint8 or [0, 1] float.
    out_size: output side.
    crop_scale, crop_ratio: RandomResizedCrop area and aspect ranges.
    flip_p: flip probability per clip.
    normalize_output: apply ImageNet normalisation.
    hw: optional int[B, 2], the true size of each clip's padded frames.

  Returns:
    float32 [B, N, out_size, out_size, 3].
  """
  if frames.ndim != 5:
    raise ValueError(f"clip_crop_flip expects [B, N, H, W, 3] frames, got {frames.shape}")
  b, n, h, w, _ = frames.shape
  if hw is None:
    sizes = jnp.broadcast_to(jnp.asarray([h, w], jnp.int32), (b, 2))
  else:
    _check_hw(hw, b)
    sizes = jnp.asarray(hw, jnp.int32)

  def one_clip(k, clip, size):
    k_crop, k_flip = jax.random.split(k)
    fh, fw = (h, w) if hw is None else (size[0], size[1])
    box = sample_crop_box(k_crop, fh, fw, crop_scale, crop_ratio)
    x = jax.vmap(lambda im: crop_and_resize(to_unit_float(im), box, out_size))(clip)
    x = jnp.clip(x, 0.0, 1.0)
    flip = jax.random.uniform(k_flip) < flip_p
    x = jnp.where(flip, x[:, :, ::-1, :], x)
    return normalize(x) if normalize_output else x

  return jax.vmap(one_clip)(jax.random.split(key, b), frames, sizes)
