"""MoCo-v3 pre-training (Vi-PRoM stage 1). `--config=experiments/configs/mocov3.py:VARIANT`.

Variants:
- `tiny`: ResNet-10 at width 8, 32-px crops of 40-px synthetic images, batch 16, 60 steps (a
  minute or two of CPU on 2 cores, most of it compiling; 3 min wall on a loaded machine,
  docs/measurements.md); the loss falls below chance (4T log B).
- `quickstart`: `tiny`'s recipe at T = 0.2 on EgoNet records, ResNet-10 width 16 at 48 px, 150
  steps.
- `paper`: MoCo-v3's R50 100-epoch recipe (docs/pretraining.md) on EgoNet records: batch 4096, LARS
  base lr 0.6 x batch/256, wd 1e-6, 10 warm-up epochs then cosine, T = 1.0, m 0.99 -> 1, crops 224
  scale (0.2, 1) drawn over the whole stored frame, zero-init last BN, bf16 compute. 100 epochs
  (10 warm-up) of the frames the build actually holds: the steps are set at run start from
  `data_dir/manifest.json` (`resolve_config`; the paper's EgoNet: ~1.5 M frames -> 36 k steps);
  set `--config.data.data_dir`.
"""

import ml_collections

from vipro_jax.methods.common import base_config


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
  """The MoCo-v3 pre-training config of one variant.

  Args:
    variant: "tiny", "quickstart" or "paper" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = base_config()
  c.method = "mocov3"
  c.mocov3 = ml_collections.ConfigDict(
    dict(proj_hidden=4096, dim=256, pred_hidden=4096, temperature=1.0, momentum=0.99)
  )
  c.optim.update(name="lars", base_lr=0.6, weight_decay=1e-6, momentum=0.9, trust_coefficient=0.001)
  if variant == "tiny":
    # Tiny: visible learning within 60 steps needs a faster recipe than 100 epochs' worth:
    # T = 0.1, m0 = 0.9, LARS lr 20 (LARS moves each tensor by ~lr x 0.001 of its norm per step).
    # At T = 0.2 the 60-step loss ratio sat near the check's 0.9 and moved across it with XLA's
    # CPU options (0.84-0.92); at T = 0.1 it is about 0.71.
    c.batch_size = 16
    c.num_steps = 60
    c.log_every = 5
    c.checkpoint_every = 60
    c.model.update(arch="resnet10", width=8)
    c.mocov3.update(proj_hidden=64, dim=32, pred_hidden=64, temperature=0.1, momentum=0.9)
    c.data.update(source="synthetic", image_size=40)
    # Crops over the whole 40-px image at scale (0.2, 1) left the 60-step loss ratio at 0.88-0.92
    # (the check needs < 0.9); with ResNet-10, (0.35, 1) gives 0.91 and (0.6, 1) 0.84.
    c.aug.update(out_size=32, crop_scale=(0.6, 1.0))
    c.optim.update(base_lr=320.0, warmup_steps=5)  # lr 20 at batch 16
  elif variant == "quickstart":
    # The quick-start's stage 1: EgoNet records built from the offline corpus, a small ResNet-10
    # at 48 px, a few hundred steps (minutes on 2 CPU cores); `--config.data.data_dir` is set by
    # experiments.quickstart. `tiny`'s fast recipe (see above), at T = 0.2.
    c.batch_size = 32
    c.num_steps = 150
    c.log_every = 10
    c.checkpoint_every = 50
    c.model.update(arch="resnet10", width=16)
    c.mocov3.update(proj_hidden=128, dim=64, pred_hidden=128, temperature=0.2, momentum=0.9)
    # whole 64-px frames (the corpus is square); the crop box covers the whole frame on device
    c.data.update(source="records", data_dir="", image_size=64, num_workers=0, frame_shape=(64, 64))
    c.aug.update(out_size=48)
    c.optim.update(base_lr=160.0, warmup_steps=10)  # lr 20 at batch 32
  elif variant == "paper":
    c.epochs, c.warmup_epochs = 100, 10
    c.batch_size = 4096
    c.num_steps = 0  # epochs x (frames in the build // batch), set at run start (resolve_config)
    c.log_every = 50
    c.checkpoint_every = 2000
    c.model.update(arch="resnet50", width=64, zero_init_last_bn=True, dtype="bfloat16")
    c.data.update(
      source="records",
      data_dir="",
      image_size=224,
      resize_size=256,
      num_workers=16,
      num_examples=0,
    )
    c.aug.update(out_size=224, crop_scale=(0.2, 1.0))
  else:
    raise ValueError(f"unknown variant {variant!r}: expected tiny, quickstart or paper")
  return c
