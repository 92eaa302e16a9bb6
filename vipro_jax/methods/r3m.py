"""R3M pre-training method (time-contrastive + video-language alignment + L1/L2 penalties on a
ResNet) over five-frame clip batches with narration embeddings: `R3MMethod`, the training loop's
method.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import augment, losses
from vipro_jax.methods import common
from vipro_jax.models.heads import ScoreMLP
from vipro_jax.train.state import TrainState

NUM_FRAMES = 5


class R3MNet(nn.Module):
  """Backbone + R3M's language score head (`ScoreMLP`).

  ``__call__(x f32[B, S, S, 3], lang f32[L] or [B, L]) -> f32[B]`` scores ``G(e, e, lang)`` (used
  to initialise both parts at once).
  """

  backbone: nn.Module
  score_hidden: tuple = (1024, 1024, 1024, 1024)

  def setup(self):
    """Flax setup: builds the score head.

    Returns:
      None.
    """
    self.score = ScoreMLP(tuple(self.score_hidden))

  def embed(self, x, train: bool = True):
    """The backbone's embedding of frames.

    Args:
      x: f32[B, S, S, 3] frames (NHWC).
      train: BatchNorm in training mode.

    Returns:
      f32[B, D] embeddings.
    """
    return self.backbone(x, train=train)

  def reward(self, e0, et, lang):
    """R3M's language-alignment score ``G([e_0; e_t; l])``.

    Args:
      e0: f32[B, D] embeddings of the clips' first frames.
      et: f32[B, D] embeddings of later frames.
      lang: f32[B, L] language embeddings.

    Returns:
      f32[B] scores (logits, not probabilities).
    """
    return self.score(e0, et, lang)

  def __call__(self, x, lang, train: bool = True):
    e = self.embed(x, train)
    return self.reward(e, e, jnp.broadcast_to(lang, (e.shape[0], lang.shape[-1])))


def _negative_rows(key, b: int, count: int) -> jax.Array:
  """int[count, b]: `count` independent random permutations of the batch rows (R3M's randperm)."""
  return jax.vmap(lambda k: jax.random.permutation(k, b))(jax.random.split(key, count))


def r3m_losses(embed, score_fn, lang, neg_rows, weights, lang_mask=None):
  """R3M's trainer objective from the embeddings of the five frames.

  Args:
    embed: [B, 5, D] embeddings of (I_0, I_s0, I_s1, I_s2, I_g).
    score_fn: G(e0 [B, D], et [B, D], lang [B, L]) -> [B].
    lang: [B, L] narration embeddings.
    neg_rows: int[5, M, B] batch rows of the negatives: TCN s0, TCN s2, language pairs 1-3.
    weights: ``tcn_weight``, ``lang_weight``, ``l1_weight``, ``l2_weight`` (attributes: e.g.
      ``config.r3m`` or an `R3MWeights`).
    lang_mask: [B] (optional): clips with a narration.

  Returns:
    (total loss, metrics).
  """
  r = weights
  e0, es0, es1, es2, eg = (embed[:, i] for i in range(5))
  tcn, tcn_acc = losses.time_contrastive_loss(es0, es1, es2, neg_rows[0], neg_rows[1])
  pos, negs = [], []
  for p, (e_pos, e_neg) in enumerate(((eg, e0), (es1, es0), (es2, es1))):
    pos.append(score_fn(e0, e_pos, lang))
    cross = [score_fn(e0[rows], e_pos[rows], lang) for rows in neg_rows[2 + p]]
    negs.append(jnp.stack([score_fn(e0, e_neg, lang)] + cross, -1))
  pos, negs = jnp.stack(pos, 1), jnp.stack(negs, 1)  # [B, 3], [B, 3, 1 + M]
  lang_loss = losses.language_alignment_loss(pos, negs, lang_mask)
  l1, l2 = losses.embedding_penalties(embed)
  total = r.tcn_weight * tcn + r.lang_weight * lang_loss + r.l1_weight * l1 + r.l2_weight * l2
  metrics = {
    "loss_tcn": tcn,
    "tcn_acc": tcn_acc,
    "loss_lang": lang_loss,
    "lang_acc": jnp.mean((jnp.max(negs, -1) < pos).astype(jnp.float32)),
    "l1": l1,
    "l2": l2,
  }
  return total, metrics


def r3m_objective(net, params, batch_stats, x, lang, neg_rows, weights, **kw):
  """`r3m_losses` of the network's embeddings of augmented frames (training-mode BatchNorm).

  Args:
    net: the `R3MNet`.
    params, batch_stats: its variables.
    x: augmented frames [B, 5, S, S, 3].
    lang, neg_rows, weights: as in `r3m_losses`.
    **kw: passed to `r3m_losses` (``lang_mask``).

  Returns:
    ``(total, (new batch_stats, metrics))``.
  """
  b, t = x.shape[:2]
  e, upd = net.apply(
    {"params": params, "batch_stats": batch_stats},
    x.reshape((b * t,) + x.shape[2:]),
    train=True,
    method=R3MNet.embed,
    mutable=["batch_stats"],
  )
  G = lambda a, c, l: net.apply({"params": params}, a, c, l, method=R3MNet.reward)
  total, metrics = r3m_losses(e.reshape(b, t, -1), G, lang, neg_rows, weights, **kw)
  return total, (upd["batch_stats"], metrics)


@dataclasses.dataclass(frozen=True)
class R3MWeights:
  """The weights of R3M's four loss terms (``config.r3m``'s, read once)."""

  tcn_weight: float
  lang_weight: float
  l1_weight: float
  l2_weight: float


class R3MMethod(common.Method):
  """R3M with its settings bound (``config.r3m``, ``config.data``, the shared ones).

  Args:
    config: the method config (`experiments/configs/r3m.py`).
  """

  data_kind = "r3m"
  epoch_unit = None  # trained by steps
  num_frames = NUM_FRAMES

  def __init__(self, config):
    super().__init__(config)
    r = config.r3m
    if int(r.num_negatives) < 1:
      raise ValueError(f"config.r3m.num_negatives must be >= 1, got {r.num_negatives}")
    self.num_negatives, self.lang_dim = int(r.num_negatives), r.lang_dim
    self.weights = R3MWeights(r.tcn_weight, r.lang_weight, r.l1_weight, r.l2_weight)
    self.image_size = config.data.image_size
    self.net = R3MNet(self.backbone, tuple(r.score_hidden))

  def validate(self, batch) -> None:
    """Checks a R3M batch.

    Expected (`vipro_jax.data.r3m_loader` / synthetic "r3m"): ``{"frames": uint8[B, 5, H, W, 3]``
    = (start, s0, s1, s2, end) as `vipro_jax.data.loaders.r3m_frame_indices` draws them,
    ``"lang": f32[B, D]`` narration embeddings (computed once at data time,
    `vipro_jax.data.text`), optional ``"times": f32[B, 5]``, ``"video_index": int32[B]``,
    ``"lang_mask": bool[B]`` (clips with a narration; default all), ``"image_hw": int32[B, 2]}``.

    Args:
      batch: one host batch.

    Returns:
      None; raises ValueError naming the key and shape that do not match.
    """
    where = "r3m batch"
    common.check_images(batch, "frames", 5, self.image_size, where)
    common.check_image_hw(batch, "frames", where)
    b, t = batch["frames"].shape[:2]
    if t != NUM_FRAMES:
      raise ValueError(
        f"{where}['frames'] holds {t} frames per clip; R3M needs {NUM_FRAMES} "
        "(start, s0, s1, s2, end): set config.data num_frames / r3m_loader(num_frames=5)"
      )
    lang = common.check_array(batch, "lang", ndim=2, dtype="float", where=where)
    if lang.shape[0] != b:
      raise ValueError(f"{where}['lang'] has {lang.shape[0]} rows for {b} clips")
    if lang.shape[1] != self.lang_dim:
      raise ValueError(f"{where}['lang'] is {lang.shape[1]}-d, config.r3m.lang_dim={self.lang_dim}")
    if "times" in batch:
      t_ = np.asarray(common.check_array(batch, "times", shape=(b, NUM_FRAMES), where=where))
      if np.any(t_[:, 1] > t_[:, 2]) or np.any(t_[:, 2] > t_[:, 3]):
        raise ValueError(f"{where}['times']: frames 1-3 must be s0 <= s1 <= s2 (temporal order)")
    if "lang_mask" in batch:
      common.check_array(batch, "lang_mask", shape=(b,), where=where)
    if "video_index" in batch:
      common.check_array(batch, "video_index", dtype="int", shape=(b,), where=where)
    if b < 2:
      raise ValueError(f"{where}: R3M needs at least 2 clips per batch for negatives")

  def init(self, rng, example_batch) -> TrainState:
    """A fresh R3M ``TrainState``.

    Args:
      rng: PRNG key of the initialisation.
      example_batch: a host batch (shapes only).

    Returns:
      The state, parameters initialised from ``rng``.
    """
    k_init, k_state = jax.random.split(rng)
    s = self.out_size
    variables = common.init_variables(
      self.net,
      k_init,
      jnp.zeros((2, s, s, 3), jnp.float32),
      jnp.zeros((2, self.lang_dim), jnp.float32),
      train=True,
    )
    return self.create_state(k_state, variables["params"], variables["batch_stats"])

  def train_step(self, state: TrainState, batch):
    """One R3M optimiser step on the time-contrastive, language-alignment and L1/L2 losses.

    Augmentation: one RandomResizedCrop (0.2, 1) over the whole frame, shared by the five frames
    of a clip, no flip. Losses (`vipro_jax.losses.r3m`, as R3M's trainer): time contrastive over
    (s0, s1, s2) with ``r3m.num_negatives`` random batch permutations as other-video negatives;
    language: InfoNCE of the score MLP ``G([e_0; e_t; l])`` over three (later vs earlier
    progress, own vs other videos) pairs, averaged; penalties ``l1 * mean ||e||_1 + l2 * mean
    ||e||_2``. The permutations may map a clip to itself, as R3M's ``torch.randperm`` does.

    Args:
      state: the train state.
      batch: the device batch (sharded on ``data``).

    Returns:
      ``(new state, {metric: scalar})``.
    """
    net = self.net
    k_aug, k_neg = jax.random.split(state.step_rng())
    x = augment.clip_crop_flip(
      k_aug, batch["frames"], self.out_size, self.crop_scale, flip_p=0.0, hw=batch.get("image_hw")
    )
    x = x.astype(self.dtype)
    lang = batch["lang"].astype(jnp.float32)
    b, m = x.shape[0], self.num_negatives
    neg_rows = _negative_rows(k_neg, b, 5 * m).reshape(5, m, b)
    kw = dict(lang_mask=batch.get("lang_mask"))

    def loss_fn(params):
      return r3m_objective(net, params, state.batch_stats, x, lang, neg_rows, self.weights, **kw)

    (loss, (new_bs, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    lr = self.schedule(state.step)
    state = state.apply_gradients(grads, batch_stats=new_bs)
    return state, {"loss": loss, "lr": lr, **metrics}
