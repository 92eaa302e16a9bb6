"""Supervised classification pre-training (the ImageNet-supervised baseline) over ``{"image":
uint8[B, H, W, 3], "label": int32[B], optional "image_hw"}``; exports the backbone alone.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.heads import LinearHead
from vipro_jax.train.state import ApplyFn, TrainState


class Classifier(nn.Module):
  """Backbone + linear head: ``__call__(x f32[B, S, S, 3], train) -> logits f32[B, num_classes]``."""

  backbone: nn.Module
  num_classes: int

  def setup(self):
    """Flax setup: builds the linear head.

    Returns:
      None.
    """
    self.head = LinearHead(self.num_classes)

  def __call__(self, x, train: bool = True):
    return self.head(self.backbone(x, train=train))


def make_model(config) -> dict:
  """The method's Flax modules.

  Args:
    config: the method config.

  Returns:
    ``{"net": the supervised flax module}``.
  """
  backbone, _ = common.make_backbone(config)
  return {"net": Classifier(backbone, int(config.supervised.num_classes))}


def validate(config, batch) -> None:
  """Checks a supervised batch against ``config``.

  Args:
    config: the method config.
    batch: one host batch.

  Returns:
    None; raises ValueError naming the key and shape that do not match.
  """
  where = "supervised batch"
  common.check_images(batch, "image", 4, config.data.image_size, where)
  common.check_image_hw(batch, "image", where)
  b = batch["image"].shape[0]
  lab = common.check_array(batch, "label", dtype="int", shape=(b,), where=where)
  if np.any(lab < 0) or np.any(lab >= config.supervised.num_classes):
    raise ValueError(
      f"{where}['label'] outside [0, config.supervised.num_classes={config.supervised.num_classes})"
    )


def init(rng, config, batch) -> TrainState:
  """A fresh supervised ``TrainState``.

  Args:
    rng: PRNG key of the initialisation.
    config: the method config.
    batch: a host batch (shapes only).

  Returns:
    The state, parameters initialised from ``rng``.
  """
  net = make_model(config)["net"]
  k_init, k_state = jax.random.split(rng)
  s = config.aug.out_size
  variables = common.init_variables(net, k_init, jnp.zeros((2, s, s, 3), jnp.float32), train=True)
  params, bs = variables["params"], variables["batch_stats"]
  tx = common.make_optimizer(config, params)
  _, kw = common.make_backbone(config)
  return TrainState.create(
    apply_fn=ApplyFn(net, config.model.arch, kw),
    params=params,
    tx=tx,
    rng=k_state,
    batch_stats=bs,
  )


def train_step(state: TrainState, batch, config):
  """One supervised optimiser step on the cross-entropy of the class labels.

  Backbone + a linear classifier; torchvision's ResNet recipe: SGD momentum 0.9 + cosine, lr 0.1
  x batch / 256, wd 1e-4, 90 epochs; RandomResizedCrop (0.08, 1) over the whole image (inside
  ``image_hw`` when given) + flip.

  Args:
    state: the train state.
    batch: the device batch (sharded on ``data``).
    config: the method config.

  Returns:
    ``(new state, {metric: scalar})``; the method contract is in `vipro_jax.train.loop.train`.
  """
  net = make_model(config)["net"]
  view = augment.ViewConfig(
    out_size=config.aug.out_size,
    crop_scale=tuple(config.aug.crop_scale),
    jitter_p=0.0,
    grayscale_p=0.0,
  )
  x = augment.augment_batch(state.step_rng(), batch["image"], view, batch.get("image_hw"))
  x = x.astype(common.compute_dtype(config))
  labels = batch["label"].astype(jnp.int32)

  def loss_fn(params):
    logits, upd = net.apply(
      {"params": params, "batch_stats": state.batch_stats}, x, train=True, mutable=["batch_stats"]
    )
    loss = losses.cross_entropy(logits, labels, label_smoothing=config.supervised.label_smoothing)
    return loss, (
      upd["batch_stats"],
      jnp.mean((jnp.argmax(logits, -1) == labels).astype(jnp.float32)),
    )

  (loss, (new_bs, acc)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  lr = common.make_schedule(config)(state.step)
  state = state.apply_gradients(grads, batch_stats=new_bs)
  return state, {"loss": loss, "accuracy": acc, "lr": lr}


resolve_config = common.epochs_resolver("frames")
make_data = common.data_maker("frames")
