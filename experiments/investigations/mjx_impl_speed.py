"""How fast does MJX compile and step MetaWorld drawer-open on this CPU, per `impl` and MuJoCo?

For each model (`adapted`: the stock model made loadable by MJX, `mjx_geometry.adapt_for_mjx`;
`reduced`: the same with only the gripper's claw/pad geoms and the drawer's geoms colliding,
iterations 5 / ls 8; `scene`: the task's MJX scene, `metaworld.build_spec(task, for_mjx=True)`),
each `impl` this mujoco-mjx offers (`jax`; `warp` where warp-lang and mujoco-warp are
installed) and each XLA option set
(`default`; `o0`: `xla_backend_optimization_level=0`, `xla_cpu_use_fusion_emitters=False`, passed
per compilation), it compiles `jit(scan(vmap(mjx.step)))` at each batch size and times it (median
of `--reps` calls of `--steps` steps). Every (model, impl, options) runs in its own process with a
time limit; warp's kernel cache lives in `--warp_cache_dir`, and `--cold_warp` first times one warp
compile in an empty cache. Run with either stack's venv from the repo root:
``python -m experiments.investigations.mjx_impl_speed --out=mjx_speed.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from absl import app, flags

_MODELS = flags.DEFINE_list("models", ["scene", "reduced"], "scene, reduced and/or adapted")
_IMPLS = flags.DEFINE_list("impls", ["jax", "warp"], "MJX impls; those not installed are skipped")
_XLA = flags.DEFINE_list("xla", ["o0", "default"], "XLA option sets: o0, default")
_BATCHES = flags.DEFINE_list("batches", ["1", "64"], "batch sizes (vmap over worlds)")
_STEPS = flags.DEFINE_integer("steps", 4, "mjx.step calls per timed call (lax.scan length)")
_REPS = flags.DEFINE_integer("reps", 3, "timed calls (median reported)")
_TIMEOUT = flags.DEFINE_integer("timeout_s", 900, "limit per (model, impl, options) process")
_SKIP = flags.DEFINE_list(
  "skip", [], "model:impl:xla triples not to run (e.g. adapted:jax:default, compiles of ~15 min)"
)
_WARP_CACHE = flags.DEFINE_string(
  "warp_cache_dir", "", "warp kernel cache (default: a fresh temporary folder per run)"
)
_COLD_WARP = flags.DEFINE_bool("cold_warp", True, "time a first warp compile in an empty cache")
_WARM = flags.DEFINE_integer(
  "warm_steps", 110, "expert env steps on the native model before the timed state (contacts on)"
)
_OUT = flags.DEFINE_string("out", "mjx_impl_speed.json", "result JSON")
_WORKER = flags.DEFINE_string("worker", "", "internal: model:impl:xla to run in this process")

TASK = "drawer-open"
# Bodies whose geoms keep their contype/conaffinity in the `reduced` model.
REDUCED_COLLIDERS = ("rightclaw", "rightpad", "leftclaw", "leftpad", "drawer_link")
XLA_OPTIONS = {
  "default": {},
  "o0": {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False},
}


def build_model(name: str):
  """The (model, data) of `name` after a seeded metaworld reset of drawer-open.

  Args:
    name: adapted, reduced or scene.

  Returns:
    ``(mujoco.MjModel, mujoco.MjData, info dict)``.
  """
  import mujoco
  import numpy as np

  from vipro_jax.envs.metaworld import core as mw
  from vipro_jax.envs.mjx import geometry as mjx_geometry

  if name == "scene":
    spec = mw.build_spec(TASK, for_mjx=True)  # the task's MJX scene (mjx_scene recipe)
  elif name in ("adapted", "reduced"):
    spec = mw.build_spec(TASK)
    mjx_geometry.adapt_for_mjx(spec)  # the stock model, only made loadable by MJX
    if name == "reduced":
      for g in spec.geoms:
        if g.parent.name not in REDUCED_COLLIDERS:
          g.contype = 0
          g.conaffinity = 0
      spec.option.iterations = 5
      spec.option.ls_iterations = 8
  else:
    raise ValueError(f"unknown model {name!r}: adapted, reduced or scene")
  model = spec.compile()
  data = mujoco.MjData(model)
  task = mw.MetaWorldTask(TASK, for_mjx=True)
  task.bind(model, data)
  task.reset(model, data, 0)
  # metaworld's own expert drives the native model until the gripper holds the handle (contacts).
  from metaworld.policies import ENV_POLICY_MAP

  policy = ENV_POLICY_MAP[f"{TASK}-v3"]()
  obs = task.raw_obs
  for _ in range(_WARM.value):
    task.set_action(model, data, np.clip(policy.get_action(obs), -1.0, 1.0))
    mujoco.mj_step(model, data, nstep=task.env.frame_skip)
    task.post_step(model, data)
    obs = task.raw_obs
  mujoco.mj_forward(model, data)
  colliders = int(
    sum(1 for i in range(model.ngeom) if model.geom_contype[i] or model.geom_conaffinity[i])
  )
  info = {
    "colliding_geoms": colliders,
    "iterations": int(model.opt.iterations),
    "ls_iterations": int(model.opt.ls_iterations),
    "warm_steps": _WARM.value,
    "ncon": int(data.ncon),
  }
  return model, data, info


def _batched_data(model, data, impl: str, batch: int):
  import jax
  import jax.numpy as jnp
  from mujoco import mjx

  if impl == "warp":
    # Contact/constraint capacity for all worlds together (warp allocates them across worlds).
    kw = {"naconmax": max(64, 32 * batch), "njmax": 256}
    return jax.vmap(
      lambda x: mjx.put_data(model, data, impl="warp", dummy_arg_for_batching=x, **kw)
    )(jnp.zeros(batch))
  dx = mjx.put_data(model, data, impl=impl) if _has_impl_arg() else mjx.put_data(model, data)
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), dx)


def _has_impl_arg() -> bool:
  import inspect

  from mujoco import mjx

  return "impl" in inspect.signature(mjx.put_data).parameters


def run_worker(spec: str) -> None:
  """Compiles and times one (model, impl, XLA options) at every batch; prints one JSON per batch.

  Args:
    spec: ``model:impl:xla``.
  """
  import jax
  import mujoco
  from mujoco import mjx

  name, impl, xla = spec.split(":")
  t0 = time.perf_counter()
  model, data, info = build_model(name)
  mx = mjx.put_model(model, impl=impl) if _has_impl_arg() else mjx.put_model(model)
  setup_s = time.perf_counter() - t0
  steps = _STEPS.value

  def rollout(d):
    def body(d, _):
      return jax.vmap(lambda x: mjx.step(mx, x))(d), None

    d, _ = jax.lax.scan(body, d, None, length=steps)
    return d

  for b in [int(x) for x in _BATCHES.value]:
    dx = _batched_data(model, data, impl, b)
    jax.block_until_ready(dx)
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    fn = jax.jit(rollout).lower(dx).compile(compiler_options=XLA_OPTIONS[xla] or None)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    out = fn(dx)
    jax.block_until_ready(out)
    first_s = time.perf_counter() - t  # warp: its kernels load (or compile) on the first call
    times = []
    for _ in range(_REPS.value):
      t = time.perf_counter()
      out = fn(dx)
      jax.block_until_ready(out)
      times.append(time.perf_counter() - t)
    med = statistics.median(times)
    qpos = jax.device_get(out.qpos)
    row = {
      "model": name,
      "impl": impl,
      "xla": xla,
      "batch": b,
      "mujoco": mujoco.__version__,
      "jax": jax.__version__,
      "setup_s": round(setup_s, 2),
      "compile_s": round(compile_s, 2),
      "first_call_s": round(first_s, 3),
      "ms_per_step": round(1e3 * med / steps, 3),
      "ms_per_step_all": [round(1e3 * x / steps, 3) for x in times],
      "physics_steps_per_s": round(b * steps / med, 1),
      "finite": bool(qpos.size and (abs(qpos) < 1e6).all()),
      "loadavg_1m_start": round(load0, 2),
      "loadavg_1m_end": round(os.getloadavg()[0], 2),
      **info,
    }
    print("RESULT " + json.dumps(row), flush=True)


def _available_impls() -> list[str]:
  impls = ["jax"]
  try:
    import mujoco_warp  # noqa: F401
    import warp  # noqa: F401

    if _has_impl_arg():
      impls.append("warp")
  except ImportError:
    pass
  return impls


def _run(spec: str, env: dict, timeout: int) -> list[dict]:
  cmd = [sys.executable, "-m", "experiments.investigations.mjx_impl_speed", f"--worker={spec}"]
  cmd += [
    f"--batches={','.join(_BATCHES.value)}",
    f"--steps={_STEPS.value}",
    f"--reps={_REPS.value}",
  ]
  cmd += [f"--warm_steps={_WARM.value}"]
  t = time.perf_counter()
  try:
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    out, err, rc = p.stdout, p.stderr, p.returncode
  except subprocess.TimeoutExpired as e:
    out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
    err, rc = f"timed out after {timeout} s", None
  rows = [json.loads(line[7:]) for line in out.splitlines() if line.startswith("RESULT ")]
  name, impl, xla = spec.split(":")
  done = {r["batch"] for r in rows}
  for b in [int(x) for x in _BATCHES.value]:
    if b not in done:
      tail = (err or "").strip().splitlines()[-3:]
      rows.append(
        {"model": name, "impl": impl, "xla": xla, "batch": b, "error": " | ".join(tail), "rc": rc}
      )
  for r in rows:
    r["process_wall_s"] = round(time.perf_counter() - t, 1)
    print(json.dumps(r), flush=True)
  return rows


def main(argv):
  del argv
  if _WORKER.value:
    run_worker(_WORKER.value)
    return
  import mujoco

  impls = [i for i in _IMPLS.value if i in _available_impls()]
  cache = _WARP_CACHE.value or tempfile.mkdtemp(prefix="warp_cache_")
  env = dict(os.environ, WARP_CACHE_PATH=cache)
  result = {
    "task": TASK,
    "mujoco": mujoco.__version__,
    "python": sys.executable,
    "uptime_start": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
    "impls": impls,
    "warp_cache_dir": cache,
    "rows": [],
  }
  if "warp" in impls and _COLD_WARP.value:
    cold = tempfile.mkdtemp(prefix="warp_cold_")
    model = _MODELS.value[0]
    t = time.perf_counter()
    rows = _run(f"{model}:warp:o0", dict(os.environ, WARP_CACHE_PATH=cold), _TIMEOUT.value)
    result["warp_cold_cache"] = {
      "model": model,
      "process_wall_s": round(time.perf_counter() - t, 1),
    }
    result["warp_cold_cache"]["rows"] = rows
    # The warm cache of every later process starts from this one.
    shutil.rmtree(cache, ignore_errors=True)
    shutil.copytree(cold, cache)
  for name in _MODELS.value:
    for impl in impls:
      for xla in _XLA.value:
        spec = f"{name}:{impl}:{xla}"
        if spec in _SKIP.value:
          continue
        result["rows"].extend(_run(spec, env, _TIMEOUT.value))
        with open(_OUT.value, "w") as f:
          json.dump(result, f, indent=1)
  result["uptime_end"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
  with open(_OUT.value, "w") as f:
    json.dump(result, f, indent=1)
  print(f"wrote {_OUT.value}")


if __name__ == "__main__":
  app.run(main)
