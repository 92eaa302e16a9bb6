r"""Where one BC training step's time goes on XLA CPU (the evaluation recipe's inner loop).

    python -m experiments.investigations.bc_step_profile [--steps=2000] [--reps=3]
    XLA_FLAGS=--xla_cpu_enable_fast_math=true python -m experiments.investigations.bc_step_profile

Times, in ms per step (median of ``--reps`` jitted ``lax.scan`` runs of ``--steps`` steps, after a
compiling warm-up), on ResNet-50-sized cached features (2,500 rows of 2,048 + 4 numbers, batch 32,
4 actions): the BC step as `vipro_jax.policies.bc.train_bc` runs one cell (no vmap), the same
step vmapped over K = 1, the forward + backward with a plain SGD update instead of Adam, and the
Adam update of the policy's parameters alone. Prints one JSON line; XLA flags come from the
environment, so comparing flags means one process per setting.
"""

from __future__ import annotations

import json
import os
import statistics
import time

from absl import app, flags

_STEPS = flags.DEFINE_integer("steps", 2000, "Steps per timed scan.")
_REPS = flags.DEFINE_integer("reps", 3, "Timed scans per variant (median reported).")


def _time(fn, *args) -> float:
  """Median seconds of fn(*args) over the reps, after one compiling call."""
  import jax

  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(_REPS.value):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def main(argv):
  """Prints where one BC training step's time goes.

  Args:
    argv: absl's leftover arguments (unused).
  """
  del argv
  import jax
  import jax.numpy as jnp
  import numpy as np
  import optax

  from vipro_jax.policies import bc

  n, d, a, steps = 2500, 2048 + 4, 4, _STEPS.value
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(n, d)).astype(np.float32))
  y = jnp.asarray(rng.uniform(-1, 1, size=(n, a)).astype(np.float32))
  hyper = bc.BCHyper()
  model = bc.make_model(a, hyper)
  adam = bc.make_optimizer(hyper)
  key = jax.random.key(0)
  out = {"steps": steps, "reps": _REPS.value, "xla_flags": os.environ.get("XLA_FLAGS", "")}
  out["load_before"] = os.getloadavg()[0]

  state = bc.init_state(key, model, adam, d)
  chunk = bc.make_train_chunk(model, adam, hyper.batch_size, steps)
  one = jax.jit(lambda s, k: chunk(s, k, x, y, n)[1])
  out["step_ms"] = 1e3 * _time(one, state, key) / steps

  stacked = jax.tree.map(lambda v: v[None], state)
  vm = jax.jit(jax.vmap(lambda s, k: chunk(s, k, x, y, n)[1]))
  out["step_vmap_k1_ms"] = 1e3 * _time(vm, stacked, key[None]) / steps

  sgd = optax.sgd(1e-3)
  sgd_chunk = bc.make_train_chunk(model, sgd, hyper.batch_size, steps)
  sgd_state = bc.init_state(key, model, sgd, d)
  sgd_one = jax.jit(lambda s, k: sgd_chunk(s, k, x, y, n)[1])
  out["forward_backward_sgd_ms"] = 1e3 * _time(sgd_one, sgd_state, key) / steps

  params, opt_state = state.params, state.opt_state
  grads = jax.tree.map(lambda p: 1e-3 * jnp.ones_like(p), params)

  @jax.jit
  def adam_only(params, opt_state):
    def body(c, _):
      p, o = c
      u, o = adam.update(grads, o, p)
      return (optax.apply_updates(p, u), o), None

    return jax.lax.scan(body, (params, opt_state), None, length=steps)[0]

  out["adam_update_ms"] = 1e3 * _time(adam_only, params, opt_state) / steps
  out["num_params"] = int(sum(p.size for p in jax.tree.leaves(params)))
  out["load_after"] = os.getloadavg()[0]
  print(json.dumps(out, sort_keys=True), flush=True)


if __name__ == "__main__":
  app.run(main)
