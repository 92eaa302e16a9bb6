"""MoCo-v3 for ResNets (Vi-PRoM's stage 1) over single-image batches ``{"image": uint8[B, H, W, 3],
optional "image_hw": int32[B, 2]}``; implements the training-loop method contract.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.heads import MLPHead
from vipro_jax.train.state import ApplyFn, TrainState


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


def make_model(config) -> dict:
  """The method's Flax modules.

  Args:
    config: the method config.

  Returns:
    ``{"net": the MoCo-v3 flax module}``.
  """
  backbone, _ = common.make_backbone(config)
  m = config.mocov3
  return {
    "net": MoCoV3Net(
      backbone, m.proj_hidden, m.dim, m.pred_hidden, dtype=common.compute_dtype(config)
    )
  }


def validate(config, batch) -> None:
  """Checks a MoCo-v3 batch against ``config``.

  Args:
    config: the method config.
    batch: one host batch.

  Returns:
    None; raises ValueError naming the key and shape that do not match.
  """
  where = "mocov3 batch"
  common.check_images(batch, "image", 4, config.data.image_size, where)
  common.check_image_hw(batch, "image", where)
  if config.data.source == "synthetic" and batch["image"].shape[1] != config.data.image_size:
    raise ValueError(
      f"{where}['image'] is {batch['image'].shape[1]} px, config.data.image_size="
      f"{config.data.image_size}"
    )
  if config.mocov3.temperature <= 0:
    raise ValueError(f"config.mocov3.temperature must be > 0, got {config.mocov3.temperature}")
  if not 0.0 <= config.mocov3.momentum < 1.0:
    raise ValueError(f"config.mocov3.momentum must be in [0, 1), got {config.mocov3.momentum}")


def init(rng, config, batch) -> TrainState:
  """A fresh MoCo-v3 ``TrainState``.

  Args:
    rng: PRNG key of the initialisation.
    config: the method config.
    batch: a host batch (shapes only).

  Returns:
    The state, parameters initialised from ``rng``.
  """
  net = make_model(config)["net"]
  k_init, k_state = jax.random.split(rng)
  x = jnp.zeros((2, config.aug.out_size, config.aug.out_size, 3), jnp.float32)
  variables = common.init_variables(net, k_init, x, train=True)
  params, batch_stats = variables["params"], variables["batch_stats"]
  tx = common.make_optimizer(config, params)
  momentum_keys = ("backbone", "projector")
  extra = {
    "momentum_params": {k: params[k] for k in momentum_keys},
    "momentum_batch_stats": {k: batch_stats[k] for k in momentum_keys},
  }
  _, kw = common.make_backbone(config)
  apply_fn = ApplyFn(net, config.model.arch, kw)
  return TrainState.create(
    apply_fn=apply_fn,
    params=params,
    tx=tx,
    rng=k_state,
    batch_stats=batch_stats,
    extra=jax.tree_util.tree_map(jnp.copy, extra),
  )


def train_step(state: TrainState, batch, config):
  """One MoCo-v3 step: symmetric contrastive loss of two views against the momentum encoder.

  Two views per image on device (`vipro_jax.augment.mocov3_two_views`, crops over the whole frame
  when ``image_hw`` is given); loss `moco_v3_loss(q1, q2, k1, k2, T)` (symmetrised, CE x 2T, keys
  over the global batch); LARS (trust 0.001, wd 1e-6, both only on ndim > 1) with warm-up +
  cosine; momentum encoder = EMA of backbone + projector with
  m = 1 - (1 - 0.99)(1 + cos(pi k / K)) / 2; BatchNorm statistics over the global batch.

  Args:
    state: the train state.
    batch: the device batch (sharded on ``data``).
    config: the method config.

  Returns:
    ``(new state, {metric: scalar})``; the method contract is in `vipro_jax.train.loop.train`.
  """
  net = make_model(config)["net"]
  m_cfg = config.mocov3
  rng = state.step_rng()
  x1, x2 = augment.mocov3_two_views(
    rng, batch["image"], config.aug.out_size, tuple(config.aug.crop_scale), batch.get("image_hw")
  )
  if config.model.get("dtype", "float32") != "float32":
    x1, x2 = x1.astype(common.compute_dtype(config)), x2.astype(common.compute_dtype(config))
  m = common.mocov3_momentum(state.step, config.num_steps, m_cfg.momentum)

  # Momentum update first, with the current parameters (MoCo-v3 `forward`: update, then keys).
  mparams = optax.incremental_update(
    {k: state.params[k] for k in state.extra["momentum_params"]},
    state.extra["momentum_params"],
    1.0 - m,
  )

  # Both views go through one vmapped trace: BatchNorm statistics stay per view (each vmapped
  # slice normalises over its own batch, as MoCo-v3's two separate forward passes do); the running
  # averages of the two views are averaged (the reference applies them one after the other).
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
        {"params": params, "batch_stats": state.batch_stats}, x, train=True, mutable=["batch_stats"]
      )
      return q, upd["batch_stats"]

    q, bs = jax.vmap(fwd)(views)
    loss = losses.moco_v3_loss(q[0], q[1], keys[0], keys[1], m_cfg.temperature)
    return loss, mean0(bs)

  (loss, new_bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  lr = common.make_schedule(config)(state.step)
  state = state.apply_gradients(
    grads, batch_stats=new_bs, extra={"momentum_params": mparams, "momentum_batch_stats": mbs}
  )
  return state, {"loss": loss, "lr": lr, "moco_momentum": m}


# encoder_variables: the loop's default, `vipro_jax.train.state.backbone_export` (the base
# encoder's backbone; MoCo-v3 exports the base encoder, not the momentum one).
resolve_config = common.epochs_resolver("frames")
make_data = common.data_maker("frames")
