r"""Embed every frame of a record set with a frozen encoder
(``vipro_jax.evaluation.features.extract_features``).

    python -m experiments.extract_features --encoder=SPEC --data=DIR --output=FILE.npz \
        [--batch_size=64] [--dtype=float32|bfloat16] [--image_size=0] [--allow_torchscript] \
        [--num_workers=0] [--forward=deployed|plain]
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
  import os

  from absl import flags

  F = flags.FLAGS
  # Path checks before jax: a failing run reads and writes nothing.
  if not os.path.isdir(F.data):
    raise FileNotFoundError(f"--data={F.data!r} is not a directory")
  if not F.output.endswith(".npz"):
    raise ValueError(f"--output={F.output!r} must end in .npz")
  if not os.path.isdir(os.path.dirname(os.path.abspath(F.output))):
    raise FileNotFoundError(f"--output={F.output!r}: its directory does not exist")
  from vipro_jax import convert
  from vipro_jax.evaluation import features

  convert.parse_spec(F.encoder)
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
    forward=F.forward,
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
  flags.DEFINE_integer("batch_size", 64, "frames per forward", lower_bound=1)
  flags.DEFINE_enum(
    "dtype", "float32", ["float32", "bfloat16"], "compute dtype (bfloat16 on accelerators)"
  )
  flags.DEFINE_integer(
    "image_size",
    0,
    "encoder input size option (ViT: resample positions); 0 = native",
    lower_bound=0,
  )
  flags.DEFINE_bool("allow_torchscript", False, "allow TorchScript checkpoints (they execute code)")
  flags.DEFINE_integer(
    "num_workers", 0, "grain decode processes (0 = in this thread)", lower_bound=0
  )
  flags.DEFINE_integer("seed", 0, "seed of scratch:ARCH initialisation")
  flags.DEFINE_enum(
    "forward",
    "deployed",
    ["deployed", "plain"],
    "deployed: vipro_jax.deploy's forward (BatchNorm folded for ResNets; on a CPU XLA's kernels "
    "and Winograd 3x3s); plain: the model's own (the same features up to float rounding)",
  )
  from vipro_jax import cli

  cli.run(main)
