"""MJX backend of `vipro_jax.envs.base.BatchedEnv` over a pure-JAX task core on its MJX scene:
`jit(vmap(MjxEnv.step))` for N envs, with the native backend's obs / reward / done / info keys.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import mujoco
import numpy as np

from vipro_jax.envs import rendering
from vipro_jax.envs.base import BatchedEnv, EnvSpec, step_info

# Physics fields `physics_state()` copies back to the host.
STATE_FIELDS = ("qpos", "qvel", "act", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart", "time")


@functools.lru_cache(maxsize=None)
def compiled_env(suite: str, task: str, overrides: tuple = ()) -> tuple[Any, Any, Any]:
  """The env of a task and its jitted batch functions, shared within the process.

  Args:
    suite, task: the task.
    overrides: sorted ``(field, value)`` pairs of its `mjx_env.default_config` to change.

  Returns:
    ``(MjxEnv, jit(vmap(start)), jit(vmap(step)))``, compiled with the env's compile mode.
  """
  import jax  # pylint: disable=import-outside-toplevel

  from vipro_jax.envs.mjx import compile as mjx_compile  # pylint: disable=import-outside-toplevel
  from vipro_jax.envs.mjx import env as mjx_env

  env = mjx_env.make_brax_env(suite, task, seeds=[0], **dict(overrides))
  mode = env.compile_mode
  return (
    env,
    mjx_compile.jit(jax.vmap(env.start), mode=mode),
    mjx_compile.jit(jax.vmap(env.step), mode=mode),
  )


class MjxBatchedEnv(BatchedEnv):
  """N envs of one task stepped by one jitted, vmapped pure-JAX step.

  ``reset(seeds)`` builds the start rows on the host (``start_bank(seeds)``, the numpy core's
  seeded resets) and maps them onto the device with ``jit(vmap(MjxEnv.start))``; ``step`` checks
  the actions on the host, runs one ``jit(vmap(MjxEnv.step))`` call (physics and task logic on
  the device) and copies obs / reward / flags back; ``done`` is True from the env's
  ``episode_length`` on. Pixels are rendered on the host (native renderer, kinematics of the
  device state) only when ``render=True`` or ``render()`` is called. The jitted functions are
  cached per (suite, task, settings) and process (`compiled_env`); ``**env_settings`` change
  fields of `mjx_env.default_config` (``episode_length``, ``iterations``, ``impl``, ...).
  """

  def __init__(
    self,
    suite: str,
    task: str,
    num_envs: int,
    cameras: Sequence[str],
    image_size: int = 256,
    render: bool = True,
    seed: int = 0,
    device=None,
    **env_settings,
  ):
    import jax  # pylint: disable=import-outside-toplevel

    self._jax = jax
    env, self._reset_fn, self._step_fn = compiled_env(
      suite, task, tuple(sorted(env_settings.items()))
    )
    self.mjx_env = env
    self.task_core = env.task
    self.model_fields = env.model_fields
    self.device = device or jax.devices()[0]
    n = int(num_envs)
    self._n = n
    self._render = bool(render)
    self._seed = int(seed)
    self._episode = 0
    self._state = None
    self._t = np.zeros(n, np.int32)
    self._renderer = None
    self._render_datas = None
    self.host_model = env.mj_model
    rendering.fast_render_settings(self.host_model, image_size)
    self.spec = EnvSpec(
      suite=suite,
      task=task,
      num_envs=n,
      horizon=env.horizon,
      action_dim=int(env.task.action_dim),
      proprio_dim=int(env.task.proprio_dim),
      state_dim=int(env.task.state_dim),
      cameras=tuple(cameras),
      image_size=int(image_size),
      render=self._render,
      backend="mjx",
    )
    self._where = f"{suite}/{task} (mjx)"

  # --- device state (also read by tests) ---------------------------------------------------------
  @property
  def _dev(self):
    """The batched mjx.Data of the current step."""
    return None if self._state is None else self._state.pipeline_state

  @property
  def _dev_fields(self) -> tuple:
    """The batched per-episode model fields, in `model_fields` order."""
    return tuple(self._state.info["model_fields"][f] for f in self.model_fields)

  def physics_state(self) -> dict[str, np.ndarray]:
    """Host copy of the batched physics state (after the last reset/step).

    Returns:
      ``{field: array[N, ...]}`` for the `STATE_FIELDS`; RuntimeError before the first reset.
    """
    if self._state is None:
      raise RuntimeError(f"{self._where}: call reset(seeds) first")
    d = self._state.pipeline_state
    return {
      k: np.asarray(v)
      for k, v in self._jax.device_get({f: getattr(d, f) for f in STATE_FIELDS}).items()
    }

  # --- API -------------------------------------------------------------------------------------
  def reset(self, seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """See BatchedEnv.reset; the starts are the numpy core's resets (`JaxTask.start_bank`)."""
    seeds = self._episode_seeds(seeds)
    bank = self.task_core.start_bank(seeds)
    keys = self._jax.random.split(self._jax.random.PRNGKey(self._seed), len(seeds))
    self._state = self._reset_fn(self._jax.device_put(bank, self.device), keys)
    self._t[:] = 0
    self.last_seeds = list(seeds)
    return self._obs()

  def step(self, actions) -> tuple[dict[str, Any], np.ndarray, np.ndarray, dict]:
    """See BatchedEnv.step; one jitted step of every env on the device."""
    a = self._checked_actions(actions, self._state is not None)
    self._state = self._step_fn(
      self._state, self._jax.device_put(a.astype(np.float32), self.device)
    )
    s = self._state
    host = self._jax.device_get(
      {
        "reward": s.reward,
        "solved": s.metrics["solved"],
        "success": s.metrics["success"],
        "t": s.info["task_state"].t,
      }
    )
    self._t = np.asarray(host["t"], np.int32).copy()
    info = step_info(host["success"] > 0, host["solved"] > 0, self._t)
    reward = np.asarray(host["reward"], np.float32)
    return self._obs(), reward, self._t >= self.mjx_env.horizon, info

  def _obs(self) -> dict[str, Any]:
    got = self._jax.device_get({k: self._state.obs[k] for k in ("proprio", "state")})
    obs = {k: np.asarray(v, np.float32) for k, v in got.items()}
    if self._render and self.cameras:
      obs["pixels"] = self.render()
    return obs

  def render(self) -> dict[str, np.ndarray]:
    """See BatchedEnv.render; ``{}`` without cameras, RuntimeError before the first reset."""
    if not self.cameras:
      return {}
    if self._state is None:
      raise RuntimeError(f"{self._where}: call reset(seeds) before render")
    if self._renderer is None:
      self._renderer = rendering.BatchRenderer(
        self.host_model,
        self.image_size,
        self.cameras,
        extra_flip=bool(getattr(self.task_core, "extra_flip", False)),
      )
      self._render_datas = [mujoco.MjData(self.host_model) for _ in range(self._n)]
    d = self._state.pipeline_state
    host = self._jax.device_get(
      {
        "qpos": d.qpos,
        "mocap_pos": d.mocap_pos,
        "mocap_quat": d.mocap_quat,
        "fields": self._state.info["model_fields"],
      }
    )
    fields = {f: host["fields"][f] for f in self.model_fields}
    rendering.pose_for_render(self.host_model, self._render_datas, fields, host)
    return self._renderer.render(self._render_datas)

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None
