"""Pseudo-labels for Vi-PRoM's visual-semantics loss (vipro_jax/data/pseudo_labels.py).

  python -m experiments.pseudo_labels --teacher=torchvision:resnet101:FILE --data=DIR --output=OUT
  python -m experiments.pseudo_labels --teacher=kmeans:1000 --kmeans_encoder=vipro:STAGE1/encoder \\
      --data=DIR --output=OUT
"""

from __future__ import annotations

import json
import os
import sys

from absl import app, flags

FLAGS = flags.FLAGS


def define_flags() -> None:
  """The command-line flags; defined only when run as a script, so that importing this module (the
  tests, other entry points) registers nothing in absl's global flag namespace."""
  flags.DEFINE_string("teacher", None, "torchvision:ARCH:FILE (ImageNet classifier) or kmeans:K.")
  flags.DEFINE_string("data", None, "Record set directory (EgoNet or image folder).")
  flags.DEFINE_string("output", None, "Output directory for labels.npz / labels.json.")
  flags.DEFINE_string("kmeans_encoder", "", "Encoder spec whose features k-means clusters.")
  flags.DEFINE_integer("topk", 5, "Top-k probabilities stored per frame.", lower_bound=1)
  flags.DEFINE_integer("batch_size", 64, "Frames per forward pass.", lower_bound=1)
  flags.DEFINE_integer("kmeans_iters", 20, "Lloyd iterations.", lower_bound=1)
  flags.DEFINE_integer(
    "kmeans_fit_max", 200_000, "At most this many frames fit the centroids.", lower_bound=1
  )
  flags.DEFINE_integer("seed", 0, "Seed of the k-means fit.")
  flags.DEFINE_integer(
    "image_size", 0, "Override the teacher's input size (0 = the teacher's own)."
  )
  flags.DEFINE_bool("no_progress", False, "Disable progress bars.")


def main(argv):
  """Pseudo-labels the ``--data`` records with ``--teacher`` (classifier or k-means).

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  for name in ("teacher", "data", "output"):
    if not FLAGS[name].value:
      raise app.UsageError(f"--{name} is required")
  if not os.path.isdir(FLAGS.data):  # before jax: a failing run reads and writes nothing
    raise FileNotFoundError(f"--data={FLAGS.data!r} is not a directory")
  from vipro_jax.data import pseudo_labels

  try:
    meta = pseudo_labels.label_dataset(
      FLAGS.teacher,
      FLAGS.data,
      FLAGS.output,
      kmeans_encoder=FLAGS.kmeans_encoder,
      topk=FLAGS.topk,
      batch_size=FLAGS.batch_size,
      kmeans_iters=FLAGS.kmeans_iters,
      kmeans_fit_max=FLAGS.kmeans_fit_max,
      seed=FLAGS.seed,
      image_size=FLAGS.image_size or None,
      progress=not FLAGS.no_progress,
    )
  except pseudo_labels.TeacherError as e:
    print(f"pseudo_labels: {e}", file=sys.stderr)
    sys.exit(2)
  print(json.dumps({k: meta[k] for k in ("num_rows", "num_classes", "kind", "teacher")}))


if __name__ == "__main__":
  define_flags()
  from vipro_jax import cli

  cli.run(main)
