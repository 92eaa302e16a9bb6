"""The frozen-encoder export every method writes at the end of training (what ``vipro:DIR`` specs
read): ``encoder.msgpack`` (``{"params", "batch_stats"}``) + ``encoder.json`` (arch, kwargs,
preprocess).
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
from flax import serialization

from vipro_jax import atomic_io
from vipro_jax.models import get_model

ENCODER_FILE = "encoder.msgpack"
META_FILE = "encoder.json"


def save_encoder(
  directory: str, arch: str, model_kwargs: dict, variables: dict, meta: dict | None = None
) -> str:
  """Writes an encoder export (``encoder.msgpack`` + ``encoder.json``) atomically.

  Args:
    directory: output directory (created).
    arch: registered model name.
    model_kwargs: its keyword arguments (``dtype`` and ``bn_axis_name`` are dropped: the
      evaluator chooses the compute dtype).
    variables: ``{"params", "batch_stats"}`` (batch_stats may be absent).
    meta: extra metadata; ``preprocess`` defaults to the protocol's 256 / 224 ImageNet transform.

  Returns:
    ``directory``.
  """
  os.makedirs(directory, exist_ok=True)
  variables = jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), dict(variables))
  variables.setdefault("batch_stats", {})
  # The export is for frozen evaluation: compute dtype is the evaluator's choice, not the trainer's.
  model_kwargs = {k: v for k, v in dict(model_kwargs).items() if k not in ("dtype", "bn_axis_name")}
  model = get_model(arch, **model_kwargs)
  meta = dict(meta or {})
  meta.update(
    arch=arch, model_kwargs=model_kwargs, num_features=int(getattr(model, "num_features", -1))
  )
  meta.setdefault(
    "preprocess",
    {
      "image_size": 224,
      "resize_size": 256,
      "mean": [0.485, 0.456, 0.406],
      "std": [0.229, 0.224, 0.225],
      "value_range": 255.0,
    },
  )
  atomic_io.write_bytes(
    os.path.join(directory, ENCODER_FILE), serialization.msgpack_serialize(variables)
  )
  atomic_io.write_bytes(
    os.path.join(directory, META_FILE), json.dumps(meta, indent=2, default=str).encode()
  )
  return directory


def load_exported_encoder(directory: str):
  """Loads an export written by `save_encoder`, rebuilding the model with
  `vipro_jax.models.get_model`.

  Args:
    directory: an export directory, or a training workdir holding one under ``encoder/``.

  Returns:
    ``(model, variables, meta)``; FileNotFoundError when ``directory`` holds no export.
  """
  if os.path.isdir(os.path.join(directory, "encoder")) and not os.path.exists(
    os.path.join(directory, META_FILE)
  ):
    directory = os.path.join(directory, "encoder")  # a training workdir
  meta_path = os.path.join(directory, META_FILE)
  if not os.path.exists(meta_path):
    raise FileNotFoundError(
      f"no exported encoder in {directory}: expected {META_FILE} and {ENCODER_FILE} "
      "(written at the end of `python -m experiments.pretrain`)"
    )
  with open(meta_path) as f:
    meta = json.load(f)
  with open(os.path.join(directory, ENCODER_FILE), "rb") as f:
    variables = serialization.msgpack_restore(f.read())
  model = get_model(meta["arch"], **meta.get("model_kwargs", {}))
  return model, variables, meta
