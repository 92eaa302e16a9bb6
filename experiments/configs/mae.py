"""MAE pre-training. `--config=experiments/configs/mae.py:VARIANT`.

Variants:
- `tiny`: ViT-Tiny layout shrunk by overrides (patch 8 on 32-px crops = 16 patches, 3 of its 12
  blocks, decoder 32 wide, 1 block), synthetic images, batch 16.
- `paper` (ViT-B/16 default; `--config.model.arch=vit_small_patch16|vit_large_patch16`):
  docs/pretraining.md, MAE recipe: mask 0.75, decoder 512 x 8 x 16 heads, norm_pix, AdamW (0.9, 0.95), wd 0.05,
  blr 1.5e-4 x batch/256, batch 4096, 40 warm-up epochs then cosine, crops 224 scale (0.2, 1)
  over the whole stored frame, bf16. Epochs: 400 over the frames of the EgoNet build (MAE's paper
  trains 400-1600 on ImageNet; the Vi-PRoM paper does not say; our choice, BUILD_NOTES.md); the
  steps are set at run start from `data_dir/manifest.json` (`resolve_config`).
"""

import ml_collections

from vipro_jax.methods.common import base_config


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
  """The MAE pre-training config of one variant.

  Args:
    variant: "tiny" or "paper" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = base_config()
  c.method = "mae"
  c.mae = ml_collections.ConfigDict(
    dict(mask_ratio=0.75, decoder_dim=512, decoder_depth=8, decoder_heads=16, norm_pix=True)
  )
  c.optim.update(name="adamw", base_lr=1.5e-4, b1=0.9, b2=0.95, weight_decay=0.05)
  c.model.update(
    arch="vit_base_patch16",
    global_pool="token",
    pos_embed_init="sincos",
    freeze_pos_embed=True,
    patch_size=0,
  )
  if variant == "tiny":
    c.batch_size = 16
    c.num_steps = 40
    c.log_every = 5
    c.checkpoint_every = 40
    c.model.update(arch="vit_tiny_patch16", patch_size=8, depth=3)  # 3 of its 12 blocks
    c.mae.update(decoder_dim=32, decoder_depth=1, decoder_heads=2)
    c.data.update(source="synthetic", image_size=40)
    c.aug.update(out_size=32)
    c.optim.update(base_lr=1e-3 * 256 / 16, warmup_steps=4)  # lr 1e-3
  elif variant == "paper":
    c.epochs, c.warmup_epochs = 400, 40
    c.batch_size = 4096
    c.num_steps = 0  # epochs x (frames in the build // batch), set at run start (resolve_config)
    c.log_every = 50
    c.checkpoint_every = 2000
    c.model.update(dtype="bfloat16")
    c.data.update(source="records", image_size=224, resize_size=256, num_workers=16, num_examples=0)
    c.aug.update(out_size=224, crop_scale=(0.2, 1.0))
  else:
    raise ValueError(f"unknown variant {variant!r}: expected tiny or paper")
  return c
