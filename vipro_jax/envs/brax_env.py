"""brax envs over the pure-JAX task cores: `make_brax_env(suite, task, seeds=...)` (a
`brax.envs.base.Env` started from a host-built bank of native resets) and `wrap_for_training`.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from vipro_jax.envs import brax_compat, registry
from vipro_jax.envs.jax_env import EnvState, JaxEnv, bank_row, bank_size
from vipro_jax.envs.jax_task import make_jax_task

OBS_KINDS = ("state",)
# info keys the base env owns (the auto-reset replaces them for finished envs).
ENV_INFO_KEYS = ("task_state", "model_fields", "rng")
METRIC_KEYS = ("success", "solved", "episode_success")

brax_compat.install()


def check_seeds(seeds: Any, where: str) -> list[int]:
  """Validates the start-bank seeds.

  Args:
    seeds: a sequence of ints.
    where: names the caller in errors.

  Returns:
    A non-empty list of python ints; ValueError saying what was wrong otherwise.
  """
  if seeds is None:
    raise ValueError(f"{where}: seeds are required (the start bank is built from them)")
  if isinstance(seeds, (int, np.integer)):
    raise ValueError(f"{where}: seeds must be a sequence of ints, got the int {seeds}")
  arr = np.asarray(seeds)
  if arr.size == 0:
    raise ValueError(f"{where}: seeds must not be empty")
  if not np.issubdtype(arr.dtype, np.integer):
    raise ValueError(f"{where}: seeds must be ints, got dtype {arr.dtype}")
  return [int(s) for s in arr.reshape(-1)]


class BraxTaskEnv(brax_base.Env):
  """A `brax.envs.base.Env` of one JaxTask with a host-built start bank.

  ``reset(rng)`` draws a start uniformly from the bank built from ``seeds`` on the host (the numpy
  core's seeded resets, so a start is exactly a native ``reset(seed)``); ``step(state, action)``.
  ``state.obs = {"state": f32[S], "proprio": f32[P]}``; ``state.done`` = 1 at the horizon
  (terminal); ``state.metrics`` keeps every key it was given and sets "success" (the suite's rule
  so far), "solved" (this step's flag) and "episode_success" (success at the terminal step, so its
  sum over an episode is the protocol's episode success). ``state.pipeline_state`` is the
  ``mjx.Data``; ``state.info`` holds "task_state", "model_fields" and "rng" (the key the next
  start is drawn with).
  """

  def __init__(self, jax_env: JaxEnv, bank: dict[str, np.ndarray], seeds: Sequence[int] = ()):
    self.jax_env = jax_env
    self.task = jax_env.task
    self.seeds = tuple(int(s) for s in seeds)
    self.num_starts = bank_size(bank)
    self.bank = {k: jnp.asarray(v) for k, v in bank.items()}
    self.horizon = jax_env.horizon
    self.episode_length = jax_env.horizon
    self._where = f"{self.task.suite}/{self.task.task} (brax)"

  # --- brax.envs.base.Env ----------------------------------------------------------------------
  @property
  def observation_size(self):
    """Returns: ``{"state": (S,), "proprio": (P,)}``, the shapes of ``state.obs``."""
    return {"state": (int(self.task.state_dim),), "proprio": (int(self.task.proprio_dim),)}

  @property
  def action_size(self) -> int:
    """Returns: A, the size of one env's action."""
    return int(self.task.action_dim)

  @property
  def backend(self) -> str:
    """Returns: ``"mjx"``."""
    return "mjx"

  @property
  def dt(self) -> float:
    """Returns: the control period in seconds (model timestep x frame_skip)."""
    return float(self.jax_env.mj_model.opt.timestep) * self.jax_env.frame_skip

  def reset_to(self, index, rng: jax.Array) -> brax_base.State:
    """The env at bank row `index`; `rng` is kept for the next auto-reset draw.

    Args:
      index: int32[] row of the start bank (traceable).
      rng: the PRNG key stored in ``state.info["rng"]``.

    Returns:
      The `brax.envs.base.State` with reward, done and metrics zero.
    """
    es = self.jax_env.reset(bank_row(self.bank, index))
    zero = jnp.zeros((), jnp.float32)
    return brax_base.State(
      pipeline_state=es.data,
      obs=es.obs,
      reward=zero,
      done=zero,
      metrics={k: zero for k in METRIC_KEYS},
      info={"task_state": es.task, "model_fields": es.fields, "rng": rng},
    )

  def reset(self, rng: jax.Array) -> brax_base.State:
    """The env at a bank row drawn uniformly with `rng`.

    Args:
      rng: one raw PRNG key uint32[2] (vmap for a batch); another shape or dtype raises
        ValueError.

    Returns:
      The `brax.envs.base.State` (see the class docstring); ``info["rng"]`` is a key split off.
    """
    rng = jnp.asarray(rng)
    if rng.shape != (2,) or rng.dtype != jnp.uint32:
      raise ValueError(
        f"{self._where}: reset takes one raw jax.random.PRNGKey (uint32[2]), got "
        f"{rng.dtype}{list(rng.shape)} (brax's wrappers vmap over a batch of them)"
      )
    rng, pick = jax.random.split(rng)
    index = jax.random.randint(pick, (), 0, self.num_starts)
    return self.reset_to(index, rng)

  def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
    """One env step (no auto-reset; see `BankAutoResetWrapper`).

    Args:
      state: the current `brax.envs.base.State`.
      action: f32[A] for one env; another shape raises ValueError (batch with vmap).

    Returns:
      The next state, metrics as in the class docstring.
    """
    env = self.jax_env
    if jnp.shape(action) != (self.action_size,):
      raise ValueError(
        f"{self._where}: action must have shape ({self.action_size},) per env, got "
        f"{jnp.shape(action)} (batch with jax.vmap or wrap_for_training)"
      )
    es = EnvState(
      data=state.pipeline_state,
      task=state.info["task_state"],
      fields=state.info["model_fields"],
      obs=state.obs,
      reward=state.reward,
      done=state.done > 0,
      solved=jnp.zeros((), bool),
      success=jnp.zeros((), bool),
    )
    es = env.step(es, action)
    done = es.done.astype(jnp.float32)
    success = es.success.astype(jnp.float32)
    metrics = dict(state.metrics)
    metrics.update(success=success, solved=es.solved.astype(jnp.float32))
    metrics["episode_success"] = success * done
    info = dict(state.info, task_state=es.task)
    return state.replace(
      pipeline_state=es.data, obs=es.obs, reward=es.reward, done=done, metrics=metrics, info=info
    )


class BankAutoResetWrapper(brax_base.Wrapper):
  """Auto-reset that restarts every finished env from a NEW start drawn from the bank."""

  def _fresh(self, rng: jax.Array) -> brax_base.State:
    base = self.env.unwrapped
    if rng.ndim == 1:
      return base.reset(rng)
    return jax.vmap(base.reset)(rng)

  def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
    """Steps, then restarts every env that is done from a fresh bank start.

    Args:
      state: the (batched) `brax.envs.base.State`.
      action: f32[..., A].

    Returns:
      The next state: ``done`` and reward and metrics of this step, but physics, obs and the
      `ENV_INFO_KEYS` of a fresh start where done.
    """
    if "steps" in state.info:
      steps = jnp.where(state.done > 0, jnp.zeros_like(state.info["steps"]), state.info["steps"])
      state.info.update(steps=steps)
    state = state.replace(done=jnp.zeros_like(state.done))
    state = self.env.step(state, action)
    fresh = self._fresh(state.info["rng"])
    done = state.done > 0

    def pick(new, old):
      d = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
      return jnp.where(d, new, old)

    pipeline_state = jax.tree.map(pick, fresh.pipeline_state, state.pipeline_state)
    obs = jax.tree.map(pick, fresh.obs, state.obs)
    info = dict(state.info)
    for k in ENV_INFO_KEYS:
      info[k] = jax.tree.map(pick, fresh.info[k], state.info[k])
    return state.replace(pipeline_state=pipeline_state, obs=obs, info=info)


def wrap_for_training(
  env: brax_base.Env,
  episode_length: int | None = None,
  action_repeat: int = 1,
  randomization_fn: Any = None,
) -> brax_base.Wrapper:
  """vmap -> episode bookkeeping -> bank auto-reset (brax's `wrap_env_fn` signature).

  Args:
    env: a `BraxTaskEnv`.
    episode_length: defaults to the env's horizon (which is terminal either way).
    action_repeat: env steps per agent step (brax's EpisodeWrapper).
    randomization_fn: unsupported (per-episode variation comes from the start bank).

  Returns:
    The wrapped env (vmap -> EpisodeWrapper -> `BankAutoResetWrapper`).
  """
  if randomization_fn is not None:
    raise ValueError("wrap_for_training: randomization_fn is not supported; seeds vary starts")
  length = int(episode_length or getattr(env, "episode_length", 0) or 0)
  if length < 1:
    raise ValueError("wrap_for_training: episode_length is required")
  env = brax_training.VmapWrapper(env)
  env = brax_training.EpisodeWrapper(env, length, action_repeat)
  return BankAutoResetWrapper(env)


def make_brax_env(
  suite: str,
  task: str,
  *,
  seeds: Sequence[int],
  obs: str = "state",
  horizon: int | None = None,
  solver_iterations: int | None = None,
  ls_iterations: int | None = None,
  **task_kwargs,
) -> BraxTaskEnv:
  """The brax env of (suite, task) started from the numpy core's resets of `seeds`.

  Args:
    suite, task: a registered suite and one of its tasks.
    seeds: the start bank's seeds (required; each start is exactly a native `reset(seed)`).
    obs: "state" (the pure-JAX env has no pixels; render through envs.make(backend="mjx")).
    horizon: episode length (default: the suite's; terminal).
    solver_iterations, ls_iterations: lower MJX solver caps (cheap CPU smoke runs only).
    **task_kwargs: passed to the suite's JAX task class.

  Returns:
    A `BraxTaskEnv` (unbatched; `wrap_for_training` batches it).
  """
  registry.check_task(suite, task)
  where = f"make_brax_env({suite!r}, {task!r})"
  seeds = check_seeds(seeds, where)
  if obs not in OBS_KINDS:
    raise ValueError(
      f"{where}: obs={obs!r} is not available in the pure-JAX env; valid: {list(OBS_KINDS)} "
      "(pixels: vipro_jax.envs.make(..., backend='mjx'), rendered on the host)"
    )
  jtask = make_jax_task(suite, task, **task_kwargs)
  env = JaxEnv(
    jtask, horizon=horizon, solver_iterations=solver_iterations, ls_iterations=ls_iterations
  )
  return BraxTaskEnv(env, jtask.start_bank(seeds), seeds)
