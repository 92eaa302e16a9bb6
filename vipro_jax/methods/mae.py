"""MAE pre-training of a ViT over single-image batches ``{"image": uint8[B, H, W, 3], optional
"image_hw": int32[B, 2]}``: `MAEMethod`, the training loop's method (exports the ViT encoder).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.mae import MAE, MAEDecoder, patchify, random_masking
from vipro_jax.train.state import TrainState


class MAEMethod(common.Method):
  """MAE with its settings bound (``config.mae``, ``config.data``, the shared ones).

  Args:
    config: the method config (`experiments/configs/mae.py`); ``model.arch`` a ViT.
  """

  def __init__(self, config):
    if not config.model.arch.startswith("vit"):
      raise ValueError(
        f"mae needs a ViT backbone (config.model.arch=vit_*), got {config.model.arch!r}"
      )
    super().__init__(config)
    m = config.mae
    enc = self.backbone
    if self.out_size % enc.patch_size:
      raise ValueError(
        f"config.aug.out_size={self.out_size} is not a multiple of the patch size {enc.patch_size}"
      )
    if not 0 < m.mask_ratio < 1:
      raise ValueError(f"config.mae.mask_ratio must be in (0, 1), got {m.mask_ratio}")
    self.mask_ratio, self.norm_pix = m.mask_ratio, m.norm_pix
    self.image_size = config.data.image_size
    decoder = MAEDecoder(
      num_patches=enc.num_patches,
      patch_size=enc.patch_size,
      embed_dim=m.decoder_dim,
      depth=m.decoder_depth,
      num_heads=m.decoder_heads,
      dtype=self.dtype,
    )
    self.net = MAE(enc, decoder)

  def validate(self, batch) -> None:
    """Checks a MAE batch: ``{"image": uint8[B, H, W, 3], optional "image_hw"}``.

    Args:
      batch: one host batch.

    Returns:
      None; raises ValueError naming the key and shape that do not match.
    """
    where = "mae batch"
    common.check_images(batch, "image", 4, self.image_size, where)
    common.check_image_hw(batch, "image", where)

  def init(self, rng, example_batch) -> TrainState:
    """A fresh MAE ``TrainState`` (params ``{"encoder", "decoder"}``).

    Args:
      rng: PRNG key of the initialisation.
      example_batch: a host batch (shapes only).

    Returns:
      The state, parameters initialised from ``rng``.
    """
    enc = self.backbone
    k_init, k_mask, k_state = jax.random.split(rng, 3)
    s = self.out_size
    keep, _, restore = random_masking(k_mask, 2, enc.num_patches, self.mask_ratio)
    variables = common.init_variables(
      self.net, k_init, jnp.zeros((2, s, s, 3), jnp.float32), keep, restore
    )
    return self.create_state(k_state, variables["params"], {})

  def train_step(self, state: TrainState, batch):
    """One MAE optimiser step on the masked-patch reconstruction loss.

    Augmentation: RandomResizedCrop (0.2, 1) over the whole frame + flip, ImageNet normalisation.
    Per-sample random masking (ratio 0.75); the target is the normalised crop patchified, with
    per-patch normalised pixels (norm_pix_loss); loss = MSE on the masked patches. AdamW (0.9,
    0.95), wd 0.05, lr = blr 1.5e-4 x batch / 256 with warm-up + cosine.

    Args:
      state: the train state.
      batch: the device batch (sharded on ``data``).

    Returns:
      ``(new state, {metric: scalar})``.
    """
    net, enc = self.net, self.backbone
    rng = state.step_rng()
    k_aug, k_mask = jax.random.split(rng)
    view = augment.ViewConfig(
      out_size=self.out_size,
      crop_scale=self.crop_scale,
      jitter_p=0.0,
      grayscale_p=0.0,
      blur_p=0.0,
      solarize_p=0.0,
      flip_p=0.5,
    )
    x = augment.augment_batch(k_aug, batch["image"], view, batch.get("image_hw"))
    b = x.shape[0]
    keep, mask, restore = random_masking(k_mask, b, enc.num_patches, self.mask_ratio)
    target = patchify(x, enc.patch_size)

    def loss_fn(params):
      pred = net.apply({"params": params}, x.astype(self.dtype), keep, restore)
      return losses.mae_loss(pred, target, mask, norm_pix=self.norm_pix)

    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    lr = self.schedule(state.step)
    state = state.apply_gradients(grads)
    return state, {"loss": loss, "lr": lr}

  def encoder(self, state: TrainState):
    """The export: the ViT encoder alone (class-token pooling).

    Args:
      state: the MAE train state.

    Returns:
      ``(arch, model_kwargs, {"params": params["encoder"], "batch_stats": {}})``.
    """
    return (
      self.arch,
      dict(self.model_kwargs),
      {"params": state.params["encoder"], "batch_stats": {}},
    )
