"""Where the time of a jitted ResNet forward / train step goes on XLA CPU (per-op profile).

    python -m experiments.investigations.profile_resnet [--mode=train|fwd] [--batch=16]
        [--image_size=224]
        [--depth=50] [--steps=2] [--top=25] [--variant=KEY=VALUE ...]

Compiles the same step as ``encoder_throughput`` (SGD momentum on cross-entropy, train-mode BN),
traces ``--steps`` runs with ``jax.profiler`` and reads the trace back with
``jax.profiler.ProfileData``: every XLA CPU thunk is one event named after its HLO instruction.
Events are summed per instruction and grouped by kind (the instruction's opcode in the optimised
HLO, with fusions labelled by the ops they contain: convolution, dot, reduce, select-and-scatter,
reduce-window...), so the table says which kind of op dominates. ``--variant`` passes ResNet
keyword overrides (e.g. ``pointwise_as_matmul=False``). XLA flags come from ``XLA_FLAGS``.
"""

from __future__ import annotations

import argparse
import collections
import glob
import re
import tempfile
import time


def _hlo_kinds(hlo_text):
  """Map instruction name -> short kind label from optimised HLO text."""
  comps, cur = {}, None
  inst = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = \S+.*? ([\w\-]+)\(")
  for line in hlo_text.splitlines():
    m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
    if m and not line.startswith(" "):
      cur = m.group(1)
      comps[cur] = []
      continue
    m = inst.match(line)
    if m and cur is not None:
      calls = re.findall(r"calls=%?([\w.\-]+)", line)
      comps[cur].append((m.group(1), m.group(2), calls, line))
  kinds = {}
  interesting = (
    "convolution",
    "dot",
    "reduce-window",
    "select-and-scatter",
    "reduce",
    "scatter",
    "sort",
    "transpose",
    "pad",
    "concatenate",
    "slice",
  )

  def ops_in(comp, seen=()):
    out = set()
    for _, op, calls, _ in comps.get(comp, []):
      if op in interesting:
        out.add(op)
      for c in calls:
        if c not in seen:
          out |= ops_in(c, seen + (c,))
    return out

  for insts in comps.values():
    for name, op, calls, line in insts:
      label = op
      if op in ("fusion", "call", "custom-call"):
        inner = set()
        for c in calls:
          inner |= ops_in(c, (c,))
        tag = re.search(r"kind=(\w+)", line)
        label = f"{op}[{','.join(sorted(inner)) or (tag.group(1) if tag else '')}]"
      shape = re.match(r"^\s*(?:ROOT )?%?[\w.\-]+ = (\S+)", line)
      kinds[name] = (label, shape.group(1)[:60] if shape else "")
  return kinds


def main():
  """Profiles a jitted ResNet forward / train step and prints the per-op times (flags from ``sys.argv``).

  Returns:
    None.
  """
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--mode", choices=["train", "fwd"], default="train")
  ap.add_argument("--batch", type=int, default=16)
  ap.add_argument("--image_size", type=int, default=224)
  ap.add_argument("--depth", type=int, default=50)
  ap.add_argument("--steps", type=int, default=2)
  ap.add_argument("--top", type=int, default=25)
  ap.add_argument("--variant", action="append", default=[])
  args = ap.parse_args()

  import jax
  import jax.numpy as jnp
  import numpy as np
  import optax
  from jax.profiler import ProfileData

  from vipro_jax.models.resnet import ResNet

  kw = {}
  for kv in args.variant:
    k, v = kv.split("=", 1)
    kw[k] = {"True": True, "False": False}.get(v, v)
  model = ResNet(args.depth, num_classes=1000 if args.mode == "train" else None, **kw)
  rng = np.random.default_rng(0)
  x = jnp.asarray(
    rng.standard_normal((args.batch, args.image_size, args.image_size, 3)).astype(np.float32)
  )
  y = jnp.asarray(rng.integers(0, 1000, args.batch))
  variables = model.init(jax.random.key(0), x[:1])
  tx = optax.sgd(0.1, momentum=0.9)
  if args.mode == "train":

    def step(params, bs, opt, x, y):
      def loss_fn(p):
        logits, new = model.apply(
          {"params": p, "batch_stats": bs}, x, train=True, mutable=["batch_stats"]
        )
        return optax.softmax_cross_entropy_with_integer_labels(logits, y).mean(), new["batch_stats"]

      (loss, bs), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
      upd, opt = tx.update(g, opt, params)
      return optax.apply_updates(params, upd), bs, opt, loss

    call_args = (variables["params"], variables["batch_stats"], tx.init(variables["params"]), x, y)
  else:

    def step(v, x):
      return model.apply(v, x, train=False)

    call_args = (variables, x)
  t = time.perf_counter()
  compiled = jax.jit(step).lower(*call_args).compile()
  print(f"compile {time.perf_counter() - t:.1f} s")
  kinds = _hlo_kinds(compiled.as_text())
  jax.block_until_ready(compiled(*call_args))
  d = tempfile.mkdtemp()
  t = time.perf_counter()
  with jax.profiler.trace(d):
    for _ in range(args.steps):
      jax.block_until_ready(compiled(*call_args))
  wall = (time.perf_counter() - t) / args.steps
  pd = ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
  per_inst = collections.Counter()
  for plane in pd.planes:
    for line in plane.lines:
      if line.name == "python":
        continue
      for e in line.events:
        name = e.name
        if name.startswith("end: ") or "::" in name:
          continue
        per_inst[name] += e.duration_ns / 1e6 / args.steps
  per_kind = collections.Counter()
  for name, ms in per_inst.items():
    per_kind[kinds.get(name, ("?" + re.sub(r"[.\d]+$", "", name), ""))[0]] += ms
  total = sum(per_inst.values())
  print(
    f"{args.mode} batch {args.batch} @{args.image_size}px, wall {wall * 1e3:.0f} ms/step, "
    f"thunk time {total:.0f} ms/step (threads overlap: thunk time can exceed wall)"
  )
  print("\nby kind:")
  for k, ms in per_kind.most_common():
    print(f"  {k:50s} {ms:9.1f} ms {100 * ms / total:5.1f}%")
  print(f"\ntop {args.top} instructions:")
  for name, ms in per_inst.most_common(args.top):
    label, shape = kinds.get(name, ("?", ""))
    print(f"  {name:32s} {label:36s} {shape:40s} {ms:8.1f} ms")


if __name__ == "__main__":
  main()
