"""Backend-independent task protocol (`TaskCore`: one env's model and task logic) and the
batched-environment API (`BatchedEnv`: N envs of one task, numpy arrays with a leading N axis).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Sequence

import numpy as np


class TaskCore(abc.ABC):
  """One environment of one (suite, task), independent of the physics backend.

  A core builds the MuJoCo model (a `mujoco.MjSpec`, cameras included) and owns the task logic:
  randomised start, action mapping, observation, reward, per-step "solved" and the episode
  success rule. It never steps physics itself; a backend does, for every environment step::

      core.set_action(model, data, action)        # clip as the suite defines + write ctrl/mocap
      mujoco.mj_step(model, data, nstep=core.frame_skip)   # (native)  /  mjx.step x frame_skip (MJX)
      core.post_step(model, data)
      proprio, state = core.observe(model, data)
      reward = core.reward(model, data); solved = core.solved(model, data)

  `reset(model, data, seed)` is a deterministic function of `seed` and leaves `data`
  forward-computed. A core whose reset writes into the model (MetaWorld's ``body_pos`` /
  ``site_pos``) lists those fields in `per_episode_model_fields`; backends then give every env its
  own model copy (native) or batch those fields over envs (MJX); ``()`` shares one model.
  Per-episode Python state (goals, the last action) is saved and restored with `get_task_state` /
  `set_task_state` by backends that multiplex one core over many MJX envs.
  `episode_success(solved_history)` turns one episode's per-step flags into its success.

  Subclasses implement the abstract methods; `bind`, `post_step` and the task-state pair have
  do-nothing defaults.
  """

  suite: str = ""
  task: str = ""
  horizon: int = 0
  action_dim: int = 0
  proprio_dim: int = 0
  frame_skip: int = 1
  cameras: tuple[str, ...] = ()
  per_episode_model_fields: tuple[str, ...] = ()  # model fields reset() writes (per env), may be ()

  @abc.abstractmethod
  def build_spec(self, for_mjx: bool = False) -> Any:
    """Returns a fresh `mujoco.MjSpec` of the task's model with its cameras added.

    `for_mjx=True` applies the geometry adaptation MJX needs (e.g. cylinders -> convex prisms). A
    suite that uses one model for both backends returns the adapted model in both cases.

    Args:
      for_mjx: build the MJX-adapted model.

    Returns:
      A new, uncompiled `mujoco.MjSpec` (the caller compiles it).
    """

  def bind(self, model: Any, data: Any) -> None:
    """Attaches the core to a compiled (model, data) pair before first use (default: no-op).

    Args:
      model: the compiled `mujoco.MjModel` built from `build_spec`.
      data: its `mujoco.MjData`.
    """
    del model, data

  @abc.abstractmethod
  def reset(self, model: Any, data: Any, seed: int) -> None:
    """Deterministic randomised start from `seed`; leaves `data` forward-computed.

    Args:
      model: the env's `mujoco.MjModel` (written to when `per_episode_model_fields` is not empty).
      data: its `mujoco.MjData`, written in place.
      seed: integer seed; equal seeds give equal starts.
    """

  @abc.abstractmethod
  def set_action(self, model: Any, data: Any, action: np.ndarray) -> None:
    """Clips `action` f[A] as the suite defines and writes it into data.ctrl / data.mocap_*.

    Args:
      model: the env's `mujoco.MjModel`.
      data: its `mujoco.MjData`, written in place.
      action: f[A] policy action, possibly out of range.
    """

  def post_step(self, model: Any, data: Any) -> None:
    """Bookkeeping after the physics of one environment step (default: nothing).

    Args:
      model: the env's `mujoco.MjModel`.
      data: its `mujoco.MjData` after the step's physics.
    """
    del model, data

  @abc.abstractmethod
  def observe(self, model: Any, data: Any) -> tuple[np.ndarray, np.ndarray]:
    """The observation of the current state (no pixels).

    Args:
      model: the env's `mujoco.MjModel`.
      data: its forward-computed `mujoco.MjData`.

    Returns:
      ``(proprio f32[P], state f32[S])``.
    """

  @abc.abstractmethod
  def reward(self, model: Any, data: Any) -> float:
    """Dense reward of the current step.

    Args:
      model: the env's `mujoco.MjModel`.
      data: its `mujoco.MjData` after the step.

    Returns:
      The reward as a python float.
    """

  @abc.abstractmethod
  def solved(self, model: Any, data: Any) -> bool:
    """This step's success flag (MetaWorld: env's success; kitchen: all joints near goal).

    Args:
      model: the env's `mujoco.MjModel`.
      data: its `mujoco.MjData` after the step.

    Returns:
      True when the task is solved in the current state.
    """

  @abc.abstractmethod
  def episode_success(self, solved_history: np.ndarray) -> bool:
    """Episode success from the per-step flags of the episode so far.

    Args:
      solved_history: bool[T], `solved` at each of the T steps taken so far.

    Returns:
      The episode's success under the suite's rule.
    """

  def get_task_state(self) -> Any:
    """Snapshot of the per-episode Python-side task state (default: None, no such state).

    Returns:
      An opaque value for `set_task_state`, or None when the core keeps no such state.
    """
    return None

  def set_task_state(self, task_state: Any) -> None:
    """Restores a snapshot taken by `get_task_state` (default: nothing to restore).

    Args:
      task_state: a value `get_task_state` returned.
    """
    del task_state


def check_actions(actions: Any, num_envs: int, action_dim: int, where: str) -> np.ndarray:
  """Validates a batch of actions.

  Args:
    actions: array-like, expected shape ``(num_envs, action_dim)``, finite.
    num_envs: N.
    action_dim: A.
    where: name used in error messages.

  Returns:
    f64[N, A]; raises ValueError naming the expected shape, or on NaN/inf.
  """
  a = np.asarray(actions, dtype=np.float64)
  if a.shape != (num_envs, action_dim):
    raise ValueError(
      f"{where}: actions must have shape (num_envs={num_envs}, action_dim={action_dim}), "
      f"got {a.shape}"
    )
  if not np.all(np.isfinite(a)):
    raise ValueError(f"{where}: actions contain NaN or inf")
  return a


def check_seeds(seeds: Sequence[int] | None, num_envs: int, where: str) -> list[int]:
  """Validates the per-env reset seeds.

  Args:
    seeds: one integer per env.
    num_envs: N.
    where: name used in error messages.

  Returns:
    The seeds as a list of N python ints; raises ValueError when None or of the wrong length.
  """
  if seeds is None:
    raise ValueError(f"{where}: reset needs one seed per env ({num_envs})")
  s = [int(x) for x in np.asarray(seeds).reshape(-1)]
  if len(s) != num_envs:
    raise ValueError(f"{where}: got {len(s)} seeds for {num_envs} envs")
  return s


@dataclasses.dataclass(frozen=True)
class EnvSpec:
  """Static description of a batched env (what a policy needs to know)."""

  suite: str
  task: str
  num_envs: int
  horizon: int
  action_dim: int
  proprio_dim: int
  state_dim: int
  cameras: tuple[str, ...]
  image_size: int
  render: bool
  backend: str

  @classmethod
  def of_core(cls, core: TaskCore, num_envs: int, state_dim: int, **kw) -> EnvSpec:
    """The spec of `num_envs` copies of `core`.

    Args:
      core: the task core (gives suite, task, horizon, action and proprio sizes).
      num_envs: N.
      state_dim: S, the size of ``obs["state"]``.
      **kw: ``cameras``, ``image_size`` and ``render`` (required; a missing one raises KeyError)
        and ``backend``.

    Returns:
      The `EnvSpec`.
    """
    return cls(
      suite=core.suite,
      task=core.task,
      num_envs=int(num_envs),
      horizon=int(core.horizon),
      action_dim=int(core.action_dim),
      proprio_dim=int(core.proprio_dim),
      state_dim=int(state_dim),
      cameras=tuple(kw.pop("cameras")),
      image_size=int(kw.pop("image_size")),
      render=bool(kw.pop("render")),
      **kw,
    )


def step_info(success: np.ndarray, solved: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
  """The `info` dict of `BatchedEnv.step` from per-env arrays.

  Args:
    success: bool[N], the episode rule applied to the episode so far (MetaWorld: this step's
      flag; kitchen: solved on more than 5 steps so far).
    solved: bool[N], this step's flag.
    t: int[N], steps taken.

  Returns:
    ``{"success": bool[N], "solved": bool[N], "episode_success": bool[N] (same as "success"),
    "t": int32[N]}``.
  """
  success = np.asarray(success, bool)
  return {
    "success": success,
    "solved": np.asarray(solved, bool),
    "episode_success": success.copy(),
    "t": np.asarray(t, np.int32).copy(),
  }


class BatchedEnv(abc.ABC):
  """N environments of one task stepped together (what `vipro_jax.envs.make` returns).

  ``reset(seeds) -> obs``; ``step(actions f32[N, A]) -> (obs, reward f32[N], done bool[N], info)``
  with ``obs = {"pixels": {camera: uint8[N, H, W, 3]}, "proprio": f32[N, P], "state": f32[N, S]}``
  (no "pixels" key when ``render=False``) and ``info`` as built by `step_info`. Episode success is
  ``info["success"]`` at the last step. ``done`` is True at the horizon; stepping past it without
  `reset` is an error. Actions of the wrong shape raise ValueError; out-of-range values are clipped
  by the core as the suite defines.
  """

  spec: EnvSpec

  @property
  def suite(self) -> str:
    """Returns: the suite name, e.g. ``"metaworld"`` or ``"kitchen"``."""
    return self.spec.suite

  @property
  def task(self) -> str:
    """Returns: the task name within the suite."""
    return self.spec.task

  @property
  def num_envs(self) -> int:
    """Returns: N, the number of environments stepped together."""
    return self.spec.num_envs

  @property
  def horizon(self) -> int:
    """Returns: the episode length in environment steps."""
    return self.spec.horizon

  @property
  def action_dim(self) -> int:
    """Returns: A, the action size."""
    return self.spec.action_dim

  @property
  def proprio_dim(self) -> int:
    """Returns: P, the size of ``obs["proprio"]``."""
    return self.spec.proprio_dim

  @property
  def state_dim(self) -> int:
    """Returns: S, the size of ``obs["state"]``."""
    return self.spec.state_dim

  @property
  def cameras(self) -> tuple[str, ...]:
    """Returns: the camera names, the keys of ``obs["pixels"]``."""
    return self.spec.cameras

  @property
  def image_size(self) -> int:
    """Returns: the rendered images' side in pixels (square images)."""
    return self.spec.image_size

  @abc.abstractmethod
  def reset(self, seeds: Sequence[int]) -> dict[str, Any]:
    """Resets every env from its seed.

    Args:
      seeds: one integer seed per env (N); the backends also accept None (seed + episode * N +
        [0, N)). A wrong count raises ValueError.

    Returns:
      The first observation, as in the class docstring.
    """

  @abc.abstractmethod
  def step(self, actions: np.ndarray) -> tuple[dict[str, Any], np.ndarray, np.ndarray, dict]:
    """Steps every env once.

    Args:
      actions: f32[N, A]; a wrong shape or NaN/inf raises ValueError, stepping before `reset` or
        past the horizon raises RuntimeError.

    Returns:
      ``(obs, reward f32[N], done bool[N], info)`` as in the class docstring.
    """

  def render(self) -> dict[str, np.ndarray]:
    """Pixels of the current state (even when render=False).

    Returns:
      ``{camera: uint8[N, H, W, 3]}``.
    """
    raise NotImplementedError

  # --- checks shared by the backends (they keep `_seed`, `_episode`, `_t` and `_where`) ----------
  def _episode_seeds(self, seeds: Sequence[int] | None) -> list[int]:
    """This reset's per-env seeds (default: seed + episode * N + [0, N)); counts the episode."""
    if seeds is None:
      seeds = self._seed + self._episode * self.num_envs + np.arange(self.num_envs)
    seeds = check_seeds(seeds, self.num_envs, self._where)
    self._episode += 1
    return seeds

  def _checked_actions(self, actions: Any, ready: bool) -> np.ndarray:
    """`actions` as f64[N, A]; raises unless reset was called and no episode is past its end."""
    if not ready:
      raise RuntimeError(f"{self._where}: call reset(seeds) before step")
    a = check_actions(actions, self.num_envs, self.action_dim, self._where)
    if np.any(self._t >= self.horizon):
      raise RuntimeError(f"{self._where}: episode reached the horizon ({self.horizon}); reset")
    return a

  def _record_step(self, solved: np.ndarray, episode_success) -> tuple[np.ndarray, dict]:
    """Appends this step's flags to `_hist`; returns (done bool[N], info).

    `episode_success(i, history)` applies env i's episode rule to its flags so far.
    """
    solved = np.asarray(solved, bool)
    self._hist[np.arange(self.num_envs), self._t] = solved
    self._t += 1
    ep = [episode_success(i, self._hist[i, : self._t[i]]) for i in range(self.num_envs)]
    return self._t >= self.horizon, step_info(np.array(ep, bool), solved, self._t)

  def close(self) -> None:  # noqa: B027 (an optional hook; the default frees nothing)
    """Frees renderers and worker threads."""

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
