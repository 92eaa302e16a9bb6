"""R3M pre-training. `--config=experiments/configs/r3m.py:VARIANT`.

Variants:
- `tiny`: ResNet-10 width 8, 5-frame synthetic clips (40 px -> 32-px crops), 16-d "narrations"
  (one random vector per synthetic class), batch 8, score MLP 4 x 32.
- `paper`: R3M's trainer and README command: ResNet-50, Adam 1e-4 constant, batch 16 clips x 5
  frames, l1 = l2 = 1e-5, tcn and language weights 1, 3 other-video negatives per term, score MLP
  4 x 1024 (R3M's `LanguageReward`), start / end windows alpha = 0.2; 200 k steps (R3M's released
  Ego4D checkpoints trained 1.5 M); MiniLM (384-d) narration embeddings (`vipro_jax.data.text`).
  Data: an EgoNet build with a denser stride than the paper's 3 frames per clip, so that R3M's
  s0 < s1 <= s2 draws have room: `python -m data_prep.build_egonet --stride=3 ...` (10 frames
  per 1-s clip); the loader refuses a build with fewer than `data.min_clip_frames` = 10.
"""

import ml_collections

from vipro_jax.methods.common import base_config


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
  """The R3M pre-training config of one variant.

  Args:
    variant: "tiny" or "paper" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = base_config()
  c.method = "r3m"
  c.r3m = ml_collections.ConfigDict(
    dict(
      lang_dim=384,
      score_hidden=(1024, 1024, 1024, 1024),
      num_negatives=3,
      alpha=0.2,
      tcn_weight=1.0,
      lang_weight=1.0,
      l1_weight=1e-5,
      l2_weight=1e-5,
    )
  )
  c.optim.update(
    name="adam", base_lr=1e-4, lr_batch_divisor=0, schedule="constant", weight_decay=0.0
  )
  c.aug.update(crop_scale=(0.2, 1.0))
  if variant == "tiny":
    c.batch_size = 8
    c.num_steps = 40
    c.log_every = 5
    c.checkpoint_every = 40
    c.model.update(arch="resnet10", width=8)
    c.r3m.update(lang_dim=16, score_hidden=(32, 32, 32, 32))
    c.data.update(source="synthetic", image_size=40, lang_dim=16)
    c.aug.update(out_size=32)
    c.optim.update(base_lr=1e-3)
  elif variant == "paper":
    c.batch_size = 16
    c.num_steps = 200_000
    c.log_every = 100
    c.checkpoint_every = 5000
    c.model.update(arch="resnet50", width=64, dtype="bfloat16")
    c.data.update(
      source="records", image_size=224, resize_size=256, num_workers=8, min_clip_frames=10
    )
    c.aug.update(out_size=224)
  else:
    raise ValueError(f"unknown variant {variant!r}: expected tiny or paper")
  return c
