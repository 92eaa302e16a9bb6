"""Per-layer micro-benchmark: ResNet-50's convolutions in XLA CPU (several formulations) vs PyTorch.

    python -m experiments.investigations.conv_variants [--batch=16] [--reps=5] [--mode=fwd|train]
        [--variants=lax,shift9,...] [--layers=all|3x3|1x1|stem]

For every distinct convolution of ResNet-50 (stem 7x7, the 3x3s of each stage with and without
stride, the 1x1s) and each formulation, times the forward (``mode=fwd``) or forward + both
gradients (input and kernel; ``mode=train``) under ``jit``, alternating with PyTorch channels_last
(oneDNN) on the same shape and thread count in the same process; prints medians (ms) and the
ratio torch_time / jax_time per layer, and the ResNet-50 total weighted by how often each layer
occurs. XLA flags come from the environment (``XLA_FLAGS``), so the same script compares flags by
running it twice. Timing lives here, never in tests.

Formulations (all give the same numbers up to float rounding):
- ``lax``: ``lax.conv_general_dilated`` NHWC/HWIO (what ``flax.linen.Conv`` emits).
- ``lax_nchw``: transpose to NCHW/OIHW, convolve, transpose back.
- ``shift9``: k*k shifted 1x1 matrix products summed (no im2col buffer).
- ``im2col``: patches (``conv_general_dilated_patches``-free: concatenated shifted slices) then one
  matrix product.
- ``im2col2d``: the same patches flattened to one 2-D matrix product (one contracting dimension).
- ``einsum`` (1x1 only): a 4-D ``"bhwc,co->bhwo"`` einsum (the first ``PointwiseConv``).
- ``mm2d`` (1x1 only): reshape to ``[B*H*W, C]`` and one 2-D product (``PointwiseConv`` now).
"""

# ruff: noqa: B023 (each closure is timed inside the iteration that defines it)

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

# (name, count in ResNet-50, H_in, C_in, C_out, k, stride)
LAYERS = [
  ("stem7x7", 1, 224, 3, 64, 7, 2),
  ("l1_3x3", 3, 56, 64, 64, 3, 1),
  ("l2_3x3s2", 1, 56, 128, 128, 3, 2),
  ("l2_3x3", 3, 28, 128, 128, 3, 1),
  ("l3_3x3s2", 1, 28, 256, 256, 3, 2),
  ("l3_3x3", 5, 14, 256, 256, 3, 1),
  ("l4_3x3s2", 1, 14, 512, 512, 3, 2),
  ("l4_3x3", 2, 7, 512, 512, 3, 1),
  ("l1_1x1_64_256", 4, 56, 64, 256, 1, 1),  # conv3 x3 + downsample
  ("l1_1x1_256_64", 2, 56, 256, 64, 1, 1),
  ("l2_1x1_256_128", 1, 56, 256, 128, 1, 1),
  ("l2_1x1_128_512", 4, 28, 128, 512, 1, 1),
  ("l2_1x1_512_128", 3, 28, 512, 128, 1, 1),
  ("l3_1x1_256_1024", 6, 14, 256, 1024, 1, 1),
  ("l3_1x1_1024_256", 5, 14, 1024, 256, 1, 1),
  ("l4_1x1_512_2048", 4, 7, 512, 2048, 1, 1),
  ("l4_1x1_2048_512", 2, 7, 2048, 512, 1, 1),
]


