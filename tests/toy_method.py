"""A minimal method for the trainer-core tests: a tiny BN ResNet classifier on synthetic images.

`Toy` follows the method contract of ``vipro_jax.train.loop`` (its settings bound when built) and
keeps BatchNorm in the model so the sharded-vs-unsharded test also covers global batch
statistics. ``config.nan_at_step`` injects a NaN loss from that step on (the NaN-stop test).
"""

import jax
import jax.numpy as jnp
import ml_collections
import optax

from vipro_jax.data import synthetic
from vipro_jax.models import get_model
from vipro_jax.models.preprocess import normalize
from vipro_jax.train.state import TrainState


def get_config():
  c = ml_collections.ConfigDict()
  c.method = "toy"
  c.seed = 0
  c.batch_size = 16
  c.num_steps = 6
  c.image_size = 32
  c.lr = 0.05
  c.log_every = 2
  c.checkpoint_every = 2
  c.keep_checkpoints = 2
  c.nan_at_step = -1
  return c


class Toy:
  """The toy method, its settings bound: ``Toy(config)`` (the loop's ``make_method``)."""

  def __init__(self, config):
    self.config = config
    self.batch_size, self.image_size, self.seed = config.batch_size, config.image_size, config.seed
    self.nan_at_step = config.nan_at_step
    self.model = get_model("resnet18", width=8, num_classes=synthetic.NUM_CLASSES)
    self.tx = optax.sgd(config.lr, momentum=0.9)

  def make_data(self, *, start_step=0, process_index=0, process_count=1):
    return synthetic.batches(
      "frames",
      self.batch_size // process_count,
      self.image_size,
      seed=self.seed,
      start_step=start_step,
      process_index=process_index,
    )

  def validate(self, batch):
    if batch["image"].dtype != jnp.uint8:
      raise ValueError(f"batch['image'] must be uint8, got {batch['image'].dtype}")

  def init(self, rng, example_batch):
    x = jnp.zeros((1, self.image_size, self.image_size, 3))
    variables = jax.jit(self.model.init)(rng, x)
    return TrainState.create(
      apply_fn=self.model.apply,
      params=variables["params"],
      tx=self.tx,
      rng=rng,
      batch_stats=variables["batch_stats"],
    )

  def train_step(self, state, batch):
    x = normalize(batch["image"])
    # Random horizontal flips: exercises the per-step rng, which resuming must reproduce.
    flip = jax.random.bernoulli(state.step_rng(), 0.5, (x.shape[0], 1, 1, 1))
    x = jnp.where(flip, x[:, :, ::-1], x)

    def loss_fn(params):
      logits, new = state.apply_fn(
        {"params": params, "batch_stats": state.batch_stats},
        x,
        train=True,
        mutable=["batch_stats"],
      )
      loss = optax.softmax_cross_entropy_with_integer_labels(logits, batch["label"]).mean()
      nan = (self.nan_at_step >= 0) & (state.step >= self.nan_at_step)
      return jnp.where(nan, jnp.nan, loss), (new["batch_stats"], logits)

    (loss, (bs, logits)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    acc = jnp.mean(jnp.argmax(logits, -1) == batch["label"])
    return state.apply_gradients(grads, batch_stats=bs), {"loss": loss, "accuracy": acc}

  def encoder(self, state):
    params = {k: v for k, v in state.params.items() if k != "fc"}
    return "resnet18", {"width": 8}, {"params": params, "batch_stats": state.batch_stats}
