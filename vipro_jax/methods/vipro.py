"""Vi-PRoM stage 2: fine-tunes a stage-1 (MoCo-v3) backbone with pseudo-label (visual semantics)
and frame-order (temporal dynamics) heads, ``L = L_VS + lambda L_TD``, over shuffled-clip batches:
`ViProMethod`, the training loop's method.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.heads import LinearHead, SetOrderHead
from vipro_jax.train.export import load_exported_encoder
from vipro_jax.train.state import TrainState

ORDER_HEADS = ("set", "frame")


class ViProNet(nn.Module):
  """x: the frames of B clips, clip-major, [B * N, S, S, 3] -> (h1 logits [B * N, K],
  h2 logits [B * N, N])."""

  backbone: nn.Module
  num_classes: int
  num_frames: int
  order_head: str = "set"
  order_hidden: int = 256

  def setup(self):
    """Flax setup: builds h1 (pseudo-label classifier) and h2 (frame order, `order_head`).

    Returns:
      None; raises ValueError when `order_head` is not one of `ORDER_HEADS`.
    """
    self.h1 = LinearHead(self.num_classes, name="h1")
    if self.order_head == "set":
      self.h2 = SetOrderHead(self.num_frames, self.order_hidden, name="h2")
    elif self.order_head == "frame":
      self.h2 = LinearHead(self.num_frames, name="h2")
    else:
      raise ValueError(f"order_head={self.order_head!r}: expected one of {ORDER_HEADS}")

  def __call__(self, x, train: bool = True):
    f = self.backbone(x, train=train)
    if self.order_head == "set":
      n = self.num_frames
      order = self.h2(f.reshape((-1, n) + f.shape[1:])).reshape((-1, n))
    else:
      order = self.h2(f)
    return self.h1(f), order


def load_stage1(init_from: str, arch: str, model_kwargs: dict):
  """Loads the stage-1 export named by ``vipro.init_from``.

  Args:
    init_from: a `vipro_jax.train.export` directory whose arch and model kwargs must equal the
      run's ``config.model``.
    arch: the run's ``config.model.arch``.
    model_kwargs: the run's backbone kwargs (`common.backbone_kwargs`).

  Returns:
    ``(variables, meta)`` of the export.
  """
  src = init_from
  try:
    _, variables, meta = load_exported_encoder(src)
  except FileNotFoundError as e:
    raise FileNotFoundError(f"config.vipro.init_from={src!r}: {e}") from e
  got_kw = meta.get("model_kwargs", {})
  if meta.get("arch") != arch:
    raise ValueError(
      f"config.vipro.init_from={src!r} holds a {meta.get('arch')!r} encoder but "
      f"config.model.arch={arch!r}"
    )
  for k in ("width",):
    if k in model_kwargs and k in got_kw and got_kw[k] != model_kwargs[k]:
      raise ValueError(
        f"config.vipro.init_from={src!r}: encoder {k}={got_kw[k]} but config.model.{k}="
        f"{model_kwargs[k]}"
      )
  return variables, meta


def _graft(fresh, loaded, where: str):
  """Replace the leaves of `fresh` with `loaded`, requiring the same tree and shapes."""
  fs = jax.tree_util.tree_structure(fresh)
  ls = jax.tree_util.tree_structure(loaded)
  if fs != ls:
    raise ValueError(
      f"{where}: the checkpoint's parameter tree does not match the model (different architecture?)"
    )

  def put(a, b):
    if a.shape != b.shape:
      raise ValueError(
        f"{where}: parameter of shape {b.shape} in the checkpoint, {a.shape} in the model"
      )
    return jnp.asarray(b, a.dtype)

  return jax.tree_util.tree_map(put, fresh, loaded)


def _target_keys(batch, per_frame: bool) -> tuple[str, str]:
  """(target key, mask key) of the batch for L_VS: per frame with `vipro.per_frame_labels`."""
  pre = "frame_" if per_frame else ""
  soft = f"{pre}pseudo_probs"
  if soft in batch:
    return soft, f"{pre}pseudo_mask"
  hard = f"{pre}pseudo_label"
  if hard not in batch:
    raise ValueError(
      f"vipro batch: missing key {hard!r} (has {sorted(batch)}); "
      + (
        "config.vipro.per_frame_labels=True needs per-frame pseudo-labels (clip_loader with "
        "pseudo_labels=...)"
        if per_frame
        else "per-clip labels were asked for (config.vipro.per_frame_labels=False)"
      )
    )
  return hard, f"{pre}pseudo_mask"


class ViProMethod(common.Method):
  """Vi-PRoM stage 2 with its settings bound (``config.vipro``, ``config.data``, the shared ones).

  Args:
    config: the method config (`experiments/configs/vipro.py`).
  """

  data_kind = "clips"
  epoch_unit = "clips"

  def __init__(self, config):
    super().__init__(config)
    v = config.vipro
    if not (v.use_vs or v.use_td):
      raise ValueError("config.vipro: use_vs and use_td are both off; nothing to train")
    self.order_head = v.get("order_head", "set")
    if self.order_head not in ORDER_HEADS:
      raise ValueError(f"config.vipro.order_head={v.order_head!r}: expected one of {ORDER_HEADS}")
    self.num_frames, self.num_classes = v.num_frames, v.num_classes
    self.use_vs, self.use_td, self.td_weight = v.use_vs, v.use_td, v.td_weight
    self.per_frame_labels = v.get("per_frame_labels", False)
    self.shared_crop = v.get("shared_crop", True)
    self.init_from = v.init_from
    self.image_size = config.data.image_size
    self.net = ViProNet(
      self.backbone,
      int(v.num_classes),
      int(v.num_frames),
      order_head=self.order_head,
      order_hidden=int(v.get("order_hidden", 256)),
    )

  def validate(self, batch) -> None:
    """Checks a Vi-PRoM batch.

    Expected (`vipro_jax.data.clip_loader` / synthetic "clips"): ``{"frames": uint8[B, N, H, W,
    3]`` in shuffled order, ``"order": int32[B, N]`` (original index of each frame),
    pseudo-labels per frame (``"frame_pseudo_label": int32[B, N]`` or ``"frame_pseudo_probs":
    f32[B, N, K]``, with ``vipro.per_frame_labels``) or per clip (``"pseudo_label": int32[B]`` /
    ``"pseudo_probs": f32[B, K]``, broadcast over the frames), optional ``"frame_pseudo_mask"`` /
    ``"pseudo_mask"`` (bool, False = no label, left out of L_VS), optional ``"image_hw":
    int32[B, 2]}``. Labels are in [0, K): a missing label is masked, never -1.

    Args:
      batch: one host batch.

    Returns:
      None; raises ValueError naming the key and shape that do not match.
    """
    where = "vipro batch"
    common.check_images(batch, "frames", 5, self.image_size, where)
    common.check_image_hw(batch, "frames", where)
    b, n = batch["frames"].shape[:2]
    if n != self.num_frames:
      raise ValueError(
        f"config.vipro.num_frames={self.num_frames} but {where}['frames'] holds N={n} "
        "frames per clip (set config.vipro.num_frames to match the data)"
      )
    order = common.check_array(batch, "order", dtype="int", shape=(b, n), where=where)
    if np.any(np.sort(order, axis=1) != np.arange(n)[None]):
      raise ValueError(f"{where}['order'] rows must be permutations of 0..{n - 1}")
    if self.use_vs:
      key, mask_key = _target_keys(batch, self.per_frame_labels)
      lead = (b, n) if key.startswith("frame_") else (b,)
      k = self.num_classes
      if key.endswith("probs"):
        common.check_array(batch, key, dtype="float", shape=lead + (k,), where=where)
      else:
        lab = common.check_array(batch, key, dtype="int", shape=lead, where=where)
        if np.any(lab < 0):
          raise ValueError(
            f"{where}[{key!r}] holds a negative label ({int(lab.min())}): a missing pseudo-label "
            f"must be masked ({mask_key!r} False), not written as a class"
          )
        if np.any(lab >= k):
          raise ValueError(
            f"{where}[{key!r}] holds label {int(lab.max())} >= config.vipro.num_classes={k}"
          )
      if mask_key in batch:
        common.check_array(batch, mask_key, shape=lead, where=where)

  def init(self, rng, example_batch) -> TrainState:
    """A fresh Vi-PRoM ``TrainState``, the backbone from ``vipro.init_from`` when set.

    Args:
      rng: PRNG key of the initialisation.
      example_batch: a host batch (shapes only).

    Returns:
      The state, parameters initialised from ``rng`` (and the stage-1 export).
    """
    k_init, k_state = jax.random.split(rng)
    s, n = self.out_size, int(self.num_frames)
    variables = common.init_variables(
      self.net, k_init, jnp.zeros((2 * n, s, s, 3), jnp.float32), train=True
    )
    params, batch_stats = dict(variables["params"]), dict(variables["batch_stats"])
    if self.init_from:
      loaded, _ = load_stage1(self.init_from, self.arch, self.model_kwargs)
      where = f"config.vipro.init_from={self.init_from!r}"
      params["backbone"] = _graft(params["backbone"], loaded["params"], where)
      if batch_stats.get("backbone"):
        batch_stats["backbone"] = _graft(
          batch_stats["backbone"], loaded.get("batch_stats", {}), where
        )
    return self.create_state(k_state, params, batch_stats)

  def train_step(self, state: TrainState, batch):
    """One Vi-PRoM step: the enabled pseudo-label and frame-order heads.

    ``L_VS = CE(h1(f(x_i)), T(x_i))`` for every frame (T: the pseudo-label teacher), ``L_TD`` =
    CE of each shuffled frame's original position, ``L = L_VS + lambda L_TD`` (lambda = 0.33);
    ``vipro.use_vs`` / ``vipro.use_td`` switch either term off. Augmentation on device: one random
    resized crop (over the whole frame) + flip per clip, shared by its frames
    (``vipro.shared_crop=False``: per frame). h1 is linear on the pooled feature; h2
    (``vipro.order_head``) is ``"set"`` (`SetOrderHead`, sees the whole shuffled clip, default)
    or ``"frame"`` (linear on one frame's feature).

    Args:
      state: the train state.
      batch: the device batch (sharded on ``data``).

    Returns:
      ``(new state, {metric: scalar})``.
    """
    net = self.net
    frames = batch["frames"]
    b, n = frames.shape[:2]
    rng = state.step_rng()
    s = self.out_size
    hw = batch.get("image_hw")
    if self.shared_crop:
      x = augment.clip_crop_flip(rng, frames, s, self.crop_scale, hw=hw)
    else:
      cfg = augment.ViewConfig(
        out_size=s, crop_scale=self.crop_scale, jitter_p=0.0, grayscale_p=0.0
      )
      x = augment.augment_batch(
        rng,
        frames.reshape((b * n,) + frames.shape[2:]),
        cfg,
        None if hw is None else jnp.repeat(hw, n, axis=0),
      )
    x = x.reshape((b * n, s, s, 3)).astype(self.dtype)
    if self.use_vs:
      key, mask_key = _target_keys(batch, self.per_frame_labels)
      targets, mask = batch[key], batch.get(mask_key)
    else:
      targets = mask = None

    def loss_fn(params):
      (l1, l2), upd = net.apply(
        {"params": params, "batch_stats": state.batch_stats},
        x,
        train=True,
        mutable=["batch_stats"],
      )
      vs_logits = l1.reshape(b, n, -1)
      td_logits = l2.reshape(b, n, n)
      total, aux = losses.vipro_loss(
        vs_logits,
        targets,
        td_logits,
        batch["order"],
        td_weight=self.td_weight,
        use_vs=self.use_vs,
        use_td=self.use_td,
        vs_mask=mask,
      )
      acc_td = jnp.mean((jnp.argmax(td_logits, -1) == batch["order"]).astype(jnp.float32))
      return total, (upd["batch_stats"], aux, acc_td)

    (loss, (new_bs, aux, acc_td)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    lr = self.schedule(state.step)
    state = state.apply_gradients(grads, batch_stats=new_bs)
    return state, {
      "loss": loss,
      "loss_vs": aux["loss_vs"],
      "loss_td": aux["loss_td"],
      "order_acc": acc_td,
      "lr": lr,
    }
