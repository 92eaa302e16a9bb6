"""Image -> action latency of a deployed policy, JAX (`vipro_jax.deploy.Policy`) vs PyTorch eager
and ONNX Runtime doing the same work, for ResNet-18/34/50 at 224 px on this machine's CPU.

    python -m experiments.benchmarks.deploy_latency [--depths=18,34,50] [--reps=60] [--warmup=5]
        [--frame=256] [--proprio=4] [--actions=4] [--backends=jax,jax_direct,...] [--gap_ms=20]
        [--batch=1] [--loop_hz=10] [--loop_steps=100] [--references=1] [--json=FILE]

One step = one uint8 frame (``--frame`` square, as the protocol renders: resize 256 is then a
no-op) -> centre crop 224 -> ImageNet normalisation -> frozen ResNet (eval BatchNorm) -> pooled
features ++ proprio -> the BC head (BatchNorm1d, 256-tanh-256-tanh-A) -> clip to [-1, 1].
Backends: ``jax`` (Policy as loaded: BatchNorm folded into the convolutions, Winograd F(2x2, 3x3)
for the stride-1 3x3s, XLA's own CPU kernels), ``jax_direct`` (folded, ``winograd=False``),
``jax_unfolded`` (``fold_batchnorm=False``), ``jax_ynnpack`` (unfolded, YNNPACK
convolution and matmul kernels, ``cpu_kernels="ynnpack"``), ``jax_default`` (unfolded, jaxlib's
default kernels: the model's own forward), ``torch`` (eager, channels_last,
``torch.inference_mode``, the same weights, threads = ``torch.get_num_threads()``; always run),
``onnxruntime`` (the same PyTorch step, crop to clip, exported once with ``torch.onnx.export``
and run by ONNX Runtime's CPU provider with ``torch.get_num_threads()`` intra-op threads, one
inter-op thread, all graph optimisations; needs the ``dev`` extra). ``--batch=B`` times B frames
per call (``Policy.act_batch``; the evaluation's env batch) instead of one.

Each repetition calls every backend once, in a new random order (a fixed order had favoured some
positions), each call after ``--gap_ms`` of idle time (as between a control loop's ticks;
back-to-back calls ran slower, whichever backend came before); warm-up calls are excluded. Printed:
p50/p95/p99 over ``--reps`` calls, p99/p50, the ratio torch p50 / backend p50 (> 1: faster than
PyTorch), "cores busy" (the process's CPU time over the calls' wall time; 2.0: both cores of a
2-core machine), the load average before and after. With ``--references=1`` two pieces of fixed
work (`REFERENCES`) are timed in the same order: their p99/p50 is the machine's own jitter. Then
the policy as loaded (``jax``) runs ``--loop_steps`` ticks of `vipro_jax.deploy.control_loop` at
``--loop_hz``: its latency and missed deadlines. Timing lives here, never in tests.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import numpy as np


def _torch_step(tm, head, mean, std, crop):
  import torch

  def step(frame, proprio):
    with torch.inference_mode():
      x = torch.from_numpy(frame).permute(2, 0, 1)[None].float()
      h, w = x.shape[-2:]
      top, left = int(round((h - crop) / 2)), int(round((w - crop) / 2))
      x = x[..., top : top + crop, left : left + crop]
      x = ((x / 255.0 - mean) / std).contiguous(memory_format=torch.channels_last)
      f = tm.features(x)
      z = torch.cat([f, torch.from_numpy(proprio)[None]], 1)
      return head(z).clamp(-1, 1)[0].numpy()

  return step


def _torch_head(head_vars, dims):
  import torch
  from torch import nn

  p, s = head_vars["params"], head_vars["batch_stats"]
  d = p["dense_0_kernel"].shape[0]
  bn = nn.BatchNorm1d(d, eps=1e-5)
  layers = [bn]
  for i in range(len(dims)):
    lin = nn.Linear(*p[f"dense_{i}_kernel"].shape)
    with torch.no_grad():
      lin.weight.copy_(torch.from_numpy(np.array(p[f"dense_{i}_kernel"]).T.copy()))
      lin.bias.copy_(torch.from_numpy(np.array(p[f"dense_{i}_bias"])))
    layers.append(lin)
    if i < len(dims) - 1:
      layers.append(nn.Tanh())
  with torch.no_grad():
    bn.weight.copy_(torch.from_numpy(np.array(p["bn_scale"])))
    bn.bias.copy_(torch.from_numpy(np.array(p["bn_bias"])))
    bn.running_mean.copy_(torch.from_numpy(np.array(s["mean"])))
    bn.running_var.copy_(torch.from_numpy(np.array(s["var"])))
  return nn.Sequential(*layers).eval()


def _torch_module(tm, head, mean, std, crop, frame):
  """The PyTorch step as one module of (uint8[B, H, W, 3], f32[B, P]) (what ONNX exports)."""
  import torch

  top = int(round((frame - crop) / 2))

  class Step(torch.nn.Module):
    def __init__(self):
      super().__init__()
      self.tm, self.head = tm, head
      self.register_buffer("mean", mean)
      self.register_buffer("std", std)

    def forward(self, frames, proprio):
      """Args: frames uint8[B, H, W, 3], proprio f32[B, P]. Returns: f32[B, A] clipped."""
      x = frames.permute(0, 3, 1, 2).float()[..., top : top + crop, top : top + crop]
      f = self.tm.features((x / 255.0 - self.mean) / self.std)
      return self.head(torch.cat([f, proprio], 1)).clamp(-1, 1)

  return Step().eval()


def _onnx_session(module, frames, proprio, threads: int):
  """``run(frames, proprio) -> f32[B, A]`` by ONNX Runtime on the exported ``module``."""
  import io
  import warnings

  import onnxruntime as ort
  import torch

  buf = io.BytesIO()
  with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
    # The TorchScript-based exporter (the torch.export one needs onnxscript); deprecated, working.
    warnings.simplefilter("ignore", DeprecationWarning)
    torch.onnx.export(
      module,
      (torch.from_numpy(frames), torch.from_numpy(proprio)),
      buf,
      dynamo=False,
      input_names=["frames", "proprio"],
      output_names=["action"],
      dynamic_axes={"frames": {0: "b"}, "proprio": {0: "b"}, "action": {0: "b"}},
    )
  so = ort.SessionOptions()
  so.intra_op_num_threads = int(threads)
  so.inter_op_num_threads = 1
  so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
  sess = ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])
  return lambda f, p: sess.run(None, {"frames": f, "proprio": p})[0]


def _head_variables(d, hidden, a, seed=0):
  import jax
  import jax.numpy as jnp

  from vipro_jax.policies import bc as bc_lib

  m = bc_lib.BCPolicy(action_dim=a, hidden=tuple(hidden), last_layer_scale=1.0)
  v = jax.device_get(m.init(jax.random.key(seed), jnp.zeros((2, d)), train=False))
  rng = np.random.default_rng(seed)
  v = {"params": dict(v["params"]), "batch_stats": dict(v["batch_stats"])}
  v["batch_stats"]["mean"] = rng.standard_normal(d).astype(np.float32) * 0.1
  v["batch_stats"]["var"] = (0.5 + rng.random(d)).astype(np.float32)
  return v


# backend -> (fold_batchnorm, cpu_kernels, winograd) of the `Policy`; "torch" is PyTorch eager.
BACKENDS = {
  "jax": (None, "xla", None),
  "jax_direct": (None, "xla", False),
  "jax_unfolded": (False, "xla", None),
  "jax_ynnpack": (False, "ynnpack", None),
  "jax_default": (False, "default", None),
  "torch": None,
  "onnxruntime": None,
}
# Fixed work timed in the same shuffled order: the machine's own jitter, beside the policies'.
# "python": a pure-Python loop (one thread, no memory traffic); "gemm": one jitted 1024^3 float32
# matrix product with the policy's XLA kernels (both cores).
REFERENCES = ("python", "gemm")


def _reference_fns():
  import jax
  import jax.numpy as jnp

  from vipro_jax.deploy import CPU_KERNELS

  def loop(n=200_000):
    s = 0
    for i in range(n):
      s += i
    return s

  a = jnp.ones((1024, 1024), jnp.float32)
  on_cpu = jax.default_backend() == "cpu"
  mm = jax.jit(jnp.dot, compiler_options=CPU_KERNELS["xla"] if on_cpu else None)
  mm(a, a).block_until_ready()
  return {"ref_python": loop, "ref_gemm": lambda: mm(a, a).block_until_ready()}


def main():
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--depths", default="18,34,50")
  ap.add_argument("--reps", type=int, default=60)
  ap.add_argument("--warmup", type=int, default=5)
  ap.add_argument("--frame", type=int, default=256)
  ap.add_argument("--proprio", type=int, default=4)
  ap.add_argument("--actions", type=int, default=4)
  ap.add_argument(
    "--backends", default=",".join(BACKENDS), help="a comma list of " + ", ".join(BACKENDS)
  )
  ap.add_argument("--gap_ms", type=float, default=20.0, help="idle time before each call")
  ap.add_argument("--batch", type=int, default=1, help="frames per call (1: Policy.act)")
  ap.add_argument("--loop_hz", type=float, default=10.0)
  ap.add_argument(
    "--loop_steps", type=int, default=100, help="ticks of control_loop per ResNet (0: none)"
  )
  ap.add_argument(
    "--references", type=int, default=1, help="also time the fixed reference work (1) or not (0)"
  )
  ap.add_argument("--json", default="")
  args = ap.parse_args()
  backends = [b.strip() for b in args.backends.split(",") if b.strip()]
  unknown = sorted(set(backends) - set(BACKENDS))
  if unknown:
    ap.error(f"--backends: unknown {unknown}; choose from {list(BACKENDS)}")
  if "torch" not in backends:
    backends.append("torch")  # the ratios are to PyTorch
  if "onnxruntime" in backends:
    try:
      import onnxruntime  # noqa: F401
    except ImportError:
      ap.error("--backends=onnxruntime needs onnxruntime and onnx: pip install -e '.[dev]'")
  if args.batch < 1:
    ap.error(f"--batch must be >= 1, got {args.batch}")

  import jax
  import torch

  from experiments.benchmarks.torch_resnet import TorchResNet, randomize_bn
  from vipro_jax.convert.spec import Preprocess
  from vipro_jax.convert.torchvision import load_resnet
  from vipro_jax.deploy import Policy, control_loop

  threads = torch.get_num_threads()
  load_before = os.getloadavg()
  rng = np.random.default_rng(0)
  bsz = int(args.batch)
  frames = rng.integers(0, 256, (bsz, args.frame, args.frame, 3), dtype=np.uint8)
  proprios = rng.standard_normal((bsz, args.proprio)).astype(np.float32)
  frame, proprio = frames[0], proprios[0]
  pre = Preprocess()
  mean = torch.tensor(pre.mean).view(1, 3, 1, 1)
  std = torch.tensor(pre.std).view(1, 3, 1, 1)
  hidden = (256, 256)
  rows = {}
  for depth in [int(d) for d in args.depths.split(",")]:
    tm = randomize_bn(TorchResNet(depth, num_classes=None)).eval()
    model, variables = load_resnet(tm.state_dict(), arch=f"resnet{depth}", num_classes=None)
    tm = tm.to(memory_format=torch.channels_last)
    head_vars = _head_variables(tm.num_features + args.proprio, hidden, args.actions)
    kw = dict(
      cameras=["cam"],
      proprio_dim=args.proprio,
      action_low=-1.0,
      action_high=1.0,
      head_hidden=hidden,
      image_size=args.frame,
    )
    fns, compile_s = {}, {}
    for name in backends:
      if name == "torch":
        step = _torch_step(tm, _torch_head(head_vars, [*hidden, args.actions]), mean, std, 224)
        if bsz == 1:
          fns[name] = lambda s=step: s(frame, proprio)
        else:
          mod = _torch_module(
            tm, _torch_head(head_vars, [*hidden, args.actions]), mean, std, 224, args.frame
          )

          def batched(m=mod):
            with torch.inference_mode():
              return m(torch.from_numpy(frames), torch.from_numpy(proprios)).numpy()

          fns[name] = batched
        continue
      if name == "onnxruntime":
        t0 = time.perf_counter()
        mod = _torch_module(
          tm.to(memory_format=torch.contiguous_format),
          _torch_head(head_vars, [*hidden, args.actions]),
          mean,
          std,
          224,
          args.frame,
        )
        run = _onnx_session(mod, frames, proprios, threads)
        tm = tm.to(memory_format=torch.channels_last)
        compile_s[name] = time.perf_counter() - t0
        fns[name] = (
          (lambda r=run: r(frame[None], proprio[None])[0])
          if bsz == 1
          else (lambda r=run: r(frames, proprios))
        )
        continue
      fold, kernels, wino = BACKENDS[name]
      t0 = time.perf_counter()
      p = Policy(
        model,
        variables,
        pre,
        head_vars,
        fold_batchnorm=fold,
        cpu_kernels=kernels,
        winograd=wino,
        **kw,
      )
      compile_s[name] = time.perf_counter() - t0
      fns[name] = (
        (lambda p=p: p.act({"cam": frame}, proprio))
        if bsz == 1
        else (lambda p=p: p.act_batch({"cam": frames}, proprios))
      )
    outs = {k: f() for k, f in fns.items()}
    err = {k: float(np.abs(outs[k] - outs["torch"]).max()) for k in fns if k != "torch"}
    if args.references:
      fns.update(_reference_fns())
    for _ in range(args.warmup):
      for f in fns.values():
        f()
    times = {k: [] for k in fns}
    cpu = {k: 0.0 for k in fns}
    order = list(fns)
    for _ in range(args.reps):
      # A fresh order each repetition (no backend keeps a favoured position) and an idle gap
      # before each call, as between a control loop's ticks.
      rng.shuffle(order)
      for k in order:
        f = fns[k]
        time.sleep(args.gap_ms / 1e3)
        c, t = time.process_time(), time.perf_counter()
        f()
        times[k].append(time.perf_counter() - t)
        cpu[k] += time.process_time() - c
    rows[depth] = {
      k: {
        **{f"p{q}": float(np.percentile(v, q) * 1e3) for q in (50, 95, 99)},
        "min": float(np.min(v) * 1e3),
        "cores_busy": cpu[k] / sum(v),
      }
      for k, v in times.items()
    }
    rows[depth]["max_abs_action_diff_vs_torch"] = err
    rows[depth]["compile_s"] = compile_s
    if args.loop_steps and "jax" in fns and bsz == 1:
      # The policy as loaded inside `control_loop` at the robot's rate: missed deadlines.
      rep = control_loop(
        lambda _, f=fns["jax"]: f(), itertools.repeat(None), args.loop_hz, max_steps=args.loop_steps
      )
      rows[depth]["loop"] = rep.summary()
  load_after = os.getloadavg()
  print(
    f"batch-{bsz} frame {args.frame}px -> crop 224 -> ResNet -> BC head -> clipped action; "
    f"jax {jax.__version__} on {jax.devices()[0].platform}, torch {torch.__version__} "
    f"threads {threads}, cpus {os.cpu_count()}; {args.reps} shuffled reps after "
    f"{args.warmup} warm-up, {args.gap_ms:g} ms idle before each call; "
    f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after"
  )
  print(
    f"\n{'ResNet':>6s} {'backend':18s} {'p50 ms':>8s} {'p95 ms':>8s} {'p99 ms':>8s} "
    f"{'p99 / p50':>9s} {'torch p50 / p50':>16s} {'cores busy':>10s} {'|a - a_torch|':>14s}"
  )
  for depth, r in rows.items():
    base = r["torch"]["p50"]
    refs = [f"ref_{k}" for k in REFERENCES] if args.references else []
    for k in backends + refs:
      e = r["max_abs_action_diff_vs_torch"].get(k)
      ratio = "-" if k in refs else f"{base / r[k]['p50']:.2f}x"
      print(
        f"{depth:>6d} {k:18s} {r[k]['p50']:8.1f} {r[k]['p95']:8.1f} {r[k]['p99']:8.1f} "
        f"{r[k]['p99'] / r[k]['p50']:9.2f} {ratio:>16s} {r[k]['cores_busy']:10.2f} "
        f"{'-' if e is None else f'{e:.1e}':>14s}"
      )
  for depth, r in rows.items():
    if "loop" in r:
      lp = r["loop"]
      print(
        f"ResNet-{depth} as loaded in control_loop at {lp['hz']:g} Hz, {lp['steps']} steps: "
        f"p50 {lp['latency_p50_ms']:.1f} p99 {lp['latency_p99_ms']:.1f} max "
        f"{lp['latency_max_ms']:.1f} ms; {lp['missed_deadlines']} deadlines missed, "
        f"{lp['skipped_ticks']} ticks skipped"
      )
  if args.json:
    from vipro_jax import atomic_io

    atomic_io.write_json(
      args.json,
      {"args": vars(args), "load": [load_before, load_after], "rows": rows},
      indent=1,
    )


if __name__ == "__main__":
  main()
