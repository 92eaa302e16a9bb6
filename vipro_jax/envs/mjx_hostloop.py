"""MJX backend for suites without a pure-JAX task core: jitted, vmapped physics on device, host task
logic; a `vipro_jax.envs.base.BatchedEnv` with the native backend's observations, rewards and flags.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Sequence

import mujoco
import numpy as np

from vipro_jax.envs import rendering
from vipro_jax.envs.base import BatchedEnv, EnvSpec

# Physics-state fields synced between host MjData and mjx.Data (both directions on reset).
SYNC_FIELDS = ("qpos", "qvel", "act", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart")
# Fields set on the host by set_action and sent to the device every step.
ACTION_FIELDS = ("ctrl", "mocap_pos", "mocap_quat")


def _jax():
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from mujoco import mjx  # pylint: disable=import-outside-toplevel

  return jax, jnp, mjx


_JITTED: dict[str, Any] = {}


def _jitted():
  """Module-level jitted physics function: the model is an ARGUMENT, so every env of the
  same task and batch size shares one compilation (jax's jit cache)."""
  if not _JITTED:
    jax, _, mjx = _jax()

    def with_fields(m, names, fields):
      return m.replace(**dict(zip(names, fields))) if names else m

    def physics(m, fields, d, frame_skip, names):
      def one(f, x):
        mm = with_fields(m, names, f)

        # mjx.step may widen integer fields (contact ids int32 -> int64 under JAX_ENABLE_X64);
        # the loop carry keeps the input's dtypes.
        def body(_, y):
          return jax.tree.map(lambda new, old: new.astype(old.dtype), mjx.step(mm, y), y)

        return jax.lax.fori_loop(0, frame_skip, body, x)

      return jax.vmap(one)(fields, d)

    _JITTED["physics"] = jax.jit(physics, static_argnames=("frame_skip", "names"))
  return _JITTED


class HostLoopMjxBatchedEnv(BatchedEnv):
  """Batched MJX env with host task logic (used by ``envs.make(..., backend="mjx")`` only when
  `jax_task.jax_task_available(suite)` is False; `mjx_backend.MjxBatchedEnv` is the pure-JAX path).

  Physics: the model from ``core.build_spec(for_mjx=True)`` is put on the device once; the core's
  `per_episode_model_fields` are batched over envs and vmapped with ``mjx.Data``. One env step =
  ``frame_skip`` ``mjx.step`` calls in ``lax.fori_loop``, compiled once per (task, N) per process.
  Task logic is the native backend's code, run on the host by one core multiplexed over the N envs
  (per env its task state and model fields are restored on a host ``MjData``); per step the device
  sends back the physics state and receives ctrl and mocap, so host work is O(N) Python per step.
  `step_physics` is exposed for pure-physics timing. Rendering uses the native renderer on the
  synced states.
  """

  def __init__(
    self,
    core_factory: Callable[[], Any],
    num_envs: int,
    cameras: Sequence[str],
    image_size: int = 256,
    render: bool = True,
    seed: int = 0,
    device=None,
  ):
    jax, jnp, mjx = _jax()
    self._jax, self._jnp, self._mjx = jax, jnp, mjx
    core = core_factory_for_mjx(core_factory)
    self.core = core
    self.host_model = core.build_spec(for_mjx=True).compile()
    rendering.fast_render_settings(self.host_model, image_size)
    self.host_data = mujoco.MjData(self.host_model)
    core.bind(self.host_model, self.host_data)  # may adjust the model (MetaWorld mocap welds)
    mujoco.mj_forward(self.host_model, self.host_data)
    self.model_fields = tuple(getattr(core, "per_episode_model_fields", ()))
    self._base_fields = {f: getattr(self.host_model, f).copy() for f in self.model_fields}
    self.device = device or jax.devices()[0]
    try:
      self.mjx_model = mjx.put_model(self.host_model, device=self.device)
    except NotImplementedError as e:
      raise NotImplementedError(
        f"MJX cannot load {core.suite}/{core.task} ({e}); the task core's build_spec("
        "for_mjx=True) must adapt the geometry"
      ) from e
    self._d0 = mjx.put_data(self.host_model, self.host_data, device=self.device)
    n = int(num_envs)
    self._n = n
    self._render = bool(render)
    self._renderer = None
    self._render_datas = None
    self._seed = int(seed)
    self._episode = 0
    self._t = np.zeros(n, np.int32)
    self._hist = np.zeros((n, int(core.horizon)), bool)
    self._ready = False
    self._task_states: list[Any] = [None] * n
    self._fields = {f: np.repeat(v[None], n, 0) for f, v in self._base_fields.items()}
    self._host = {f: np.repeat(getattr(self.host_data, f)[None].copy(), n, 0) for f in SYNC_FIELDS}
    self._host["time"] = np.zeros(n)
    self._dev = None
    core.reset(self.host_model, self.host_data, 0)
    state_dim = int(core.observe(self.host_model, self.host_data)[1].shape[0])
    self.spec = EnvSpec.of_core(
      core,
      n,
      state_dim,
      cameras=cameras,
      image_size=image_size,
      render=self._render,
      backend="mjx",
    )
    self._where = f"{self.spec.suite}/{self.spec.task} (mjx)"

  # --- host <-> device -------------------------------------------------------------------------
  def _load_env(self, i: int) -> None:
    """Puts env i's task state, model fields and physics state into the host core/model/data."""
    m, d = self.host_model, self.host_data
    for f in self.model_fields:
      getattr(m, f)[:] = self._fields[f][i]
    for f in SYNC_FIELDS:
      getattr(d, f)[:] = self._host[f][i]
    d.time = float(self._host["time"][i])
    self.core.set_task_state(self._task_states[i])

  def _save_env(self, i: int, with_model: bool = False) -> None:
    d = self.host_data
    for f in SYNC_FIELDS:
      self._host[f][i] = getattr(d, f)
    self._host["time"][i] = d.time
    if with_model:
      for f in self.model_fields:
        self._fields[f][i] = getattr(self.host_model, f)
    self._task_states[i] = self.core.get_task_state()

  def _push(self) -> None:
    """Builds the batched mjx.Data from the host arrays (after reset)."""
    jax = self._jax
    n = self._n
    # Broadcast on the host and transfer once (eager jnp ops would compile one kernel per shape).
    if getattr(self, "_d0_host", None) is None:
      self._d0_host = jax.device_get(self._d0)
    tree = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), self._d0_host)
    put = {
      f: self._host[f].astype(np.asarray(getattr(self._d0_host, f)).dtype) for f in SYNC_FIELDS
    }
    put["time"] = self._host["time"].astype(np.asarray(self._d0_host.time).dtype)
    batched = jax.device_put(tree.replace(**put), self.device)
    fields = tuple(jax.device_put(self._fields[f], self.device) for f in self.model_fields)
    # No mjx.forward here: mjx.step recomputes every derived quantity from the state fields at
    # its start, so (qpos, qvel, act, ctrl, mocap, warm start, time) is the whole state (and one
    # compile fewer: forward costs as much to compile as step).
    self._dev_fields = fields
    self._dev = batched

  def _pull(self) -> None:
    jax = self._jax
    got = jax.device_get({f: getattr(self._dev, f) for f in SYNC_FIELDS + ("time",)})
    for f, v in got.items():
      self._host[f] = np.array(v, dtype=np.float64)

  def step_physics(self) -> None:
    """One env step of pure device physics with the current ctrl/mocap (timing, parity)."""
    self._dev = _jitted()["physics"](
      self.mjx_model,
      self._dev_fields,
      self._dev,
      frame_skip=int(self.core.frame_skip),
      names=self.model_fields,
    )

  # --- API -------------------------------------------------------------------------------------
  def reset(self, seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """See BatchedEnv.reset; the numpy core resets each env on the host, then the device copy."""
    seeds = self._episode_seeds(seeds)
    m, d = self.host_model, self.host_data
    per_env = []
    for i, s in enumerate(seeds):
      for f in self.model_fields:
        getattr(m, f)[:] = self._base_fields[f]
      self.core.reset(m, d, s)
      per_env.append(self.core.observe(m, d))
      self._save_env(i, with_model=True)
    self._push()
    self._t[:] = 0
    self._hist[:] = False
    self._ready = True
    return self._obs(per_env)

  def step(self, actions) -> tuple[dict[str, Any], np.ndarray, np.ndarray, dict]:
    """See BatchedEnv.step; task logic on the host per env, physics batched on the device."""
    a = self._checked_actions(actions, self._ready)
    jax = self._jax
    m, d = self.host_model, self.host_data
    for i in range(self._n):
      self._load_env(i)
      self.core.set_action(m, d, a[i])
      self._save_env(i)
    put = {f: jax.device_put(self._host[f], self.device) for f in ACTION_FIELDS}
    self._dev = self._dev.replace(**put)
    self.step_physics()
    self._pull()
    res = []
    for i in range(self._n):
      self._load_env(i)
      self.core.post_step(m, d)
      p, s = self.core.observe(m, d)
      res.append((p, s, self.core.reward(m, d), self.core.solved(m, d)))
      self._save_env(i)
    done, info = self._record_step([r[3] for r in res], lambda i, h: self.core.episode_success(h))
    obs = self._obs([(r[0], r[1]) for r in res])
    return obs, np.array([r[2] for r in res], np.float32), done, info

  def physics_state(self) -> dict[str, np.ndarray]:
    """Host copy of the batched physics state (after the last reset/step).

    Returns:
      ``{field: array[N, ...]}``, copies of the host mirror of the synced fields and "time".
    """
    return {k: v.copy() for k, v in self._host.items()}

  def render(self) -> dict[str, np.ndarray]:
    """See BatchedEnv.render; ``{}`` when the env has no cameras."""
    if not self.cameras:
      return {}
    if self._renderer is None:
      self._renderer = rendering.BatchRenderer(
        self.host_model,
        self.image_size,
        self.cameras,
        extra_flip=bool(getattr(self.core, "extra_flip", False)),
      )
      self._render_datas = [mujoco.MjData(self.host_model) for _ in range(self._n)]
    fields = {f: self._fields[f] for f in self.model_fields}
    rendering.pose_for_render(self.host_model, self._render_datas, fields, self._host)
    return self._renderer.render(self._render_datas)

  def _obs(self, per_env: list) -> dict[str, Any]:
    obs = {
      "proprio": np.stack([p for p, _ in per_env]).astype(np.float32),
      "state": np.stack([s for _, s in per_env]).astype(np.float32),
    }
    if self._render and self.cameras:
      obs["pixels"] = self.render()
    return obs

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None
    close = getattr(self.core, "close", None)
    if close is not None:
      close()


def core_factory_for_mjx(core_factory: Callable[[], Any]):
  """Builds the host core, asking for the MJX variant when the factory supports it.

  Args:
    core_factory: ``() -> TaskCore``.

  Returns:
    The core (rebuilt with ``for_mjx=True`` when it has that option).
  """
  core = core_factory()
  if hasattr(core, "for_mjx") and not core.for_mjx:
    # MetaWorld cores build their own env model at construction: rebuild with the MJX geometry so
    # the host model and the device model are the same.
    core = type(core)(core.task, for_mjx=True)
  return core
