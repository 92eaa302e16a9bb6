"""brax envs of the pure-JAX task cores on their MJX scenes, in brax's own state type: `MjxEnv`
(`reset(rng) -> State`, `step(State, action) -> State`; no terminal states, time-outs are
``info["truncation"]`` from `wrap_for_training`), `default_config`, `make_brax_env`.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from vipro_jax.envs import suites
from vipro_jax.envs.jax_task import BANK_DATA_FIELDS, JaxTask, make_jax_task
from vipro_jax.envs.mjx import brax_compat
from vipro_jax.envs.mjx import compile as mjx_compile

OBS_KINDS = ("state",)
IMPLS = ("jax", "warp")
# Physics fields a bank may carry besides BANK_DATA_FIELDS (the solver's warm start, the clock).
OPTIONAL_DATA_FIELDS = ("qacc_warmstart", "time")
# info keys the env owns (the auto-reset replaces them for finished envs).
ENV_INFO_KEYS = ("task_state", "model_fields", "rng")
METRIC_KEYS = ("success", "solved", "episode_success")

brax_compat.install()


def default_config(suite: str, task: str) -> ml_collections.ConfigDict:
  """The MJX env settings of one task (mujoco_playground's ``default_config()``).

  Args:
    suite: a suite with a JAX core.
    task: one of its tasks.

  Returns:
    ``ctrl_dt``, ``sim_dt`` (seconds), ``episode_length`` (env steps; a truncation, not a
    terminal), ``action_repeat``, ``impl`` ("jax" | "warp", passed to ``mjx.put_model``),
    ``compile_mode`` (`mjx_compile.MODES`), ``iterations`` / ``ls_iterations`` (0 = the scene's).
  """
  return make_jax_task(suite, task).default_config()


def check_impl(impl: str, where: str) -> str:
  """Validates ``impl`` and that its packages are importable.

  Args:
    impl: "jax" or "warp".
    where: names the caller in errors.

  Returns:
    The impl; ValueError for an unknown one, ImportError saying what to install for "warp"
    without MuJoCo Warp.
  """
  if impl not in IMPLS:
    raise ValueError(f"{where}: impl={impl!r}; valid: {list(IMPLS)}")
  if impl == "warp":
    missing = [m for m in ("warp", "mujoco_warp") if importlib.util.find_spec(m) is None]
    if missing:
      raise ImportError(
        f"{where}: impl='warp' needs MuJoCo Warp ({', '.join(missing)} not installed: pip "
        "install mujoco-warp warp-lang, with a mujoco-mjx of the same release); impl='jax' "
        "runs everywhere"
      )
  return impl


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


def bank_size(bank: dict[str, Any]) -> int:
  """Rows of a stacked start bank.

  Args:
    bank: ``{name: array[R, ...]}``.

  Returns:
    R; ValueError when the arrays disagree.
  """
  sizes = {int(np.shape(v)[0]) for v in bank.values()}
  if len(sizes) != 1:
    raise ValueError(f"start bank rows disagree: sizes {sorted(sizes)}")
  return sizes.pop()


def bank_row(bank: dict[str, Any], i) -> dict[str, Any]:
  """Row `i` (int or traced int) of a stacked start bank.

  Args:
    bank: ``{name: array[R, ...]}``.
    i: the row.

  Returns:
    ``{name: array[...]}``.
  """
  return jax.tree.map(lambda x: x[i], bank)


class MjxEnv(brax_base.Env):
  """A `brax.envs.base.Env` of one `JaxTask` on its MJX scene, started from a host-built bank.

  ``reset(rng)`` draws a start uniformly from the bank (the numpy core's seeded resets, so a
  start is exactly a native ``reset(seed)``); ``start(row, rng)`` starts from a given bank row;
  ``step(state, action)`` follows the `JaxTask` order. The state is brax's `State`:
  ``pipeline_state`` the ``mjx.Data``; ``obs = {"state": f32[S], "proprio": f32[P]}``; ``done``
  always 0 (these tasks have no terminal state: `wrap_for_training`'s episode wrapper sets done
  with ``info["truncation"] = 1`` at ``episode_length``, so brax's PPO bootstraps the value of a
  time-out); ``metrics`` keeps every key it was given and sets "success" (the suite's rule so
  far), "solved" (this step's flag) and "episode_success" (success at step ``episode_length``, so
  its sum over an episode is the protocol's episode success); ``info`` holds "task_state" (t
  counts the episode's steps), "model_fields" (per-episode ``mjx.Model`` fields) and "rng".
  """

  def __init__(
    self,
    task: JaxTask,
    bank: dict[str, np.ndarray],
    seeds: Sequence[int] = (),
    config: ml_collections.ConfigDict | None = None,
  ):
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from mujoco import mjx  # pylint: disable=import-outside-toplevel

    self.task = task
    self._where = f"{task.suite}/{task.task} (mjx)"
    self.config = task.default_config() if config is None else config
    c = self.config
    self.horizon = int(c.episode_length)
    if self.horizon < 1:
      raise ValueError(f"{self._where}: episode_length must be >= 1, got {self.horizon}")
    self.impl = check_impl(str(c.impl), self._where)
    self.compile_mode = mjx_compile.check_mode(str(c.compile_mode))
    mj = task.mj_model()
    if int(c.iterations):
      mj.opt.iterations = int(c.iterations)
    if int(c.ls_iterations):
      mj.opt.ls_iterations = int(c.ls_iterations)
    self.mj_model = mj
    try:
      self.mjx_model = mjx.put_model(mj, impl=self.impl)
    except NotImplementedError as e:
      raise NotImplementedError(
        f"MJX cannot load {self._where} ({e}); its mj_model() must be the task's MJX scene"
      ) from e
    self._data0 = mjx.make_data(mj, impl=self.impl)
    self.frame_skip = int(task.frame_skip)
    self.model_fields = tuple(task.model_fields)
    self.seeds = tuple(int(s) for s in seeds)
    self.num_starts = bank_size(bank)
    self.bank = {k: jnp.asarray(v) for k, v in bank.items()}
    missing = [k for k in BANK_DATA_FIELDS + self.model_fields if k not in self.bank]
    if missing:
      raise ValueError(f"{self._where}: start bank lacks {missing}")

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
    return float(self.mj_model.opt.timestep) * self.frame_skip

  @property
  def episode_length(self) -> int:
    """Returns: env steps per episode (the truncation `wrap_for_training` applies)."""
    return self.horizon

  def fingerprint(self) -> str:
    """A hash of everything this env's programs close over (a `mjx_compile.StoredProgram` key).

    Returns:
      The hex digest of the compiled model, the settings, the start bank and the task's name.
    """
    import mujoco  # pylint: disable=import-outside-toplevel

    h = hashlib.sha256()
    buf = np.zeros(mujoco.mj_sizeModel(self.mj_model), np.uint8)
    mujoco.mj_saveModel(self.mj_model, None, buf)
    h.update(buf.tobytes())
    h.update(self.config.to_json(sort_keys=True).encode())
    h.update(f"{self.task.suite}/{self.task.task}/{self.frame_skip}/{self.model_fields}".encode())
    for k in sorted(self.bank):
      h.update(k.encode())
      h.update(np.asarray(self.bank[k]).tobytes())
    return h.hexdigest()

  # --- pieces ----------------------------------------------------------------------------------
  def model(self, fields: dict) -> Any:
    """The mjx.Model with one episode's model fields.

    Args:
      fields: ``{model field: array}`` (``info["model_fields"]``); empty gives the base model.

    Returns:
      The `mjx.Model`.
    """
    return self.mjx_model.replace(**fields) if fields else self.mjx_model

  def physics(self, m, d):
    """frame_skip calls of mjx.step (dtypes of the carry kept: mjx.step may widen ints).

    Args:
      m: the episode's `mjx.Model`.
      d: the `mjx.Data` after the action was written.

    Returns:
      The `mjx.Data` after the physics of one env step.
    """
    from mujoco import mjx  # pylint: disable=import-outside-toplevel

    def body(_, x):
      return jax.tree.map(lambda new, old: new.astype(old.dtype), mjx.step(m, x), x)

    return jax.lax.fori_loop(0, self.frame_skip, body, d)

  def check_action(self, action) -> jax.Array:
    """One env's action, shape-checked.

    Args:
      action: array-like of shape (action_dim,).

    Returns:
      f32[A]; raises ValueError on another shape (batch with jax.vmap or wrap_for_training).
    """
    action = jnp.asarray(action)
    if action.shape != (self.action_size,):
      raise ValueError(
        f"{self._where}: action must have shape ({self.action_size},) per env, got "
        f"{action.shape} (batch with jax.vmap or wrap_for_training)"
      )
    return action.astype(jnp.float32)

  def _metrics(self, metrics: dict, ts, solved, success) -> dict:
    out = dict(metrics)
    success = jnp.asarray(success, jnp.float32)
    out.update(success=success, solved=jnp.asarray(solved, jnp.float32))
    out["episode_success"] = success * (ts.t >= self.horizon).astype(jnp.float32)
    return out

  # --- API -------------------------------------------------------------------------------------
  def start(self, row: dict[str, Any], rng: jax.Array) -> brax_base.State:
    """The env at one start-bank row (no physics is run: the row is the numpy core's reset).

    Args:
      row: ``{field: array}``, one row of a `start_bank` (`bank_row`).
      rng: the PRNG key stored in ``info["rng"]`` (the next auto-reset draws with it).

    Returns:
      The `State` with t = 0, reward 0, done 0 and zero metrics.
    """
    d0 = self._data0
    put = {}
    for k in BANK_DATA_FIELDS + OPTIONAL_DATA_FIELDS:
      if k in row:
        ref = getattr(d0, k)
        put[k] = jnp.asarray(row[k], ref.dtype).reshape(ref.shape)
    d = d0.replace(**put)
    fields = {k: jnp.asarray(row[k], getattr(self.mjx_model, k).dtype) for k in self.model_fields}
    m = self.model(fields)
    ts = self.task.init_state(m, d, row)
    ts = ts.replace(t=jnp.zeros((), jnp.int32), solved_count=jnp.zeros((), jnp.int32))
    zero = jnp.zeros((), jnp.float32)
    return brax_base.State(
      pipeline_state=d,
      obs=self.task.observe(m, d, ts),
      reward=zero,
      done=zero,
      metrics={k: zero for k in METRIC_KEYS},
      info={"task_state": ts, "model_fields": fields, "rng": rng},
    )

  def reset_to(self, index, rng: jax.Array) -> brax_base.State:
    """The env at bank row `index`.

    Args:
      index: int32[] row of the start bank (traceable).
      rng: the PRNG key stored in ``info["rng"]``.

    Returns:
      `start` of that row.
    """
    return self.start(bank_row(self.bank, index), rng)

  def reset(self, rng: jax.Array) -> brax_base.State:
    """The env at a bank row drawn uniformly with `rng`.

    Args:
      rng: one raw PRNG key uint32[2] (vmap for a batch); another shape or dtype raises
        ValueError.

    Returns:
      The `State` (see the class docstring); ``info["rng"]`` is a key split off.
    """
    rng = jnp.asarray(rng)
    if rng.shape != (2,) or rng.dtype != jnp.uint32:
      raise ValueError(
        f"{self._where}: reset takes one raw jax.random.PRNGKey (uint32[2]), got "
        f"{rng.dtype}{list(rng.shape)} (brax's wrappers vmap over a batch of them)"
      )
    rng, pick = jax.random.split(rng)
    return self.reset_to(jax.random.randint(pick, (), 0, self.num_starts), rng)

  def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
    """One env step (no auto-reset, no terminal: see the class docstring); pure.

    Args:
      state: the current `State` of one env.
      action: f32[A]; another shape raises ValueError.

    Returns:
      The next `State`.
    """
    action = self.check_action(action)
    task = self.task
    fields = state.info["model_fields"]
    m = self.model(fields)
    ts = state.info["task_state"]
    t0, count0 = ts.t, ts.solved_count
    d, ts = task.apply_action(m, state.pipeline_state, ts, action)
    d = self.physics(m, d)
    d, ts = task.after_physics(m, d, ts)
    ts = ts.replace(t=t0 + 1)
    obs = task.observe(m, d, ts)
    reward = jnp.asarray(task.reward(m, d, ts), jnp.float32)
    solved = jnp.asarray(task.solved(m, d, ts), bool)
    ts = ts.replace(solved_count=count0 + solved.astype(jnp.int32))
    success = jnp.asarray(task.success(ts), bool)
    return state.replace(
      pipeline_state=d,
      obs=obs,
      reward=reward,
      done=jnp.zeros_like(state.done),
      metrics=self._metrics(state.metrics, ts, solved, success),
      info=dict(state.info, task_state=ts),
    )


def scan_rollout(env: MjxEnv, mode: str | None = None, stored: bool = True):
  """(states [N], actions f32[T, N, A]) -> (states [N], rewards f32[T, N]): T steps of N envs
  (physics, frame skip and task logic; no auto-reset) in one `lax.scan`, jitted.

  Args:
    env: the `MjxEnv`.
    mode: a `mjx_compile` mode (default: the env's ``compile_mode``).
    stored: a `mjx_compile.StoredProgram` (its trace kept beside the persistent compilation
      cache, when that is on, so a second process neither traces nor compiles); else a plain
      `mjx_compile.jit`.

  Returns:
    The program: call it, or ``lower(states, actions).compile()`` it as a jitted function (a
    StoredProgram's compiled function has ``stats``: read or traced, seconds of each part).
  """

  def run(states, actions):
    def body(s, a):
      s = jax.vmap(env.step)(s, a)
      return s, s.reward

    return jax.lax.scan(body, states, actions)

  mode = mode or env.compile_mode
  if not stored:
    return mjx_compile.jit(run, mode=mode)
  return mjx_compile.StoredProgram(run, "scan_rollout", env.fingerprint(), mode=mode)


class BankAutoResetWrapper(brax_base.Wrapper):
  """Auto-reset that restarts every finished env from a NEW start drawn from the bank (brax's own
  `AutoResetWrapper` restarts every slot from one cached first state)."""

  def _fresh(self, rng: jax.Array) -> brax_base.State:
    base = self.env.unwrapped
    if rng.ndim == 1:
      return base.reset(rng)
    return jax.vmap(base.reset)(rng)

  def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
    """Steps, then restarts every env that is done from a fresh bank start.

    Args:
      state: the (batched) `State`.
      action: f32[..., A].

    Returns:
      The next state: ``done``, ``info["truncation"]``, reward and metrics of this step, but
      physics, obs and the `ENV_INFO_KEYS` of a fresh start where done.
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
  """vmap -> brax's episode wrapper (done + ``truncation`` at the horizon) -> bank auto-reset
  (brax's ``wrap_env_fn`` signature, as mujoco_playground's ``wrap_for_brax_training``).

  Args:
    env: an `MjxEnv`.
    episode_length: env steps per episode; must equal ``env.episode_length`` (its
      "episode_success" metric is taken there), None takes it.
    action_repeat: must be 1 (the task's frame skip is its control period).
    randomization_fn: unsupported (per-episode variation comes from the start bank).

  Returns:
    The wrapped env.
  """
  where = "wrap_for_training"
  if randomization_fn is not None:
    raise ValueError(f"{where}: randomization_fn is not supported; seeds vary starts")
  if int(action_repeat) != 1:
    raise ValueError(f"{where}: action_repeat must be 1 (got {action_repeat})")
  length = int(episode_length or env.episode_length)
  if length != env.episode_length:
    raise ValueError(
      f"{where}: episode_length={length} differs from the env's {env.episode_length}; set the "
      "env's config.episode_length instead"
    )
  env = brax_training.VmapWrapper(env)
  env = brax_training.EpisodeWrapper(env, length, 1)
  return BankAutoResetWrapper(env)


def make_brax_env(
  suite: str,
  task: str,
  *,
  seeds: Sequence[int],
  obs: str = "state",
  config: ml_collections.ConfigDict | None = None,
  **overrides: Any,
) -> MjxEnv:
  """The brax env of (suite, task) started from the numpy core's resets of `seeds`.

  Args:
    suite, task: a registered suite and one of its tasks.
    seeds: the start bank's seeds (required; each start is exactly a native `reset(seed)`).
    obs: "state" (pixels on device are not built yet; `vipro_jax.envs.make(..., backend="mjx")`
      renders on the host).
    config: the env config (default: `default_config(suite, task)`).
    **overrides: config fields to change (``episode_length=100``, ``impl="warp"``, ...).

  Returns:
    An `MjxEnv` (unbatched; `wrap_for_training` batches it).
  """
  suites.check_task(suite, task)
  where = f"make_brax_env({suite!r}, {task!r})"
  seeds = check_seeds(seeds, where)
  if obs not in OBS_KINDS:
    raise ValueError(
      f"{where}: obs={obs!r} is not available on MJX yet; valid: {list(OBS_KINDS)} "
      "(pixels: vipro_jax.envs.make(..., backend='mjx'), rendered on the host)"
    )
  jtask = make_jax_task(suite, task)
  config = jtask.default_config() if config is None else ml_collections.ConfigDict(config)
  unknown = sorted(set(overrides) - set(config.keys()))
  if unknown:
    raise ValueError(f"{where}: unknown env settings {unknown}; valid: {sorted(config.keys())}")
  config.update(overrides)
  return MjxEnv(jtask, jtask.start_bank(seeds), seeds, config)
