"""Encoders from any source behind one spec string (`load_encoder`, `make_embed_fn`, `Preprocess`;
forms in `vipro_jax.convert.spec.load_encoder`), Table VI templates (`OFFICIAL_ENCODERS`), and
per-format importers (``torchvision``, ``vit``, ``clip``; safe reading in ``common``).
"""

from vipro_jax.convert.common import CheckpointMismatchError, UnsafeCheckpointError
from vipro_jax.convert.official import OFFICIAL_ENCODERS, official_spec
from vipro_jax.convert.spec import SPEC_FORMS, Preprocess, load_encoder, make_embed_fn, parse_spec

__all__ = [
  "CheckpointMismatchError",
  "UnsafeCheckpointError",
  "OFFICIAL_ENCODERS",
  "official_spec",
  "SPEC_FORMS",
  "Preprocess",
  "load_encoder",
  "make_embed_fn",
  "parse_spec",
]
