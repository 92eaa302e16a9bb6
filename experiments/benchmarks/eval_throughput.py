r"""Evaluation throughput: policy learning on frozen encoders (docs/measurements.md, Evaluation).

  python -m experiments.benchmarks.eval_throughput --part=bc            # (a)
  python -m experiments.benchmarks.eval_throughput --part=rollout \
      --encoder=scratch:resnet50 --image_size=256 --num_envs=8 [--baseline --repeats=3]  # (b)
  python -m experiments.benchmarks.eval_throughput --part=cell          # (c) estimate from (a)+(b)

(a) 20,000 BC steps on cached ResNet-50-sized features (5 MetaWorld demos = 2,500 x 2,048+4,
    batch 32): wall time including compilation for one cell (fused first-layer VJP), K cells in
    one vmap (per-cell time), plain autodiff JAX, and a plain PyTorch loop of the same model and
    batch (ratio). Features are random: the cost does not depend on their values.
(b) Rollout frames/s of the whole loop (physics + render + encode + policy, pipelined over two env
    groups and not) against each part alone; goal whole >= 0.9 x slowest part. The encoder is the
    protocol's (``--forward``, default the deployed forward); ``--baseline`` also times the
    model's own forward (the path before the deployed one) in the same run, alternating, so
    the two loops' frames/s compare side by side.
(c) One full ``paper`` BC cell per suite (20 evaluations x 50 episodes x horizon + demo features +
    training), estimated from the measured parts (a full MetaWorld cell is hours on 2 CPU cores).
Prints one JSON line per measurement.
"""

from __future__ import annotations

import json
import os
import time

from absl import app, flags

_PART = flags.DEFINE_enum("part", "all", ["all", "bc", "rollout", "cell"], "What to measure.")
_STEPS = flags.DEFINE_integer("steps", 20_000, "BC steps for (a).")
_K = flags.DEFINE_integer("cells", 3, "Cells trained in one vmap for (a).")
_TORCH = flags.DEFINE_bool("torch", True, "Include the PyTorch loop in (a).")
_PLAIN = flags.DEFINE_bool("plain", True, "Include the plain-autodiff JAX loop in (a).")
_ENCODER = flags.DEFINE_string("encoder", "scratch:resnet50", "Encoder for (b).")
_SUITE = flags.DEFINE_string("suite", "metaworld", "Suite for (b).")
_TASK = flags.DEFINE_string("task", "drawer-open", "Task for (b).")
_CAMERA = flags.DEFINE_string("camera", None, "Camera for (b) (default: the suite's first).")
_SIZE = flags.DEFINE_integer("image_size", 256, "Render size for (b).")
_NENV = flags.DEFINE_integer("num_envs", 8, "Envs stepped together in (b).")
_NSTEPS = flags.DEFINE_integer("rollout_steps", 20, "Loop steps timed in (b).")
_OUT = flags.DEFINE_string("out", None, "Append the JSON lines to this file.")
_FORWARD = flags.DEFINE_enum(
  "forward", "deployed", ["deployed", "plain"], "Encoder forward for (b) (config.encoder_forward)."
)
_BASELINE = flags.DEFINE_bool(
  "baseline", False, "(b): also time the plain forward (the old path) beside --forward."
)
_REPEATS = flags.DEFINE_integer("repeats", 1, "(b): alternating repetitions of each loop.")


def emit(d):
  """Prints `d` as one JSON line (and appends it to ``--out`` when set).

  Args:
    d: a JSON-able dict.

  Returns:
    None.
  """
  line = json.dumps(d, sort_keys=True)
  print(line, flush=True)
  if _OUT.value:
    with open(_OUT.value, "a") as f:
      f.write(line + "\n")


