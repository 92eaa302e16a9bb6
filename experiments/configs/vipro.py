"""Vi-PRoM stage 2 (pseudo-labels + frame order on a MoCo-v3 backbone).
`--config=experiments/configs/vipro.py:VARIANT --config.vipro.init_from=STAGE1_WORKDIR/encoder`.

Variants:
- `tiny`: ResNet-10 width 8, 32-px crops of 40-px synthetic clips of N = 3 frames, batch 8 clips,
  6 pseudo-classes (the synthetic shapes); `init_from` "" unless given (the tests pass a tiny
  MoCo-v3 export).
- `quickstart`: ResNet-10 width 16, 48 px, offline EgoNet clips + k-means pseudo-labels (16) per
  frame.
- `paper`: EgoNet clips (N = 3 stored frames per 1-s clip), ResNet-50 from the stage-1 export,
  1000 ImageNet pseudo-classes from the ResNet-101 teacher (`experiments.pseudo_labels`), one per
  frame (Eq. 2 labels every x_i), lambda = 0.33. The paper gives no optimiser for this stage: SGD
  momentum 0.9, base lr 0.05 x batch/256, wd 1e-4, cosine, 20 epochs (1 warm-up) over the clips of
  the build (steps set at run start from `data_dir/manifest.json`, `resolve_config`), batch 512
  clips (1536 frames) is our choice (BUILD_NOTES.md).
- Frame order head h2 (`vipro.order_head`): "set" (default) reads the whole shuffled clip;
  "frame" is the literal single-frame head of Eq. 3 (it cannot beat chance on 1-s clips).
- Table V ablation: `--config.vipro.use_vs=False` or `--config.vipro.use_td=False`.
"""

import ml_collections

from vipro_jax.methods.common import base_config


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
  """The Vi-PRoM stage-2 config of one variant.

  Args:
    variant: "tiny", "quickstart" or "paper" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = base_config()
  c.method = "vipro"
  c.vipro = ml_collections.ConfigDict(
    dict(
      init_from="",
      num_classes=1000,
      num_frames=3,
      td_weight=0.33,
      use_vs=True,
      use_td=True,
      shared_crop=True,
      per_frame_labels=False,
      order_head="set",
      order_hidden=256,
    )
  )
  c.optim.update(name="sgd", base_lr=0.05, weight_decay=1e-4, momentum=0.9)
  c.aug.update(crop_scale=(0.35, 1.0))
  if variant == "tiny":
    c.batch_size = 8
    c.num_steps = 40
    c.log_every = 5
    c.checkpoint_every = 40
    c.model.update(arch="resnet10", width=8)
    c.vipro.update(num_classes=6, order_hidden=32)
    c.data.update(source="synthetic", image_size=40, num_classes=6)
    c.aug.update(out_size=32)
    # lr 0.05 x 8 / 256 x 8 = 0.0125: a tiny MoCo-v3 export (LARS lr 20) gives large features,
    # so the pseudo-label loss starts high (~9-14) and diverges at lr 0.05; at 0.0125 it falls.
    c.optim.update(base_lr=0.05 * 8, warmup_steps=2)
  elif variant == "quickstart":
    # The quick-start's stage 2: clips of the offline EgoNet, k-means pseudo-labels, the stage-1
    # export of mocov3.py:quickstart; the paths are set by experiments.quickstart.
    c.batch_size = 16
    c.num_steps = 100
    c.log_every = 10
    c.checkpoint_every = 50
    c.model.update(arch="resnet10", width=16)
    c.vipro.update(num_classes=16, per_frame_labels=True, order_hidden=64)
    c.data.update(
      source="records",
      data_dir="",
      image_size=64,
      num_workers=0,
      pseudo_labels="",
      pseudo_mode="hard",
      frame_shape=(64, 64),
    )
    c.aug.update(out_size=48)
    c.optim.update(base_lr=0.05 * 32, warmup_steps=5)
  elif variant == "paper":
    c.epochs, c.warmup_epochs = 20, 1
    c.batch_size = 512
    c.num_steps = 0  # epochs x (clips in the build // batch), set at run start (resolve_config)
    c.log_every = 50
    c.checkpoint_every = 2000
    c.model.update(arch="resnet50", width=64, dtype="bfloat16")
    c.data.update(
      source="records",
      image_size=224,
      resize_size=256,
      num_workers=16,
      pseudo_labels="",
      pseudo_mode="hard",
      num_examples=0,
    )
    c.vipro.update(per_frame_labels=True)
    c.aug.update(out_size=224)
  else:
    raise ValueError(f"unknown variant {variant!r}: expected tiny, quickstart or paper")
  return c
