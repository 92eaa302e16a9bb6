"""MoCo-v3 for ResNets (Vi-PRoM's stage 1) over single-image batches ``{"image": uint8[B, H, W, 3],
optional "image_hw": int32[B, 2]}``: `MoCoV3Method`, the training loop's method.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.heads import MLPHead
from vipro_jax.train.state import TrainState


class MoCoV3Net(nn.Module):
  """Base encoder = backbone + projector (MLP 2048-4096-256, last BN without affine) + predictor
  (256-4096-256, no last BN). State: params and batch_stats ``{"backbone", "projector",
  "predictor"}``; extra ``{"momentum_params", "momentum_batch_stats"}`` (backbone + projector)."""

  backbone: nn.Module
  proj_hidden: int = 4096
  dim: int = 256
  pred_hidden: int = 4096
  dtype: object = jnp.float32

  def setup(self):
    """Flax setup: builds the projector and predictor heads.

    Returns:
      None.
    """
    self.projector = MLPHead(
      self.proj_hidden, self.dim, num_layers=2, last_bn=True, dtype=self.dtype
    )
    self.predictor = MLPHead(
      self.pred_hidden, self.dim, num_layers=2, last_bn=False, dtype=self.dtype
    )

  def project(self, x, train: bool = True):
    """backbone + projector (what the momentum encoder computes).

    Args:
      x: f32[B, S, S, 3] augmented images (NHWC).
      train: BatchNorm in training mode (batch statistics, ``batch_stats`` mutable).

    Returns:
      f32[B, dim] projections.
    """
    return self.projector(self.backbone(x, train=train), train=train)

  def __call__(self, x, train: bool = True):
    return self.predictor(self.project(x, train), train=train)


class MoCoV3Method(common.Method):
  """MoCo-v3 with its settings bound (``config.mocov3``, ``config.data``, the shared ones).

  Args:
    config: the method config (`experiments/configs/mocov3.py`).
  """

  def __init__(self, config):
    super().__init__(config)
    m = config.mocov3
    if m.temperature <= 0:
      raise ValueError(f"config.mocov3.temperature must be > 0, got {m.temperature}")
    if not 0.0 <= m.momentum < 1.0:
      raise ValueError(f"config.mocov3.momentum must be in [0, 1), got {m.momentum}")
    self.temperature, self.momentum = m.temperature, m.momentum
    self.num_steps = config.num_steps
    self.image_size, self.synthetic = config.data.image_size, config.data.source == "synthetic"
    self.net = MoCoV3Net(self.backbone, m.proj_hidden, m.dim, m.pred_hidden, dtype=self.dtype)

  def validate(self, batch) -> None:
    """Checks a MoCo-v3 batch: ``{"image": uint8[B, H, W, 3], optional "image_hw"}``.

    Args:
      batch: one host batch.

    Returns:
      None; raises ValueError naming the key and shape that do not match.
    """
    where = "mocov3 batch"
    common.check_images(batch, "image", 4, self.image_size, where)
    common.check_image_hw(batch, "image", where)
    if self.synthetic and batch["image"].shape[1] != self.image_size:
      raise ValueError(
        f"{where}['image'] is {batch['image'].shape[1]} px, config.data.image_size="
        f"{self.image_size}"
      )

  def init(self, rng, example_batch) -> TrainState:
    """A fresh MoCo-v3 ``TrainState``.

    Args:
      rng: PRNG key of the initialisation.
      example_batch: a host batch (shapes only).

    Returns:
      The state, parameters initialised from ``rng``; the momentum encoder a copy of the base's.
    """
    k_init, k_state = jax.random.split(rng)
    x = jnp.zeros((2, self.out_size, self.out_size, 3), jnp.float32)
    variables = common.init_variables(self.net, k_init, x, train=True)
    params, batch_stats = variables["params"], variables["batch_stats"]
    momentum_keys = ("backbone", "projector")
    extra = {
      "momentum_params": {k: params[k] for k in momentum_keys},
      "momentum_batch_stats": {k: batch_stats[k] for k in momentum_keys},
    }
    return self.create_state(k_state, params, batch_stats, jax.tree_util.tree_map(jnp.copy, extra))

  def train_step(self, state: TrainState, batch):
    """One MoCo-v3 step: symmetric contrastive loss of two views against the momentum encoder.

    Two views per image on device (`vipro_jax.augment.mocov3_two_views`, crops over the whole
    frame when ``image_hw`` is given); loss `moco_v3_loss(q1, q2, k1, k2, T)` (symmetrised,
    CE x 2T, keys over the global batch); LARS (trust 0.001, wd 1e-6, both only on ndim > 1) with
    warm-up + cosine; momentum encoder = EMA of backbone + projector with
    m = 1 - (1 - 0.99)(1 + cos(pi k / K)) / 2; BatchNorm statistics over the global batch.

    Args:
      state: the train state.
      batch: the device batch (sharded on ``data``).

    Returns:
      ``(new state, {metric: scalar})``.
    """
    net = self.net
    rng = state.step_rng()
    x1, x2 = augment.mocov3_two_views(
      rng, batch["image"], self.out_size, self.crop_scale, batch.get("image_hw")
    )
    if self.dtype != jnp.float32:
      x1, x2 = x1.astype(self.dtype), x2.astype(self.dtype)
    m = common.mocov3_momentum(state.step, self.num_steps, self.momentum)

    # Momentum update first, with the current parameters (MoCo-v3 `forward`: update, then keys).
    mparams = optax.incremental_update(
      {k: state.params[k] for k in state.extra["momentum_params"]},
      state.extra["momentum_params"],
      1.0 - m,
    )

    # Both views go through one vmapped trace: BatchNorm statistics stay per view (each vmapped
    # slice normalises over its own batch, as MoCo-v3's two separate forward passes do); the
    # running averages of the two views are averaged (the reference applies them one after the
    # other).
    views = jnp.stack([x1, x2])
    mean0 = lambda tree: jax.tree_util.tree_map(lambda a: jnp.mean(a, axis=0), tree)

    def keys_fn(x):
      k, upd = net.apply(
        {"params": mparams, "batch_stats": state.extra["momentum_batch_stats"]},
        x,
        train=True,
        method=MoCoV3Net.project,
        mutable=["batch_stats"],
      )
      return k, upd["batch_stats"]

    keys, mbs = jax.vmap(keys_fn)(views)
    keys, mbs = jax.lax.stop_gradient(keys), mean0(mbs)

    def loss_fn(params):
      def fwd(x):
        q, upd = net.apply(
          {"params": params, "batch_stats": state.batch_stats},
          x,
          train=True,
          mutable=["batch_stats"],
        )
        return q, upd["batch_stats"]

      q, bs = jax.vmap(fwd)(views)
      loss = losses.moco_v3_loss(q[0], q[1], keys[0], keys[1], self.temperature)
      return loss, mean0(bs)

    (loss, new_bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    lr = self.schedule(state.step)
    state = state.apply_gradients(
      grads, batch_stats=new_bs, extra={"momentum_params": mparams, "momentum_batch_stats": mbs}
    )
    return state, {"loss": loss, "lr": lr, "moco_momentum": m}

  # encoder: the base's (`common.Method.encoder`): MoCo-v3 exports the base encoder's backbone,
  # not the momentum one.
