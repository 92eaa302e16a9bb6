"""Native MuJoCo backend of `vipro_jax.envs.base.BatchedEnv`: N task cores on one compiled model
(copied per env when reset writes into it), stepped in a thread pool, rendered in the caller.
"""

from __future__ import annotations

import concurrent.futures
import copy
import os
import signal
from typing import Any, Callable, Sequence

import mujoco
import numpy as np

from vipro_jax.envs import rendering, suites
from vipro_jax.envs.base import BatchedEnv, EnvSpec, check_actions


def default_num_threads(num_envs: int) -> int:
  """Threads for `num_envs` envs: the CPUs this process may use, at most one per env.

  Args:
    num_envs: N.

  Returns:
    An int in [1, N].
  """
  try:
    ncpu = len(os.sched_getaffinity(0))
  except AttributeError:
    ncpu = os.cpu_count() or 1
  return max(1, min(ncpu, num_envs))


class NativeBatchedEnv(BatchedEnv):
  """Batched native-MuJoCo env.

  The model is compiled once from ``core.build_spec(for_mjx=False)`` and shared read-only by the N
  envs when the core declares no `per_episode_model_fields`; otherwise every env gets its own
  copy. Each env has its own ``MjData`` bound to its own core. ``step`` splits the envs into
  contiguous chunks over a thread pool (MuJoCo releases the GIL inside ``mj_step``); results do
  not depend on the thread count. Rendering runs afterwards in the calling thread with one
  `BatchRenderer` over all envs and cameras; ``mesh_cell`` (metres, 0 = off) simplifies the
  visual-only meshes it draws (`rendering.simplify_visual_meshes`).
  """

  def __init__(
    self,
    core_factory: Callable[[], Any],
    num_envs: int,
    cameras: Sequence[str],
    image_size: int = 256,
    render: bool = True,
    seed: int = 0,
    num_threads: int = 0,
    extra_flip: bool | None = None,
    mesh_cell: float = 0.0,
  ):
    self.cores = [core_factory() for _ in range(num_envs)]
    self._mesh_cell = float(mesh_cell)
    core0 = self.cores[0]
    # A core made for MJX (MetaWorld `for_mjx=True`) keeps its adapted geometry here too, so the
    # two backends can be compared on the same model.
    self.model = core0.build_spec(for_mjx=bool(getattr(core0, "for_mjx", False))).compile()
    rendering.fast_render_settings(self.model, image_size)
    if tuple(getattr(core0, "per_episode_model_fields", ())):
      self.models = [self.model] + [copy.copy(self.model) for _ in range(num_envs - 1)]
    else:
      self.models = [self.model] * num_envs
    self.datas = [mujoco.MjData(m) for m in self.models]
    for c, m, d in zip(self.cores, self.models, self.datas):
      c.bind(m, d)
    mujoco.mj_forward(self.model, self.datas[0])
    self._render = bool(render)
    self._flip = bool(getattr(core0, "extra_flip", False) if extra_flip is None else extra_flip)
    self._renderer = None
    state_dim = int(getattr(core0, "state_dim", 0)) or None
    self._seed = int(seed)
    self._episode = 0
    self._t = np.zeros(num_envs, np.int32)
    self._hist = np.zeros((num_envs, int(core0.horizon)), bool)
    self._ready = False
    nt = int(num_threads) or default_num_threads(num_envs)
    self.num_threads = max(1, min(nt, num_envs))
    self._pool = (
      concurrent.futures.ThreadPoolExecutor(self.num_threads) if self.num_threads > 1 else None
    )
    bounds = np.linspace(0, num_envs, self.num_threads + 1).astype(int)
    self._chunks = [range(bounds[k], bounds[k + 1]) for k in range(self.num_threads)]
    if state_dim is None:
      core0.reset(self.models[0], self.datas[0], 0)
      state_dim = int(core0.observe(self.models[0], self.datas[0])[1].shape[0])
    self.spec = EnvSpec.of_core(
      core0,
      num_envs,
      state_dim,
      cameras=cameras,
      image_size=image_size,
      render=self._render,
      backend="native",
    )
    self._where = f"{self.spec.suite}/{self.spec.task} (native)"

  # --- helpers ---------------------------------------------------------------------------------
  def _map(self, fn: Callable[[int], Any]) -> list:
    """Runs fn(i) for every env, chunked over the thread pool; returns results in env order."""

    def run(chunk):
      return [fn(i) for i in chunk]

    if self._pool is None:
      return run(range(self.num_envs))
    out = []
    for part in self._pool.map(run, self._chunks):
      out.extend(part)
    return out

  def _renderer_or_make(self) -> rendering.BatchRenderer:
    if self._renderer is None:
      self._renderer = rendering.BatchRenderer(
        self.model, self.image_size, self.cameras, extra_flip=self._flip, mesh_cell=self._mesh_cell
      )
    return self._renderer

  def render(self) -> dict[str, np.ndarray]:
    """See BatchedEnv.render; ``{}`` when the env has no cameras."""
    if not self.cameras:
      return {}
    return self._renderer_or_make().render(self.datas)

  def _obs(self, per_env: list) -> dict[str, Any]:
    obs = {
      "proprio": np.stack([p for p, _ in per_env]).astype(np.float32),
      "state": np.stack([s for _, s in per_env]).astype(np.float32),
    }
    if self._render and self.cameras:
      obs["pixels"] = self.render()
    return obs

  # --- API -------------------------------------------------------------------------------------
  def reset(self, seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """See BatchedEnv.reset; None seeds = seed + episode * N + [0, N)."""
    seeds = self._episode_seeds(seeds)

    def one(i):
      core, m, d = self.cores[i], self.models[i], self.datas[i]
      core.reset(m, d, seeds[i])
      return core.observe(m, d)

    per_env = self._map(one)
    self._t[:] = 0
    self._hist[:] = False
    self._ready = True
    self.last_seeds = list(seeds)
    return self._obs(per_env)

  def step(self, actions) -> tuple[dict[str, Any], np.ndarray, np.ndarray, dict]:
    """See BatchedEnv.step."""
    a = self._checked_actions(actions, self._ready)

    def one(i):
      core, m, d = self.cores[i], self.models[i], self.datas[i]
      core.set_action(m, d, a[i])
      mujoco.mj_step(m, d, nstep=core.frame_skip)
      core.post_step(m, d)
      p, s = core.observe(m, d)
      return p, s, core.reward(m, d), core.solved(m, d)

    res = self._map(one)
    done, info = self._record_step(
      [r[3] for r in res], lambda i, h: self.cores[i].episode_success(h)
    )
    obs = self._obs([(r[0], r[1]) for r in res])
    return obs, np.array([r[2] for r in res], np.float32), done, info

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None
    if self._pool is not None:
      self._pool.shutdown(wait=True)
      self._pool = None
    for c in self.cores:
      close = getattr(c, "close", None)
      if close is not None:
        close()


def make_native(
  suite: str, task: str, num_envs: int, core_kwargs: dict | None = None, **kwargs
) -> NativeBatchedEnv:
  """A threaded `NativeBatchedEnv` of (suite, task) from the suite table (no registry import).

  Args:
    suite, task: the task.
    num_envs: N.
    core_kwargs: passed to the task core.
    **kwargs: `NativeBatchedEnv` options (cameras, image_size, render, seed, num_threads, ...).

  Returns:
    The env.
  """
  factory = suites.suite_info(suite).load_factory()
  kw = dict(core_kwargs or {})
  return NativeBatchedEnv(lambda: factory(task, **kw), num_envs=int(num_envs), **kwargs)


def _worker_main(conn, suite: str, task: str, env_kwargs: dict) -> None:
  """Subprocess loop of `ProcessBatchedEnv`: owns a single-threaded NativeBatchedEnv."""
  # Ctrl-C reaches the whole process group: the parent decides (its KeyboardInterrupt closes
  # the workers), so a worker neither dies mid-step nor prints a traceback of its own.
  signal.signal(signal.SIGINT, signal.SIG_IGN)
  os.environ.setdefault("MUJOCO_GL", "egl")
  env = None
  try:
    env = make_native(suite, task, num_threads=1, **env_kwargs)
    conn.send(("ok", (env.spec, getattr(env, "model", None) is not None)))
    while True:
      cmd, arg = conn.recv()
      if cmd == "reset":
        conn.send(("ok", env.reset(arg)))
      elif cmd == "step":
        conn.send(("ok", env.step(arg)))
      elif cmd == "render":
        conn.send(("ok", env.render()))
      elif cmd == "close":
        conn.send(("ok", None))
        break
  except Exception as e:  # pylint: disable=broad-except
    import traceback  # pylint: disable=import-outside-toplevel

    try:
      conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    except Exception:  # pylint: disable=broad-except
      pass
  finally:
    if env is not None:
      env.close()
    conn.close()


class ProcessBatchedEnv(BatchedEnv):
  """Native envs split over `num_workers` subprocesses (one per core): physics, task logic AND
  rendering run in parallel, unlike threads where only `mj_step` leaves the GIL. Same results as
  `NativeBatchedEnv` (each env is independent); workers are started with "spawn"."""

  def __init__(self, suite: str, task: str, num_envs: int, num_workers: int = 0, **env_kwargs):
    import multiprocessing as mp  # pylint: disable=import-outside-toplevel

    nw = int(num_workers) or default_num_threads(num_envs)
    nw = max(1, min(nw, num_envs))
    bounds = np.linspace(0, num_envs, nw + 1).astype(int)
    self._sizes = [int(bounds[k + 1] - bounds[k]) for k in range(nw)]
    self._bounds = bounds
    ctx = mp.get_context("spawn")
    self._conns, self._procs = [], []
    for size in self._sizes:
      parent, child = ctx.Pipe()
      p = ctx.Process(
        target=_worker_main, args=(child, suite, task, dict(env_kwargs, num_envs=size)), daemon=True
      )
      p.start()
      child.close()
      self._conns.append(parent)
      self._procs.append(p)
    specs = [self._recv(c)[0] for c in self._conns]
    s0 = specs[0]
    self.spec = EnvSpec(**{**s0.__dict__, "num_envs": int(num_envs), "backend": "native"})
    self._where = f"{suite}/{task} (native, {nw} processes)"
    self._seed = int(env_kwargs.get("seed", 0))
    self._episode = 0

  def _recv(self, conn):
    try:
      status, payload = conn.recv()
    except EOFError as e:
      raise RuntimeError(
        f"{getattr(self, '_where', 'env worker')}: a worker process died (with "
        "'spawn' the main module must be importable, e.g. not `python -`)"
      ) from e
    if status != "ok":
      raise RuntimeError(f"env worker failed: {payload}")
    return payload

  def _all(self, cmd, args):
    for c, a in zip(self._conns, args):
      c.send((cmd, a))
    return [self._recv(c) for c in self._conns]

  @staticmethod
  def _cat_obs(parts):
    obs = {
      "proprio": np.concatenate([p["proprio"] for p in parts]),
      "state": np.concatenate([p["state"] for p in parts]),
    }
    if "pixels" in parts[0]:
      obs["pixels"] = {
        c: np.concatenate([p["pixels"][c] for p in parts]) for c in parts[0]["pixels"]
      }
    return obs

  def reset(self, seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """See BatchedEnv.reset; each worker process resets its slice of the envs."""
    seeds = self._episode_seeds(seeds)
    b = self._bounds
    parts = self._all("reset", [seeds[b[k] : b[k + 1]] for k in range(len(self._sizes))])
    return self._cat_obs(parts)

  def step(self, actions):
    """See BatchedEnv.step; the workers' results concatenated in env order."""
    a = check_actions(actions, self.num_envs, self.action_dim, self._where)
    b = self._bounds
    parts = self._all("step", [a[b[k] : b[k + 1]] for k in range(len(self._sizes))])
    obs = self._cat_obs([p[0] for p in parts])
    rew = np.concatenate([p[1] for p in parts])
    done = np.concatenate([p[2] for p in parts])
    info = {k: np.concatenate([p[3][k] for p in parts]) for k in parts[0][3]}
    return obs, rew, done, info

  def render(self):
    """See BatchedEnv.render."""
    parts = self._all("render", [None] * len(self._conns))
    return {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}

  def close(self) -> None:
    for c in self._conns:
      try:
        c.send(("close", None))
        c.recv()
      except Exception:  # pylint: disable=broad-except
        pass
    for p in self._procs:
      p.join(timeout=10)
      if p.is_alive():
        p.terminate()
    self._conns, self._procs = [], []
