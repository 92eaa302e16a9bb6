r"""Embed every frame of a record set with a frozen encoder.

    python -m experiments.extract_features --encoder=SPEC --data=DIR --output=FILE.npz \
        [--batch_size=64] [--dtype=float32|bfloat16] [--image_size=0] [--allow_torchscript] \
        [--num_workers=0]

Contract
--------
* ``--encoder``: any spec of ``vipro_jax.convert.load_encoder`` (``scratch:ARCH``, ``vipro:DIR``,
  ``torchvision:ARCH:FILE``, ``mocov3:FILE``, ...). ``--data``: an EgoNet or image-folder build
  (``data_prep.build_egonet`` / ``build_imagefolder``).
* One ordered pass (dataset order: record r, frame f at flat index ``r * F + f``) through
  ``vipro_jax.data.frame_loader(num_epochs=1, shuffle=False, drop_remainder=False, crop="center")``.
  The host decodes each frame and resizes its shorter side to the encoder's
  ``preprocess.resize_size`` (area-style shrink), then takes the centre ``resize_size`` square;
  ``make_embed_fn`` then centre-crops ``preprocess.image_size`` and normalises: the protocol's
  resize-256 / centre-crop-224 transform (docs/protocol.md) scaled to the checkpoint.
  The last, smaller batch is padded to ``batch_size`` (one compile) and the padding dropped.
* Output ``FILE.npz`` (written atomically: ``FILE.npz.tmp`` then rename): ``record_ids`` str[N],
  ``frame_index`` int32[N], ``features`` f32[N, D], ``labels`` int32[N] (image folders only), and
  ``meta`` (a JSON string: spec, data dir, preprocess, num_features, dtype, count).
* A bad spec raises ``ValueError`` listing the valid forms; a missing data dir or a directory that
  is not a build raises ``FileNotFoundError`` / ``ValueError`` naming the path, before any compile.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

DTYPES = ("float32", "bfloat16")


def _check_data_dir(data_dir: str):
  from vipro_jax.data.loaders import DatasetIndex

  if not data_dir:
    raise ValueError("--data is required (an EgoNet or image-folder build directory)")
  if not os.path.isdir(data_dir):
    raise FileNotFoundError(f"--data={data_dir!r}: no such directory")
  try:
    return DatasetIndex(data_dir)
  except FileNotFoundError as e:
    raise FileNotFoundError(
      f"--data={data_dir!r} is not a record build (data_prep.build_egonet / "
      f"build_imagefolder write a manifest there): {e}"
    ) from e


def extract_features(
  encoder: str,
  data_dir: str,
  output: str,
  *,
  batch_size: int = 64,
  dtype: str = "float32",
  image_size: int = 0,
  allow_torchscript: bool = False,
  num_workers: int = 0,
  seed: int = 0,
  progress: bool = True,
) -> dict[str, Any]:
  """Embeds every stored frame of ``data_dir`` with ``encoder``; writes ``output``; returns the
  arrays written (see the module docstring)."""
  import jax.numpy as jnp
  from tqdm import tqdm

  from vipro_jax.convert import load_encoder, make_embed_fn
  from vipro_jax.convert.spec import parse_spec
  from vipro_jax.data import frame_loader

  if batch_size < 1:
    raise ValueError(f"--batch_size must be >= 1, got {batch_size}")
  if dtype not in DTYPES:
    raise ValueError(f"--dtype={dtype!r}: expected one of {DTYPES}")
  if not output.endswith(".npz"):
    raise ValueError(f"--output={output!r}: must end with .npz")
  parse_spec(encoder)  # a bad spec fails here, before the data is touched
  index = _check_data_dir(data_dir)
  out_dir = os.path.dirname(os.path.abspath(output))
  os.makedirs(out_dir, exist_ok=True)

  options: dict[str, Any] = {}
  if image_size:
    options["image_size"] = int(image_size)
  if dtype != "float32":
    options["dtype"] = jnp.bfloat16
  model, variables, pre = load_encoder(
    encoder, seed=seed, allow_torchscript=allow_torchscript, **options
  )
  embed = make_embed_fn(model, variables, pre)
  size = int(pre.resize_size)

  total = index.num_records * index.frames_per_record
  it = frame_loader(
    data_dir,
    batch_size,
    size,
    seed=0,
    resize_size=size,
    crop="center",
    num_epochs=1,
    shuffle=False,
    drop_remainder=False,
    with_ids=True,
    process_index=0,
    process_count=1,
    num_workers=num_workers,
  )
  ids, frames, feats, labels = [], [], [], []
  with tqdm(total=total, desc=f"features {encoder}", unit="frame", disable=not progress) as bar:
    for batch in it:
      x = batch["image"]
      n = x.shape[0]
      if n < batch_size:  # pad the last batch: one compiled shape
        x = np.concatenate([x, np.zeros((batch_size - n,) + x.shape[1:], x.dtype)])
      f = np.asarray(embed(x))[:n]
      if not np.all(np.isfinite(f)):
        raise FloatingPointError(
          f"{encoder}: non-finite features for records {list(batch['record_id'][:3])}..."
        )
      feats.append(f.astype(np.float32))
      ids.append(np.asarray(batch["record_id"]).astype(str))
      frames.append(np.asarray(batch["frame_index"], np.int32))
      if "label" in batch:
        labels.append(np.asarray(batch["label"], np.int32))
      bar.update(n)
  result = {
    "record_ids": np.concatenate(ids),
    "frame_index": np.concatenate(frames),
    "features": np.concatenate(feats),
  }
  if labels:
    result["labels"] = np.concatenate(labels)
  if len(result["features"]) != total:
    raise RuntimeError(
      f"{data_dir}: embedded {len(result['features'])} frames, the manifest counts {total}"
    )
  meta = {
    "encoder": encoder,
    "data_dir": os.path.abspath(data_dir),
    "kind": index.kind,
    "num_frames": total,
    "frames_per_record": index.frames_per_record,
    "num_features": int(result["features"].shape[1]),
    "dtype": dtype,
    "preprocess": pre.to_dict(),
  }
  tmp = output + ".tmp"
  with open(tmp, "wb") as fh:
    np.savez(fh, **result, meta=np.asarray(json.dumps(meta)))
  os.replace(tmp, output)
  result["meta"] = meta
  return result


def main(argv):
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  from absl import flags

  F = flags.FLAGS
  r = extract_features(
    F.encoder,
    F.data,
    F.output,
    batch_size=F.batch_size,
    dtype=F.dtype,
    image_size=F.image_size,
    allow_torchscript=F.allow_torchscript,
    num_workers=F.num_workers,
    seed=F.seed,
  )
  print(
    f"wrote {F.output}: {r['features'].shape[0]} frames x {r['features'].shape[1]} features "
    f"({r['meta']['kind']}, encoder {F.encoder})"
  )


if __name__ == "__main__":
  from absl import app, flags

  flags.DEFINE_string(
    "encoder", None, "encoder spec (vipro_jax.convert.load_encoder)", required=True
  )
  flags.DEFINE_string("data", None, "EgoNet or image-folder build directory", required=True)
  flags.DEFINE_string("output", None, "output .npz", required=True)
  flags.DEFINE_integer("batch_size", 64, "frames per forward")
  flags.DEFINE_enum("dtype", "float32", list(DTYPES), "compute dtype (bfloat16 on accelerators)")
  flags.DEFINE_integer(
    "image_size", 0, "encoder input size option (ViT: resample positions); 0 = native"
  )
  flags.DEFINE_bool("allow_torchscript", False, "allow TorchScript checkpoints (they execute code)")
  flags.DEFINE_integer("num_workers", 0, "grain decode processes (0 = in this thread)")
  flags.DEFINE_integer("seed", 0, "seed of scratch:ARCH initialisation")
  app.run(main)
