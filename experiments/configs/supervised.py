"""Supervised classification pre-training (ImageNet-supervised baseline).
`--config=experiments/configs/supervised.py:VARIANT`.

Variants:
- `tiny`: ResNet-10 width 8, 6-class synthetic shapes, 32-px crops, batch 16.
- `paper`: torchvision's ResNet-50 recipe on an ImageNet image folder (data_prep): SGD momentum
  0.9, lr 0.1 x batch/256, wd 1e-4, 90 epochs cosine with 5 warm-up epochs, batch 1024,
  RandomResizedCrop 224 (0.08, 1) over the whole image + flip. Images reach the device at short
  side 256, padded to 384 x 384 (aspect up to 3:2 either way kept at short side 256). The steps are
  set at run start from the image folder's `manifest.json` (`resolve_config`).
"""

import ml_collections

from vipro_jax.methods.common import base_config


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
  """The supervised pre-training config of one variant.

  Args:
    variant: "tiny" or "paper" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = base_config()
  c.method = "supervised"
  c.supervised = ml_collections.ConfigDict(dict(num_classes=1000, label_smoothing=0.0))
  c.optim.update(name="sgd", base_lr=0.1, weight_decay=1e-4, momentum=0.9)
  c.aug.update(crop_scale=(0.08, 1.0))
  if variant == "tiny":
    c.batch_size = 16
    c.num_steps = 40
    c.log_every = 5
    c.checkpoint_every = 40
    c.model.update(arch="resnet10", width=8)
    c.supervised.update(num_classes=6)
    c.data.update(source="synthetic", image_size=40, num_classes=6)
    c.aug.update(out_size=32, crop_scale=(0.35, 1.0))
    c.optim.update(base_lr=0.1 * 16, warmup_steps=2)  # lr 0.1
  elif variant == "paper":
    c.epochs, c.warmup_epochs = 90, 5
    c.batch_size = 1024
    c.num_steps = 0  # epochs x (images // batch), set at run start (resolve_config)
    c.log_every = 50
    c.checkpoint_every = 2000
    c.model.update(arch="resnet50", width=64, dtype="bfloat16")
    c.data.update(
      source="records",
      image_size=224,
      resize_size=256,
      num_workers=16,
      num_examples=0,
      frame_shape=(384, 384),
    )
    c.aug.update(out_size=224)
  else:
    raise ValueError(f"unknown variant {variant!r}: expected tiny or paper")
  return c
