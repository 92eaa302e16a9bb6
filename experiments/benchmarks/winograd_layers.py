"""Batch-1 time of each ResNet stride-1 3x3 layer shape, XLA's direct convolution vs Winograd
F(2x2, 3x3) (`vipro_jax.deploy.winograd`), both with bias + ReLU and the policy's CPU kernels.

    python -m experiments.benchmarks.winograd_layers [--reps=60] [--batch=1]

Shapes: ResNet-18/34/50's stride-1 3x3 layers at 224 px input (56x56x64 ... 7x7x512). Each
repetition runs every (shape, method) once in a new random order; printed: median ms, the ratio
direct / Winograd (> 1: Winograd faster), the rate counted as direct-convolution FLOPs, and the
maximum difference relative to the output's largest magnitude. Timing lives here, never in tests.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

SHAPES = ((56, 64), (28, 128), (14, 256), (7, 512))  # (side, channels in = out)


def main():
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--reps", type=int, default=60)
  ap.add_argument("--batch", type=int, default=1)
  args = ap.parse_args()

  import jax
  import jax.numpy as jnp

  from vipro_jax.deploy import CPU_KERNELS
  from vipro_jax.deploy.winograd import winograd_conv3x3, winograd_kernel

  opts = CPU_KERNELS["xla"] if jax.default_backend() == "cpu" else None

  def direct(x, w, b):
    y = jax.lax.conv_general_dilated(
      x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return jax.nn.relu(y + b)

  def winograd(x, u, b):
    return jax.nn.relu(winograd_conv3x3(x, u) + b)

  rng = np.random.default_rng(0)
  cases, err = [], {}
  for side, c in SHAPES:
    x = jnp.asarray(rng.standard_normal((args.batch, side, side, c), np.float32))
    w = (rng.standard_normal((3, 3, c, c)) / np.sqrt(9 * c)).astype(np.float32)
    u = jnp.asarray(winograd_kernel(w))
    w, b = jnp.asarray(w), jnp.asarray(rng.standard_normal(c).astype(np.float32))
    fd = jax.jit(direct, compiler_options=opts)
    fw = jax.jit(winograd, compiler_options=opts)
    want, got = np.asarray(fd(x, w, b)), np.asarray(fw(x, u, b))
    err[(side, c)] = float(np.abs(got - want).max() / np.abs(want).max())
    cases.append(((side, c, "direct"), fd, (x, w, b)))
    cases.append(((side, c, "winograd"), fw, (x, u, b)))
  times = {k: [] for k, _, _ in cases}
  for _ in range(args.reps):
    for i in rng.permutation(len(cases)):
      k, f, a = cases[i]
      t = time.perf_counter()
      f(*a).block_until_ready()
      times[k].append(time.perf_counter() - t)
  print(
    f"batch {args.batch}, {args.reps} shuffled reps, jax {jax.__version__} on "
    f"{jax.devices()[0].platform}\n\n{'layer':>12s} {'direct ms':>10s} {'winograd ms':>12s} "
    f"{'direct / winograd':>18s} {'direct GFLOP/s':>15s} {'winograd GFLOP/s-eq':>20s} "
    f"{'max rel diff':>13s}"
  )
  for side, c in SHAPES:
    td = float(np.median(times[(side, c, "direct")]))
    tw = float(np.median(times[(side, c, "winograd")]))
    flops = 2 * 9 * args.batch * side * side * c * c
    print(
      f"{f'{side}x{side}x{c}':>12s} {td * 1e3:10.3f} {tw * 1e3:12.3f} {td / tw:17.2f}x "
      f"{flops / td / 1e9:15.0f} {flops / tw / 1e9:20.0f} {err[(side, c)]:13.1e}"
    )


if __name__ == "__main__":
  main()
