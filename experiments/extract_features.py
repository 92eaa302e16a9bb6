r"""Embed every frame of a record set with a frozen encoder
(``vipro_jax.evaluation.features.extract_features``).

    python -m experiments.extract_features --encoder=SPEC --data=DIR --output=FILE.npz \
        [--batch_size=64] [--dtype=float32|bfloat16] [--image_size=0] [--allow_torchscript] \
        [--num_workers=0]
"""

from __future__ import annotations


def main(argv):
  """Embeds every frame of the flags' record set with the frozen encoder.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  from absl import flags

  from vipro_jax.evaluation import features

  F = flags.FLAGS
  r = features.extract_features(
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
  from absl import flags

  flags.DEFINE_string(
    "encoder", None, "encoder spec (vipro_jax.convert.load_encoder)", required=True
  )
  flags.DEFINE_string("data", None, "EgoNet or image-folder build directory", required=True)
  flags.DEFINE_string("output", None, "output .npz", required=True)
  flags.DEFINE_integer("batch_size", 64, "frames per forward")
  flags.DEFINE_enum(
    "dtype", "float32", ["float32", "bfloat16"], "compute dtype (bfloat16 on accelerators)"
  )
  flags.DEFINE_integer(
    "image_size", 0, "encoder input size option (ViT: resample positions); 0 = native"
  )
  flags.DEFINE_bool("allow_torchscript", False, "allow TorchScript checkpoints (they execute code)")
  flags.DEFINE_integer("num_workers", 0, "grain decode processes (0 = in this thread)")
  flags.DEFINE_integer("seed", 0, "seed of scratch:ARCH initialisation")
  from vipro_jax import cli

  cli.run(main)
