"""ResNet-50 throughput, JAX vs the same architecture in PyTorch, on this machine's CPU.

    python -m experiments.benchmarks.encoder_throughput [--forward_batch=64] [--train_batch=16]
        [--image_size=224] [--reps=5] [--depth=50] [--skip_forward] [--skip_train]
        [--variants="flax_ops=pointwise_as_matmul:0,stem_as_matmul:0,fused_batchnorm:0"]

Measures images/s of (a) the frozen forward (eval-mode BN) and (b) one SGD train step (train-mode
BN, cross-entropy over 1000 classes), for: JAX (XLA CPU), JAX with BatchNorm folded into the
convolutions (forward only; exact up to float rounding, which is what a frozen encoder needs),
PyTorch NCHW and PyTorch channels_last, all with the same number of threads. The variants
alternate within each repetition so that machine noise hits them alike; the medians and the ratios
to PyTorch channels_last are printed, with the load average before and after. ``--variants`` adds
JAX models built with other ``ResNet`` options (``name=opt:value,...;name2=...``; ``jax`` is always
the defaults), e.g. ``flax_ops`` = plain ``nn.Conv``/``nn.BatchNorm`` everywhere (the formulation
before the CPU options, docs/measurements.md). Timing lives here, never in tests.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from vipro_jax import verbosity


def _time(fn, reps):
  out = []
  for _ in range(reps):
    t = time.perf_counter()
    fn()
    out.append(time.perf_counter() - t)
  return out


def main():
  """Times JAX and PyTorch ResNet forward (and train) steps and prints the comparison.

  Returns:
    None; the flags come from ``sys.argv``.
  """
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--forward_batch", type=int, default=64)
  ap.add_argument("--train_batch", type=int, default=16)
  ap.add_argument("--image_size", type=int, default=224)
  ap.add_argument("--reps", type=int, default=5)
  ap.add_argument("--depth", type=int, default=50)
  ap.add_argument("--skip_train", action="store_true")
  ap.add_argument("--skip_forward", action="store_true")
  ap.add_argument(
    "--variants", default="", help="extra JAX variants: name=opt:value,opt:value;name2=..."
  )
  ap.add_argument("--verbosity", type=int, default=0, help="library log lines: 0 quiet, 1, 2")
  args = ap.parse_args()
  verbosity.quiet(args.verbosity)  # before jax initialises a backend

  import jax
  import jax.numpy as jnp
  import optax
  import torch

  from experiments.benchmarks.torch_resnet import TorchResNet, randomize_bn
  from vipro_jax.convert.torchvision import load_resnet
  from vipro_jax.deploy import fold

  threads = torch.get_num_threads()
  load_before = os.getloadavg()
  variants = {}
  for spec in filter(None, args.variants.split(";")):
    name, _, opts = spec.partition("=")
    variants[name] = {
      k: bool(int(v)) if v in ("0", "1") else v
      for k, v in (o.split(":") for o in filter(None, opts.split(",")))
    }
  tm = randomize_bn(TorchResNet(args.depth, num_classes=1000)).eval()
  model, variables = load_resnet(tm.state_dict(), arch=f"resnet{args.depth}", num_classes=1000)
  fmodel, fvars = load_resnet(tm.state_dict(), arch=f"resnet{args.depth}", num_classes=None)
  rng = np.random.default_rng(0)
  s = args.image_size
  xf = rng.standard_normal((args.forward_batch, s, s, 3)).astype(np.float32)
  xt = rng.standard_normal((args.train_batch, s, s, 3)).astype(np.float32)
  yt = rng.integers(0, 1000, args.train_batch)

  # --- forward
  jfwd = jax.jit(lambda v, x: fmodel.apply(v, x, train=False))
  # The deployment's folded forward (vipro_jax.deploy.fold): one implementation for both.
  fold_fwd, folded = fold.fold_resnet(fmodel, fvars)
  jfold = jax.jit(fold_fwd)
  xj = jnp.asarray(xf)
  err = float("nan")
  if not args.skip_forward:
    ref = np.asarray(jfwd(fvars, xj))
    err = float(np.abs(np.asarray(jfold(folded, xj)) - ref).max() / np.abs(ref).max())
  x_nchw = torch.from_numpy(xf).permute(0, 3, 1, 2).contiguous()
  tm_cl = (
    randomize_bn(TorchResNet(args.depth, num_classes=1000))
    .eval()
    .to(memory_format=torch.channels_last)
  )
  x_cl = x_nchw.contiguous(memory_format=torch.channels_last)
  fwd = {
    "jax": lambda: jfwd(fvars, xj).block_until_ready(),
    **{
      f"jax_{name}": (lambda f: lambda: f(fvars, xj).block_until_ready())(
        jax.jit(lambda v, x, m=fmodel.clone(**kw): m.apply(v, x, train=False))  # noqa: B008
      )
      for name, kw in variants.items()
    },
    "jax_bn_folded": lambda: jfold(folded, xj).block_until_ready(),
    "torch_nchw": lambda: tm.features(x_nchw),
    "torch_channels_last": lambda: tm_cl.features(x_cl),
  }
  results = {}
  with torch.no_grad():
    for f in fwd.values() if not args.skip_forward else ():
      f()  # warm-up and compile
    times = {k: [] for k in fwd}
    for _ in range(args.reps if not args.skip_forward else 0):
      for k, f in fwd.items():
        times[k] += _time(f, 1)
  if not args.skip_forward:
    results["forward"] = {k: args.forward_batch / statistics.median(v) for k, v in times.items()}

  # --- train step
  if not args.skip_train:
    tx = optax.sgd(0.1, momentum=0.9)

    xtj, ytj = jnp.asarray(xt), jnp.asarray(yt)

    def jax_trainer(m):
      @jax.jit
      def jstep(params, bs, opt, x, y):
        def loss_fn(p):
          logits, new = m.apply(
            {"params": p, "batch_stats": bs}, x, train=True, mutable=["batch_stats"]
          )
          return optax.softmax_cross_entropy_with_integer_labels(logits, y).mean(), new[
            "batch_stats"
          ]

        (loss, bs), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), bs, opt, loss

      jstate = [variables["params"], variables["batch_stats"], tx.init(variables["params"])]

      def run():
        jstate[0], jstate[1], jstate[2], loss = jstep(*jstate, xtj, ytj)
        loss.block_until_ready()

      return run

    def torch_trainer(memory_format):
      net = TorchResNet(args.depth, num_classes=1000).train().to(memory_format=memory_format)
      opt = torch.optim.SGD(net.parameters(), lr=0.1, momentum=0.9)
      x = torch.from_numpy(xt).permute(0, 3, 1, 2).contiguous(memory_format=memory_format)
      y = torch.from_numpy(yt)

      def run():
        opt.zero_grad(set_to_none=True)
        torch.nn.functional.cross_entropy(net(x), y).backward()
        opt.step()

      return run

    train = {
      "jax": jax_trainer(model),
      **{f"jax_{n}": jax_trainer(model.clone(**kw)) for n, kw in variants.items()},
      "torch_nchw": torch_trainer(torch.contiguous_format),
      "torch_channels_last": torch_trainer(torch.channels_last),
    }
    for f in train.values():
      f()
    times = {k: [] for k in train}
    for _ in range(args.reps):
      for k, f in train.items():
        times[k] += _time(f, 1)
    results["train_step"] = {k: args.train_batch / statistics.median(v) for k, v in times.items()}

  print(
    f"ResNet-{args.depth}, {s}px, torch threads {threads}, jax {jax.__version__} on {jax.devices()[0].platform}, "
    f"medians of {args.reps} alternating reps; BN-folded forward rel. error {err:.1e}; "
    f"load average {load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after"
  )
  for part, res in results.items():
    base = res["torch_channels_last"]
    batch = args.forward_batch if part == "forward" else args.train_batch
    print(
      f"\n{part} (batch {batch})\n  {'variant':24s} {'img/s':>8s} {'vs torch channels_last':>24s}"
    )
    for k, v in res.items():
      print(f"  {k:24s} {v:8.2f} {v / base:23.2f}x")


if __name__ == "__main__":
  main()
