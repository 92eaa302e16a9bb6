"""Supervised classification pre-training (the ImageNet-supervised baseline) over ``{"image":
uint8[B, H, W, 3], "label": int32[B], optional "image_hw"}``: `SupervisedMethod`, the training
loop's method; exports the backbone alone.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.heads import LinearHead
from vipro_jax.train.state import TrainState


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


class SupervisedMethod(common.Method):
  """Supervised classification with its settings bound (``config.supervised``, the shared ones).

  Args:
    config: the method config (`experiments/configs/supervised.py`).
  """

  def __init__(self, config):
    super().__init__(config)
    sup = config.supervised
    self.num_classes, self.label_smoothing = int(sup.num_classes), sup.label_smoothing
    self.image_size = config.data.image_size
    self.net = Classifier(self.backbone, self.num_classes)

  def validate(self, batch) -> None:
    """Checks a supervised batch: ``{"image": uint8[B, H, W, 3], "label": int32[B]}``.

    Args:
      batch: one host batch.

    Returns:
      None; raises ValueError naming the key and shape that do not match.
    """
    where = "supervised batch"
    common.check_images(batch, "image", 4, self.image_size, where)
    common.check_image_hw(batch, "image", where)
    b = batch["image"].shape[0]
    lab = common.check_array(batch, "label", dtype="int", shape=(b,), where=where)
    if np.any(lab < 0) or np.any(lab >= self.num_classes):
      raise ValueError(
        f"{where}['label'] outside [0, config.supervised.num_classes={self.num_classes})"
      )

  def init(self, rng, example_batch) -> TrainState:
    """A fresh supervised ``TrainState``.

    Args:
      rng: PRNG key of the initialisation.
      example_batch: a host batch (shapes only).

    Returns:
      The state, parameters initialised from ``rng``.
    """
    k_init, k_state = jax.random.split(rng)
    s = self.out_size
    variables = common.init_variables(
      self.net, k_init, jnp.zeros((2, s, s, 3), jnp.float32), train=True
    )
    return self.create_state(k_state, variables["params"], variables["batch_stats"])

  def train_step(self, state: TrainState, batch):
    """One supervised optimiser step on the cross-entropy of the class labels.

    Backbone + a linear classifier; torchvision's ResNet recipe: SGD momentum 0.9 + cosine, lr 0.1
    x batch / 256, wd 1e-4, 90 epochs; RandomResizedCrop (0.08, 1) over the whole image (inside
    ``image_hw`` when given) + flip.

    Args:
      state: the train state.
      batch: the device batch (sharded on ``data``).

    Returns:
      ``(new state, {metric: scalar})``.
    """
    net = self.net
    view = augment.ViewConfig(
      out_size=self.out_size, crop_scale=self.crop_scale, jitter_p=0.0, grayscale_p=0.0
    )
    x = augment.augment_batch(state.step_rng(), batch["image"], view, batch.get("image_hw"))
    x = x.astype(self.dtype)
    labels = batch["label"].astype(jnp.int32)

    def loss_fn(params):
      logits, upd = net.apply(
        {"params": params, "batch_stats": state.batch_stats},
        x,
        train=True,
        mutable=["batch_stats"],
      )
      loss = losses.cross_entropy(logits, labels, label_smoothing=self.label_smoothing)
      return loss, (
        upd["batch_stats"],
        jnp.mean((jnp.argmax(logits, -1) == labels).astype(jnp.float32)),
      )

    (loss, (new_bs, acc)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    lr = self.schedule(state.step)
    state = state.apply_gradients(grads, batch_stats=new_bs)
    return state, {"loss": loss, "accuracy": acc, "lr": lr}
