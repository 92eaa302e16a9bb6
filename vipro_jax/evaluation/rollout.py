"""Batched, pipelined policy rollouts over `vipro_jax.envs` BatchedEnvs: `run_episodes` runs one
episode per seed with K policies sharing each env batch; success = ``info["success"]`` at the
last step.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import numpy as np

_ROLLOUT_TAG = 0x5EED_E7A1


def rollout_seeds(seed: int, eval_index: int, num_episodes: int) -> np.ndarray:
  """Start seeds of evaluation ``eval_index`` of a cell with training seed ``seed``.

  Drawn from ``SeedSequence([seed, eval_index, TAG])``: a cell's evaluations are reproducible and
  different evaluation points see different start states.

  Args:
    seed: the cell's training seed.
    eval_index: index of the evaluation point.
    num_episodes: seeds to draw.

  Returns:
    uint32[num_episodes].
  """
  ss = np.random.SeedSequence([int(seed), int(eval_index), _ROLLOUT_TAG])
  return ss.generate_state(int(num_episodes), np.uint32)


@dataclasses.dataclass
class RolloutResult:
  """Per episode: success (``info["success"]`` at its last step), return and length."""

  success: np.ndarray  # bool[E]
  returns: np.ndarray  # f32[E] (sum of rewards)
  lengths: np.ndarray  # int32[E]
  trajectories: dict | None = None  # name -> [E, T, ...] when recorded
  timing: dict | None = None


Actor = Callable[[dict, np.ndarray, jax.Array], dict]


def _step_key(key, round_index: int, t: int, group: int) -> jax.Array:
  return jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, round_index), t), group)


def _pack(num_jobs: int, slots: int) -> list[np.ndarray]:
  """Splits job indices into rounds of ``slots``; the last round is padded with -1."""
  rounds = []
  for start in range(0, num_jobs, slots):
    r = np.full((slots,), -1, np.int64)
    idx = np.arange(start, min(start + slots, num_jobs))
    r[: len(idx)] = idx
    rounds.append(r)
  return rounds


def run_episodes(
  envs: Sequence[Any],
  actor: Actor,
  seeds: Sequence[int],
  *,
  job_cell: Sequence[int] | None = None,
  key: jax.Array | None = None,
  record: bool = False,
  skip_record: Sequence[str] = (),
  horizon: int | None = None,
  progress: bool = False,
  desc: str = "rollout",
) -> RolloutResult:
  """One episode per entry of ``seeds`` (job j belongs to cell ``job_cell[j]``, default 0).

  Episodes are packed into the N slots of each env; all slots step together, so the pixels of all
  N envs are rendered, encoded and acted on as one batch per step. With two envs, one group's
  physics + rendering runs on the host while the other's encode + policy runs in XLA's threads
  (double buffering). Padding slots of the last round replay the round's first seed and are
  discarded.

  Args:
    envs: one or two BatchedEnvs of the same task.
    actor: ``actor(obs, slot_cell int[N], key) -> dict`` of JAX arrays with at least ``"action"``
      f[N, A]; it must not block (JAX dispatch is asynchronous).
    seeds: start seeds, one episode each (e.g. `rollout_seeds`).
    job_cell: the cell (policy) of each episode.
    key: PRNG key for stochastic actors (folded with round and step).
    record: store every step's actor outputs (except ``skip_record``), proprio/state, reward and
      success as arrays [episodes, T, ...] (for PPO).
    skip_record: actor outputs not recorded.
    horizon: steps per episode (default the env's).
    progress: show a progress bar.
    desc: its label.

  Returns:
    A `RolloutResult`.
  """
  import time

  from tqdm.auto import tqdm

  seeds = np.asarray(seeds, np.int64)
  num_jobs = len(seeds)
  if num_jobs == 0:
    raise ValueError("run_episodes: no episodes requested")
  job_cell = np.zeros(num_jobs, np.int64) if job_cell is None else np.asarray(job_cell, np.int64)
  if job_cell.shape != (num_jobs,):
    raise ValueError(f"run_episodes: job_cell has shape {job_cell.shape}, want ({num_jobs},)")
  envs = list(envs)
  if not 1 <= len(envs) <= 2:
    raise ValueError(f"run_episodes: want 1 or 2 env groups, got {len(envs)}")
  horizon = int(horizon or envs[0].horizon)
  key = jax.random.key(0) if key is None else key
  slots = [e.num_envs for e in envs]
  total_slots = sum(slots)
  rounds = _pack(num_jobs, total_slots)
  success = np.zeros(num_jobs, bool)
  returns = np.zeros(num_jobs, np.float32)
  lengths = np.zeros(num_jobs, np.int32)
  traj: dict[str, np.ndarray] = {}
  t_env = t_wait = 0.0

  def rec(name, jobs, t, value):
    value = np.asarray(value)
    if name not in traj:
      traj[name] = np.zeros((num_jobs, horizon) + value.shape[1:], value.dtype)
    ok = jobs >= 0
    traj[name][jobs[ok], t] = value[ok]

  bar = tqdm(total=len(rounds) * horizon, desc=desc, disable=not progress, leave=False)
  for r_i, round_jobs in enumerate(rounds):
    # Split this round's slots over the env groups.
    offs = np.cumsum([0] + slots)
    group_jobs = [round_jobs[offs[g] : offs[g + 1]] for g in range(len(envs))]
    obs, pend, active, done_any = [], [], [], []
    for g, env in enumerate(envs):
      jobs = group_jobs[g]
      fill = seeds[jobs[jobs >= 0][0]] if np.any(jobs >= 0) else seeds[0]
      s = np.where(jobs >= 0, seeds[np.maximum(jobs, 0)], fill)
      t0 = time.perf_counter()
      o = env.reset([int(x) for x in s])
      t_env += time.perf_counter() - t0
      cells = np.where(jobs >= 0, job_cell[np.maximum(jobs, 0)], 0)
      obs.append(o)
      pend.append(actor(o, cells, _step_key(key, r_i, 0, g)))
      active.append(jobs >= 0)
      done_any.append(np.zeros(len(jobs), bool))
    for t in range(horizon):
      if not any(np.any(a & ~d) for a, d in zip(active, done_any)):
        break
      for g, env in enumerate(envs):
        jobs = group_jobs[g]
        t0 = time.perf_counter()
        out = pend[g]
        action = np.asarray(out["action"], np.float32)  # blocks on this group only
        t_wait += time.perf_counter() - t0
        if record:
          for name, v in out.items():
            if name not in skip_record:
              rec(name, jobs, t, v)
          rec("proprio", jobs, t, obs[g]["proprio"])
          rec("state", jobs, t, obs[g]["state"])
        t0 = time.perf_counter()
        o, reward, done, info = env.step(action)
        t_env += time.perf_counter() - t0
        live = active[g] & ~done_any[g]
        ok = jobs >= 0
        returns[jobs[live]] += np.asarray(reward, np.float32)[live]
        lengths[jobs[live]] += 1
        succ = np.asarray(info["success"], bool)
        # Success at the last step of the episode: overwrite while the episode is live.
        success[jobs[live]] = succ[live]
        if record:
          rec("reward", jobs, t, np.asarray(reward, np.float32))
          rec("success", jobs, t, succ)
          rec("done", jobs, t, np.asarray(done, bool))
        done_any[g] = done_any[g] | np.asarray(done, bool)
        obs[g] = o
        if t + 1 < horizon:
          cells = np.where(ok, job_cell[np.maximum(jobs, 0)], 0)
          pend[g] = actor(o, cells, _step_key(key, r_i, t + 1, g))
      bar.update(1)
  bar.close()
  return RolloutResult(
    success=success,
    returns=returns,
    lengths=lengths,
    trajectories=traj if record else None,
    timing={"env_s": t_env, "wait_s": t_wait},
  )


def select_cells(per_cell: jax.Array, slot_cell) -> jax.Array:
  """For slot n, cell ``slot_cell[n]``'s row.

  Args:
    per_cell: f[K, N, ...], one output per cell (policy) for every slot.
    slot_cell: int[N].

  Returns:
    f[N, ...].
  """
  import jax.numpy as jnp

  slot_cell = jnp.asarray(slot_cell)
  return per_cell[slot_cell, jnp.arange(per_cell.shape[1])]
