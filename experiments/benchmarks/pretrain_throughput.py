"""Images/s of one pre-training step per method (the jitted `train_step` of vipro_jax.methods,
augmentation included, data already on device).

  python -m experiments.benchmarks.pretrain_throughput --methods=mocov3,vipro,mae,r3m,supervised \\
      --arch=resnet50 --image_size=224 --batch_size=32 --steps=5 [--dtype=bfloat16] [--json=OUT]

"Images" are input images per step: MoCo-v3 counts each image once (it makes two views and runs
four encoder passes: base and momentum on both views); Vi-PRoM counts clip frames (B x N); R3M
counts B x 5 frames; MAE and supervised count B. Each method uses its `paper` config with the
architecture, batch, image size and dtype overridden, synthetic uint8 data, and all local devices
(batch sharded on "data", state replicated, as the trainer does). Timing: compile + warm-up step
excluded, then `--steps` steps with `block_until_ready`.
"""

from __future__ import annotations

import importlib
import json
import time

import jax
import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_list("methods", ["mocov3", "vipro", "mae", "r3m", "supervised"], "Methods to time.")
flags.DEFINE_string("arch", "resnet50", "Backbone for the ResNet methods.")
flags.DEFINE_string("vit_arch", "vit_base_patch16", "Backbone for MAE.")
flags.DEFINE_integer("image_size", 224, "Crop size fed to the network (stored frames are 1.15x).")
flags.DEFINE_integer(
  "batch_size", 32, "Global batch (images; clips for vipro / r3m: see docstring)."
)
flags.DEFINE_integer("steps", 5, "Timed steps after warm-up.")
flags.DEFINE_string("dtype", "float32", "Compute dtype: float32 | bfloat16.")
flags.DEFINE_integer("width", 64, "ResNet width (64 = the real model).")
flags.DEFINE_string("json", "", "Write the results to this JSON file.")


def _config(method: str):
  cfg = importlib.import_module(f"experiments.configs.{method}").get_config("paper")
  cfg.batch_size = FLAGS.batch_size
  cfg.num_steps = 1000
  cfg.optim.warmup_steps = 10
  cfg.data.source = "synthetic"
  cfg.data.image_size = int(round(FLAGS.image_size * 1.15))
  cfg.aug.out_size = FLAGS.image_size
  cfg.model.dtype = FLAGS.dtype
  if cfg.model.arch.startswith("vit"):  # MAE
    cfg.model.arch = FLAGS.vit_arch
  else:
    cfg.model.arch, cfg.model.width = FLAGS.arch, FLAGS.width
  own = cfg[method]  # the method's section: the synthetic data matches its heads
  for key in ("num_classes", "lang_dim"):
    if key in own:
      cfg.data[key] = own[key]
  return cfg


def images_per_batch(batch: dict) -> int:
  """Images in one batch of a method (every frame of every clip for the video methods).

  Args:
    batch: one batch of its data (``"frames"`` [B, N, ...] for vipro/r3m, else ``"image"``).

  Returns:
    The image count.
  """
  if "frames" in batch:
    return int(np.prod(batch["frames"].shape[:2]))
  return int(batch["image"].shape[0])


def time_method(method: str) -> dict:
  """Times the method's jitted train step (sizes and dtype from the flags) on one batch.

  Args:
    method: a `vipro_jax.methods.get` name.

  Returns:
    The row: method, arch, image_size, batch_images, dtype, step_s (mean over ``--steps``),
    images_per_s, compile_s, loss, device, num_devices.
  """
  from vipro_jax import methods
  from vipro_jax.train import loop, sharding

  cfg = _config(method)
  built = methods.get(method)(cfg)
  mesh = sharding.make_mesh()
  batch = next(built.make_data())
  built.validate(batch)
  state = loop.init_state(built, cfg, batch, mesh)
  step = loop.make_train_step(built, mesh)
  sb = sharding.shard_batch(batch, mesh)
  t0 = time.perf_counter()
  state, metrics, _ = step(state, sb)
  jax.block_until_ready(metrics)
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(FLAGS.steps):
    state, metrics, _ = step(state, sb)
  jax.block_until_ready((state, metrics))
  dt = (time.perf_counter() - t0) / FLAGS.steps
  n = images_per_batch(batch)
  return {
    "method": method,
    "arch": cfg.model.arch,
    "image_size": FLAGS.image_size,
    "batch_images": n,
    "dtype": FLAGS.dtype,
    "step_s": dt,
    "images_per_s": n / dt,
    "compile_s": compile_s,
    "loss": float(metrics["loss"]),
    "device": jax.devices()[0].device_kind,
    "num_devices": jax.device_count(),
  }


def main(argv):
  """Prints one JSON row per ``--methods`` entry (and writes them to ``--json`` when set).

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  rows = []
  for m in FLAGS.methods:
    r = time_method(m)
    rows.append(r)
    print(json.dumps(r), flush=True)
  if FLAGS.json:
    with open(FLAGS.json, "w") as f:
      json.dump(rows, f, indent=2)


if __name__ == "__main__":
  app.run(main)