def _conv_fns():
  import jax.numpy as jnp
  from jax import lax

  def pads(k):
    return ((k // 2, k // 2), (k // 2, k // 2))

  def f_lax(x, w, s):
    return lax.conv_general_dilated(
      x, w, (s, s), pads(w.shape[0]), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )

  def f_lax_nchw(x, w, s):
    y = lax.conv_general_dilated(
      x.transpose(0, 3, 1, 2),
      w.transpose(3, 2, 0, 1),
      (s, s),
      pads(w.shape[0]),
      dimension_numbers=("NCHW", "OIHW", "NCHW"),
    )
    return y.transpose(0, 2, 3, 1)

  def _shifted(x, k, s):
    p = k // 2
    xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    h = (x.shape[1] + 2 * p - k) // s + 1
    w = (x.shape[2] + 2 * p - k) // s + 1
    for i in range(k):
      for j in range(k):
        yield (
          i,
          j,
          lax.slice(
            xp,
            (0, i, j, 0),
            (x.shape[0], i + (h - 1) * s + 1, j + (w - 1) * s + 1, x.shape[3]),
            (1, s, s, 1),
          ),
        )

  def f_shift9(x, w, s):
    k = w.shape[0]
    out = None
    for i, j, xs in _shifted(x, k, s):
      t = jnp.einsum("bhwc,co->bhwo", xs, w[i, j])
      out = t if out is None else out + t
    return out

  def f_im2col(x, w, s):
    k = w.shape[0]
    cols = jnp.concatenate([xs for _, _, xs in _shifted(x, k, s)], axis=-1)
    return jnp.einsum("bhwc,co->bhwo", cols, w.reshape(-1, w.shape[-1]))

  def f_einsum(x, w, s):
    if w.shape[0] != 1:
      return None
    return jnp.einsum("bhwc,co->bhwo", x[:, ::s, ::s], w[0, 0])

  def f_mm2d(x, w, s):
    if w.shape[0] != 1:
      return None
    x = x[:, ::s, ::s]
    b, h, ww, c = x.shape
    return jnp.dot(x.reshape(-1, c), w[0, 0]).reshape(b, h, ww, -1)

  def f_im2col2d(x, w, s):
    k = w.shape[0]
    cols = jnp.concatenate([xs for _, _, xs in _shifted(x, k, s)], axis=-1)
    b, h, ww, c = cols.shape
    return jnp.dot(cols.reshape(-1, c), w.reshape(-1, w.shape[-1])).reshape(b, h, ww, -1)

  return {
    "lax": f_lax,
    "lax_nchw": f_lax_nchw,
    "shift9": f_shift9,
    "im2col": f_im2col,
    "einsum": f_einsum,
    "mm2d": f_mm2d,
    "im2col2d": f_im2col2d,
  }


def main():
  """Times each ResNet-50 convolution in every formulation and prints the table (flags from ``sys.argv``).

  Returns:
    None.
  """
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--batch", type=int, default=16)
  ap.add_argument("--reps", type=int, default=5)
  ap.add_argument("--mode", choices=["fwd", "train"], default="train")
  ap.add_argument("--variants", default="lax,shift9")
  ap.add_argument("--layers", default="all", help="all|3x3|1x1|stem or comma-separated names")
  args = ap.parse_args()

  import jax
  import jax.numpy as jnp
  import torch

  fns = _conv_fns()
  variants = args.variants.split(",")
  if args.layers == "all":
    layers = LAYERS
  elif args.layers in ("3x3", "1x1", "stem"):
    layers = [
      l for l in LAYERS if {"3x3": l[5] == 3, "1x1": l[5] == 1, "stem": l[5] == 7}[args.layers]
    ]
  else:
    layers = [l for l in LAYERS if l[0] in args.layers.split(",")]
  rng = np.random.default_rng(0)
  totals = {v: 0.0 for v in variants + ["torch_cl"]}
  print(
    f"mode {args.mode}, batch {args.batch}, torch threads {torch.get_num_threads()}, jax {jax.__version__}"
  )
  print(
    f"{'layer':18s} {'n':>2s} {'torch_cl ms':>11s} "
    + " ".join(f"{v + ' ms':>11s} {'ratio':>5s}" for v in variants)
  )
  for name, count, h, cin, cout, k, s in layers:
    x = rng.standard_normal((args.batch, h, h, cin)).astype(np.float32)
    w = (rng.standard_normal((k, k, cin, cout)) / np.sqrt(k * k * cin)).astype(np.float32)
    xj, wj = jnp.asarray(x), jnp.asarray(w)
    fs = {}
    for v in variants:
      f = fns[v]
      if f(xj, wj, s) is None:
        continue
      if args.mode == "fwd":
        jf = jax.jit(lambda x, w, f=f: f(x, w, s))
        fs[v] = lambda jf=jf: jf(xj, wj).block_until_ready()
      else:

        def loss(x, w, ct, f=f):
          return jnp.sum(f(x, w, s) * ct)

        y0 = fns["lax"](xj, wj, s)
        ct = jnp.asarray(rng.standard_normal(y0.shape).astype(np.float32))
        # input and kernel gradients (the stem's input gradient is dead code in a real step)
        jg = jax.jit(jax.grad(loss, argnums=(1,) if k == 7 else (0, 1)))
        fs[v] = lambda jg=jg, ct=ct: jax.block_until_ready(jg(xj, wj, ct))
    conv = torch.nn.Conv2d(cin, cout, k, s, k // 2, bias=False).to(
      memory_format=torch.channels_last
    )
    xt = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
    if args.mode == "fwd":

      def tf():
        with torch.no_grad():
          conv(xt)
    else:
      xt.requires_grad_(k != 7)
      ctt = torch.randn(conv(xt).shape).contiguous(memory_format=torch.channels_last)

      def tf():
        conv.weight.grad = None
        xt.grad = None
        conv(xt).backward(ctt)

    fs["torch_cl"] = tf
    for f in fs.values():
      f()
      f()
    times = {kk: [] for kk in fs}
    for _ in range(args.reps):
      for kk, f in fs.items():
        t = time.perf_counter()
        f()
        times[kk].append(time.perf_counter() - t)
    med = {kk: statistics.median(v) * 1e3 for kk, v in times.items()}
    for kk in med:
      totals[kk] += count * med[kk]
    row = f"{name:18s} {count:2d} {med['torch_cl']:11.2f} "
    row += " ".join(
      f"{med[v]:11.2f} {med['torch_cl'] / med[v]:5.2f}" if v in med else f"{'-':>11s} {'-':>5s}"
      for v in variants
    )
    print(row, flush=True)
  print(
    f"{'weighted total':18s} {'':2s} {totals['torch_cl']:11.1f} "
    + " ".join(
      f"{totals[v]:11.1f} {totals['torch_cl'] / totals[v]:5.2f}"
      if totals[v]
      else f"{'-':>11s} {'-':>5s}"
      for v in variants
    )
  )


if __name__ == "__main__":
  main()
