"""MAE pre-training of a ViT over single-image batches ``{"image": uint8[B, H, W, 3], optional
"image_hw": int32[B, 2]}``; implements the training-loop method contract (exports the ViT encoder).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.mae import MAE, MAEDecoder, patchify, random_masking
from vipro_jax.train.state import ApplyFn, TrainState


def make_model(config) -> dict:
  """The method's Flax modules.

  Args:
    config: the method config.

  Returns:
    ``{"net": the MAE flax module, "encoder": the ViT encoder exported}``.
  """
  if not config.model.arch.startswith("vit"):
    raise ValueError(
      f"mae needs a ViT backbone (config.model.arch=vit_*), got {config.model.arch!r}"
    )
  encoder, _ = common.make_backbone(config)
  m = config.mae
  decoder = MAEDecoder(
    num_patches=encoder.num_patches,
    patch_size=encoder.patch_size,
    embed_dim=m.decoder_dim,
    depth=m.decoder_depth,
    num_heads=m.decoder_heads,
    dtype=common.compute_dtype(config),
  )
  return {"net": MAE(encoder, decoder), "encoder": encoder}


def validate(config, batch) -> None:
  """Checks a MAE batch against ``config``.

  Args:
    config: the method config.
    batch: one host batch.

  Returns:
    None; raises ValueError naming the key and shape that do not match.
  """
  where = "mae batch"
  common.check_images(batch, "image", 4, config.data.image_size, where)
  common.check_image_hw(batch, "image", where)
  enc = make_model(config)["encoder"]
  if config.aug.out_size % enc.patch_size:
    raise ValueError(
      f"config.aug.out_size={config.aug.out_size} is not a multiple of the patch size "
      f"{enc.patch_size}"
    )
  if not 0 < config.mae.mask_ratio < 1:
    raise ValueError(f"config.mae.mask_ratio must be in (0, 1), got {config.mae.mask_ratio}")


def init(rng, config, batch) -> TrainState:
  """A fresh MAE ``TrainState``.

  Args:
    rng: PRNG key of the initialisation.
    config: the method config.
    batch: a host batch (shapes only).

  Returns:
    The state, parameters initialised from ``rng``.
  """
  models = make_model(config)
  net, enc = models["net"], models["encoder"]
  k_init, k_mask, k_state = jax.random.split(rng, 3)
  s = config.aug.out_size
  keep, _, restore = random_masking(k_mask, 2, enc.num_patches, config.mae.mask_ratio)
  variables = common.init_variables(
    net, k_init, jnp.zeros((2, s, s, 3), jnp.float32), keep, restore
  )
  params = variables["params"]
  tx = common.make_optimizer(config, params)
  _, kw = common.make_backbone(config)
  return TrainState.create(
    apply_fn=ApplyFn(net, config.model.arch, kw),
    params=params,
    tx=tx,
    rng=k_state,
    batch_stats={},
  )


def train_step(state: TrainState, batch, config):
  """One MAE optimiser step on the masked-patch reconstruction loss.

  Augmentation: RandomResizedCrop (0.2, 1) over the whole frame + flip, ImageNet normalisation.
  Per-sample random masking (ratio 0.75); the target is the normalised crop patchified, with
  per-patch normalised pixels (norm_pix_loss); loss = MSE on the masked patches. AdamW (0.9,
  0.95), wd 0.05, lr = blr 1.5e-4 x batch / 256 with warm-up + cosine. State: params
  ``{"encoder", "decoder"}``.

  Args:
    state: the train state.
    batch: the device batch (sharded on ``data``).
    config: the method config.

  Returns:
    ``(new state, {metric: scalar})``; the method contract is in `vipro_jax.train.loop.train`.
  """
  models = make_model(config)
  net, enc = models["net"], models["encoder"]
  rng = state.step_rng()
  k_aug, k_mask = jax.random.split(rng)
  s = config.aug.out_size
  view = augment.ViewConfig(
    out_size=s,
    crop_scale=tuple(config.aug.crop_scale),
    jitter_p=0.0,
    grayscale_p=0.0,
    blur_p=0.0,
    solarize_p=0.0,
    flip_p=0.5,
  )
  x = augment.augment_batch(k_aug, batch["image"], view, batch.get("image_hw"))
  b = x.shape[0]
  keep, mask, restore = random_masking(k_mask, b, enc.num_patches, config.mae.mask_ratio)
  target = patchify(x, enc.patch_size)

  def loss_fn(params):
    pred = net.apply({"params": params}, x.astype(common.compute_dtype(config)), keep, restore)
    return losses.mae_loss(pred, target, mask, norm_pix=config.mae.norm_pix)

  loss, grads = jax.value_and_grad(loss_fn)(state.params)
  lr = common.make_schedule(config)(state.step)
  state = state.apply_gradients(grads)
  return state, {"loss": loss, "lr": lr}


def encoder_variables(state: TrainState):
  """The export: the ViT encoder alone (class-token pooling).

  Args:
    state: the MAE train state.

  Returns:
    ``(arch, model_kwargs, {"params": params["encoder"], "batch_stats": {}})``.
  """
  fn = state.apply_fn
  return fn.arch, fn.model_kwargs, {"params": state.params["encoder"], "batch_stats": {}}


resolve_config = common.epochs_resolver("frames")
make_data = common.data_maker("frames")
