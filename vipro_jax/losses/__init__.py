"""Pure pre-training objectives: (arrays, ...) -> float32 scalar (+ aux). No Flax state inside.

- contrastive: `info_nce`, `moco_v3_contrastive`, `moco_v3_loss`, `l2_normalize`
- classification: `cross_entropy`, `soft_cross_entropy`, `pseudo_label_loss` (Vi-PRoM L_VS),
  `frame_order_loss` (L_TD), `vipro_loss` (L_VS + 0.33 L_TD)
- mae: `mae_loss`, `normalize_patches`
- r3m: `neg_l2_similarity`, `r3m_nce`, `time_contrastive_loss`, `language_alignment_loss`,
  `embedding_penalties`
"""

from vipro_jax.losses.classification import (
  DEFAULT_TD_WEIGHT,
  cross_entropy,
  frame_order_loss,
  pseudo_label_loss,
  soft_cross_entropy,
  vipro_loss,
)
from vipro_jax.losses.contrastive import info_nce, l2_normalize, moco_v3_contrastive, moco_v3_loss
from vipro_jax.losses.mae import mae_loss, normalize_patches
from vipro_jax.losses.r3m import (
  embedding_penalties,
  language_alignment_loss,
  neg_l2_similarity,
  r3m_nce,
  time_contrastive_loss,
)

__all__ = [
  "DEFAULT_TD_WEIGHT",
  "cross_entropy",
  "embedding_penalties",
  "frame_order_loss",
  "info_nce",
  "l2_normalize",
  "language_alignment_loss",
  "mae_loss",
  "moco_v3_contrastive",
  "moco_v3_loss",
  "neg_l2_similarity",
  "normalize_patches",
  "pseudo_label_loss",
  "r3m_nce",
  "soft_cross_entropy",
  "time_contrastive_loss",
  "vipro_loss",
]
