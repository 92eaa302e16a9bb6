"""The paper's Table VI ("official models") as encoder-spec templates: ``OFFICIAL_ENCODERS[row] =
(spec template, description)`` and `official_spec(row, path)`.
"""

from __future__ import annotations

OFFICIAL_ENCODERS: dict[str, tuple[str, str]] = {
  "IN-sup": ("torchvision:resnet50:{path}", "ImageNet Supervised ResNet-50 (torchvision)"),
  "MDETR": ("torchvision:resnet101:{path}", "MDETR ResNet-101 backbone (backbone.0.body.*)"),
  "CLIP": ("clip:{path}", "CLIP RN50 image tower (attention-pooled embedding)"),
  "MAE": ("mae:{path}", "MAE ViT-B/16, ImageNet (class token)"),
  "MVP": ("mvp:{path}", "MVP ViT-L/16, Ego4D+ (class token)"),
  "MoCo-v3": ("mocov3:{path}", "MoCo-v3 ResNet-50, ImageNet"),
  "R3M": ("r3m:{path}", "R3M ResNet-50, Ego4D"),
}

# The paper's numbers for these rows (Table VI, Kitchen / MetaWorld success %), for the tables.
PAPER_TABLE_VI = {
  "IN-sup": (16.5, 51.9),
  "MDETR": (19.8, 59.5),
  "CLIP": (11.0, 53.0),
  "MAE": (11.4, 50.3),
  "MVP": (11.4, 53.2),
  "MoCo-v3": (31.1, 54.1),
  "Vi-PRoM": (43.8, 63.5),
}


def official_spec(row: str, path: str) -> str:
  """``official_spec("MDETR", "/ckpt/mdetr.pth") -> "torchvision:resnet101:/ckpt/mdetr.pth"``.

  Expected files: IN-sup torchvision ``resnet50-0676ba61.pth`` / ``resnet50-19c8e357.pth``; MDETR
  ``pretrained_resnet101_checkpoint.pth``; CLIP OpenAI ``RN50.pt`` (TorchScript: needs
  ``allow_torchscript=True``) or an open_clip / converted state dict; MAE
  ``mae_pretrain_vit_base.pth``; MVP ``mae_pretrain_egosoup_vit_large_256.pth`` (256 px); MoCo-v3
  ``r-50-1000ep.pth.tar`` / ``r-50-300ep.pth.tar``; R3M ``r3m_50/model.pt``.

  Args:
    row: a key of ``OFFICIAL_ENCODERS``, or ``"Vi-PRoM"`` (this project's export directory).
    path: the downloaded file (or export directory).

  Returns:
    The encoder spec; raises ValueError on an unknown row.
  """
  if row == "Vi-PRoM":
    return f"vipro:{path}"
  if row not in OFFICIAL_ENCODERS:
    raise ValueError(
      f"unknown official encoder {row!r}; valid: {list(OFFICIAL_ENCODERS) + ['Vi-PRoM']}"
    )
  return OFFICIAL_ENCODERS[row][0].format(path=path)