def bench_bc(steps: int, k: int):
  """(a): `bc.train_bc` wall time on random features (1 cell and `k` cells in one vmap), with
  optional plain-autodiff Flax and PyTorch baselines (flags).

  Args:
    steps: BC steps per run.
    k: cells trained together in the vmapped run.

  Returns:
    The emitted dict (seconds per run and speed-ups, keyed by measurement).
  """
  import jax
  import jax.numpy as jnp
  import numpy as np
  import optax

  from vipro_jax.policies import bc

  n, d, a = 2500, 2048 + 4, 4
  rng = np.random.default_rng(0)
  x = rng.normal(size=(n, d)).astype(np.float32)
  y = rng.uniform(-1, 1, size=(n, a)).astype(np.float32)
  eval_every = 1000 if steps >= 1000 else steps
  hyper = bc.BCHyper(num_steps=steps, eval_every=eval_every)
  out = {"bench": "bc", "steps": steps, "rows": n, "dim": d, "load": os.getloadavg()[0]}

  t = time.perf_counter()
  bc.train_bc(x, y, jax.random.split(jax.random.key(0), 1), hyper)
  out["jax_fused_1cell_s"] = time.perf_counter() - t
  t = time.perf_counter()
  bc.train_bc(x, y, jax.random.split(jax.random.key(1), k), hyper)
  out[f"jax_fused_{k}cells_s"] = time.perf_counter() - t
  out["jax_fused_per_cell_s"] = out[f"jax_fused_{k}cells_s"] / k

  if _PLAIN.value:  # the same model with flax BatchNorm + Dense, plain autodiff
    import flax.linen as nn

    class Plain(nn.Module):
      @nn.compact
      def __call__(self, z, train):
        z = nn.BatchNorm(use_running_average=not train, momentum=0.9)(z)
        z = jnp.tanh(nn.Dense(256)(z))
        z = jnp.tanh(nn.Dense(256)(z))
        return nn.Dense(a)(z)

    m = Plain()
    tx = optax.adam(1e-3)
    v = m.init(jax.random.key(0), x[:2], train=False)
    st = (v["params"], v["batch_stats"], tx.init(v["params"]))
    xs, ys = jnp.asarray(x), jnp.asarray(y)

    @jax.jit
    def chunk(st, key):
      def body(c, kk):
        p, b, o = c
        i = jax.random.randint(kk, (32,), 0, n)

        def lf(p):
          pr, upd = m.apply(
            {"params": p, "batch_stats": b}, xs[i], train=True, mutable=["batch_stats"]
          )
          return jnp.mean((pr - ys[i]) ** 2), upd["batch_stats"]

        (l, b2), g = jax.value_and_grad(lf, has_aux=True)(p)
        u, o = tx.update(g, o, p)
        return (optax.apply_updates(p, u), b2, o), l

      return jax.lax.scan(body, st, jax.random.split(key, eval_every))

    t = time.perf_counter()
    for e in range(steps // eval_every):
      st, l = chunk(st, jax.random.key(e))
    jax.block_until_ready(l)
    out["jax_plain_autodiff_s"] = time.perf_counter() - t

  if _TORCH.value:
    import torch

    torch.manual_seed(0)
    net = torch.nn.Sequential(
      torch.nn.BatchNorm1d(d),
      torch.nn.Linear(d, 256),
      torch.nn.Tanh(),
      torch.nn.Linear(256, 256),
      torch.nn.Tanh(),
      torch.nn.Linear(256, a),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    xt, yt = torch.tensor(x), torch.tensor(y)
    t = time.perf_counter()
    for _ in range(steps):
      i = torch.randint(0, n, (32,))
      loss = torch.mean((net(xt[i]) - yt[i]) ** 2)
      opt.zero_grad()
      loss.backward()
      opt.step()
    out["torch_s"] = time.perf_counter() - t
    out["torch_threads"] = torch.get_num_threads()
    out["speedup_fused_1cell_vs_torch"] = out["torch_s"] / out["jax_fused_1cell_s"]
    out["speedup_fused_per_cell_vs_torch"] = out["torch_s"] / out["jax_fused_per_cell_s"]
  emit(out)
  return out


def bench_rollout():
  """(b): evaluation-loop parts per second (physics, render, encode, policy) and the pipelined
  loop, for the flags' suite, task, encoder, image size and env count; with ``--baseline`` the
  plain forward's encode and loop beside ``--forward``'s, alternating in one run.

  Returns:
    The emitted dict (frames per second of each part, the slowest part, the loop's fps; with
    ``--baseline`` the same under ``plain_*`` keys and the ratios).
  """
  import jax
  import jax.numpy as jnp
  import numpy as np

  from vipro_jax import envs
  from vipro_jax.evaluation import cells as cells_lib
  from vipro_jax.evaluation.rollout import run_episodes
  from vipro_jax.policies import bc

  suite, task, size, n = _SUITE.value, _TASK.value, _SIZE.value, _NENV.value
  cam = _CAMERA.value or envs.list_cameras(suite)[0]
  steps = _NSTEPS.value
  forwards = [_FORWARD.value] + (["plain"] if _BASELINE.value and _FORWARD.value != "plain" else [])
  bundles = {
    f: cells_lib.load_encoder_bundle(_ENCODER.value, "bench", image_size=size, forward=f)
    for f in forwards
  }
  out = {
    "bench": "rollout",
    "suite": suite,
    "task": task,
    "camera": cam,
    "image_size": size,
    "num_envs": n,
    "encoder": _ENCODER.value,
    "forward": bundles[forwards[0]].forward,
    "steps": steps,
    "repeats": _REPEATS.value,
    "load": os.getloadavg()[0],
  }
  seeds = list(range(n))

  def time_env(render):
    env = envs.make(suite, task, cameras=[cam], image_size=size, num_envs=n, render=render)
    env.reset(seeds)
    act = np.zeros((n, env.action_dim), np.float32)
    env.step(act)
    t = time.perf_counter()
    for _ in range(steps):
      o, *_ = env.step(act)
    dt = time.perf_counter() - t
    env.close()
    return dt, o

  dt_phys, _ = time_env(False)
  dt_both, obs = time_env(True)
  out["physics_fps"] = n * steps / dt_phys
  out["render_fps"] = n * steps / max(dt_both - dt_phys, 1e-9)
  out["physics_render_fps"] = n * steps / dt_both
  pix = obs["pixels"][cam]
  half = pix[: n // 2]  # the pipelined loop encodes one group of n // 2 at a time
  embeds = {f: b.embed_fn for f, b in bundles.items()}
  for f in forwards:
    jax.block_until_ready(embeds[f](pix))
    jax.block_until_ready(embeds[f](half))
  enc_t = {f: [] for f in forwards}
  enc_half = {f: [] for f in forwards}
  reps = max(2, steps // 4)
  for _ in range(_REPEATS.value):
    for f in forwards:
      t = time.perf_counter()
      for _ in range(reps):
        r = embeds[f](pix)
      jax.block_until_ready(r)
      enc_t[f].append(n * reps / (time.perf_counter() - t))
      t = time.perf_counter()
      for _ in range(reps):
        r = embeds[f](half)
      jax.block_until_ready(r)
      enc_half[f].append(len(half) * reps / (time.perf_counter() - t))
  feat = embeds[forwards[0]](pix)
  d = feat.shape[-1] + obs["proprio"].shape[-1]
  act_dim = 4 if suite == "metaworld" else 9
  model = bc.make_model(act_dim, bc.BCHyper())
  v = model.init(jax.random.key(0), jnp.zeros((2, d)))
  act = jax.jit(bc.make_act_fn(model))
  xin = bc.policy_inputs(feat, obs["proprio"])
  jax.block_until_ready(act(v["params"], v["batch_stats"], xin))
  t = time.perf_counter()
  for _ in range(steps):
    r = act(v["params"], v["batch_stats"], xin)
  jax.block_until_ready(r)
  out["policy_fps"] = n * steps / (time.perf_counter() - t)

  @jax.jit
  def pol(f, prop):
    return act(v["params"], v["batch_stats"], bc.policy_inputs(f, prop))

  def actor_of(embed):
    def actor(o, slot_cell, key):
      return {"action": pol(embed(o["pixels"][cam]), jnp.asarray(o["proprio"]))}

    return actor

  def make_groups(pipeline):
    if pipeline:
      return [
        envs.make(suite, task, cameras=[cam], image_size=size, num_envs=n // 2, render=True),
        envs.make(suite, task, cameras=[cam], image_size=size, num_envs=n - n // 2, render=True),
      ]
    return [envs.make(suite, task, cameras=[cam], image_size=size, num_envs=n, render=True)]

  loops = {(f, p): [] for f in forwards for p in (False, True)}
  groups = {p: make_groups(p) for p in (False, True)}
  try:
    for f in forwards:
      for p in (False, True):
        run_episodes(groups[p], actor_of(embeds[f]), seeds, horizon=2)  # compile both shapes
    for _ in range(_REPEATS.value):
      for f in forwards:  # alternating: both forwards see the same machine state
        for p in (False, True):
          t = time.perf_counter()
          run_episodes(groups[p], actor_of(embeds[f]), seeds, horizon=steps)
          loops[(f, p)].append(n * steps / (time.perf_counter() - t))
  finally:
    for gs in groups.values():
      for g in gs:
        g.close()
  for f in forwards:
    pre = "" if f == forwards[0] else "plain_"
    out[pre + "encode_fps"] = float(np.median(enc_t[f]))
    out[pre + "encode_half_batch_fps"] = float(np.median(enc_half[f]))
    parts = {
      "physics_fps": out["physics_fps"],
      "render_fps": out["render_fps"],
      "encode_fps": out[pre + "encode_fps"],
      "policy_fps": out["policy_fps"],
    }
    out[pre + "slowest_part"] = min(parts, key=parts.get)
    out[pre + "slowest_part_fps"] = min(parts.values())
    out[pre + "serial_sum_fps"] = 1.0 / sum(1.0 / v_ for v_ in parts.values())
    out[pre + "loop_serial_fps"] = float(np.median(loops[(f, False)]))
    out[pre + "loop_pipelined_fps"] = float(np.median(loops[(f, True)]))
    out[pre + "loop_vs_slowest"] = out[pre + "loop_pipelined_fps"] / out[pre + "slowest_part_fps"]
  if len(forwards) > 1:
    out["loop_speedup_vs_plain"] = out["loop_pipelined_fps"] / out["plain_loop_pipelined_fps"]
    out["encode_speedup_vs_plain"] = out["encode_fps"] / out["plain_encode_fps"]
  out["load_after"] = os.getloadavg()[0]
  emit(out)
  return out


def estimate_cell(bc_out: dict | None, roll: dict | None):
  """(c): one paper BC cell = demo features + 20k steps + 20 x 50 episodes x horizon frames.

  Emits one estimate per suite (the time estimate only for the suite `roll` measured).

  Args:
    bc_out: `bench_bc`'s dict, or None.
    roll: `bench_rollout`'s dict, or None.

  Returns:
    None.
  """
  from vipro_jax import envs

  train_s = (bc_out or {}).get("jax_fused_1cell_s")
  for suite in ("metaworld", "kitchen"):
    horizon = envs.SUITES[suite].horizon
    frames_eval = 20 * 50 * horizon
    frames_demo = 5 * horizon
    d = {
      "bench": "paper_cell_estimate",
      "suite": suite,
      "eval_frames": frames_eval,
      "demo_frames": frames_demo,
      "train_s": train_s,
    }
    if roll and roll.get("suite") == suite:
      d["loop_fps"] = roll["loop_pipelined_fps"]
      d["encode_fps"] = roll["encode_fps"]
      d["estimated_s"] = (
        (train_s or 0) + frames_eval / roll["loop_pipelined_fps"] + frames_demo / roll["encode_fps"]
      )
      d["estimated_h"] = d["estimated_s"] / 3600
      d["measured_with"] = {k: roll[k] for k in ("encoder", "image_size", "num_envs")}
    emit(d)


def main(argv):
  """Runs the ``--part`` selected: bc, rollout, cell (bc + rollout + estimate) or all.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  part = _PART.value
  bc_out = roll = None
  if part in ("all", "bc", "cell"):
    bc_out = bench_bc(_STEPS.value, _K.value)
  if part in ("all", "rollout", "cell"):
    roll = bench_rollout()
  if part in ("all", "cell"):
    estimate_cell(bc_out, roll)


if __name__ == "__main__":
  app.run(main)
