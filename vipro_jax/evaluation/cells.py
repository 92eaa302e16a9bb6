"""Running protocol cells: frozen encoder -> cached demo features -> BC / PPO -> batched rollouts;
every result dict carries ``best_success``, the curve and the per-point ``eval_episodes`` /
``eval_successes`` counts.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import convert, deploy, envs, protocol
from vipro_jax.deploy import policy_file
from vipro_jax.evaluation.features import FeatureCache, encoder_fingerprint
from vipro_jax.evaluation.rollout import rollout_seeds, run_episodes, select_cells
from vipro_jax.policies import bc as bc_lib

STATE_SPEC = "state"


@dataclasses.dataclass
class EncoderBundle:
  label: str
  spec: str
  embed_fn: Callable | None  # None: state input (no vision)
  fingerprint: str
  num_features: int | None = None
  preprocess: Any = None
  model: Any = None  # the Flax encoder and its variables (what a saved policy stores)
  variables: Any = None
  forward: str = "plain/default"  # how embed_fn computes (`vipro_jax.deploy.ForwardChoice.tag`)

  @property
  def cache_key(self) -> str:
    """Returns: the feature-cache key: the fingerprint, with the forward unless it is the
    model's own (its features differ by float rounding, so they are cached apart)."""
    if self.forward == "plain/default":
      return self.fingerprint
    import hashlib

    return hashlib.sha256(f"{self.fingerprint}|{self.forward}".encode()).hexdigest()

  @property
  def uses_pixels(self) -> bool:
    """Returns: whether the encoder reads images (False for the true state)."""
    return self.embed_fn is not None


def scaled_preprocess(preprocess, render_size: int):
  """The encoder's preprocessing with the 256 -> 224 resize/crop scaled to ``render_size``.

  Args:
    preprocess: a `Preprocess` (or None for ``"state"``).
    render_size: the rendered frame side.

  Returns:
    The `Preprocess` (unchanged at 256 px).
  """
  if render_size == 256 or preprocess is None:
    return preprocess
  crop = max(8, int(round(render_size * preprocess.image_size / preprocess.resize_size)))
  return dataclasses.replace(preprocess, image_size=crop, resize_size=int(render_size))


# ``config.encoder_forward``: "deployed" is `vipro_jax.deploy`'s forward (BatchNorm folded for
# feature ResNets; on a CPU XLA's own kernels and Winograd 3x3s), "plain" the model's own forward
# with jaxlib's kernels. Both give the same features up to float rounding (tests/test_eval_forward.py).
ENCODER_FORWARDS = ("deployed", "plain")


def load_encoder_bundle(
  spec: str,
  label: str,
  image_size: int = 256,
  seed: int = 0,
  allow_torchscript: bool = False,
  loader: Callable | None = None,
  forward: str = "deployed",
) -> EncoderBundle:
  """Resolve ``spec`` into a frozen embedding function.

  Args:
    spec: an encoder spec (`vipro_jax.convert.load_encoder`), or ``"state"`` for the no-vision
      control (the policy sees the true state).
    label: the row label.
    image_size: render size; the protocol's 256 -> 224 transform is scaled when it is not 256.
    seed: initialisation seed for ``scratch:`` specs.
    allow_torchscript: as in `load_encoder`.
    loader: replaces `load_encoder` (tests).
    forward: one of `ENCODER_FORWARDS`: the deployed policy's forward (`vipro_jax.deploy.
      choose_forward`'s rule) or the model's own.

  Returns:
    An `EncoderBundle`; an unresolvable spec raises ValueError naming it.
  """
  if forward not in ENCODER_FORWARDS:
    raise ValueError(f"encoder_forward={forward!r}: expected one of {ENCODER_FORWARDS}")
  if spec == STATE_SPEC:
    return EncoderBundle(label=label, spec=spec, embed_fn=None, fingerprint="state")
  load = loader or convert.load_encoder
  try:
    model, variables, pre = load(spec, seed=seed, allow_torchscript=allow_torchscript)
  except (FileNotFoundError, OSError) as e:
    raise ValueError(f"encoder spec {spec!r} (label {label!r}) does not resolve: {e}") from e
  pre = scaled_preprocess(pre, image_size)
  choice = deploy.choose_forward(model) if forward == "deployed" else deploy.forward.PLAIN
  embed = deploy.frozen_embed_fn(model, variables, pre, choice)
  return EncoderBundle(
    label=label,
    spec=spec,
    embed_fn=embed,
    fingerprint=encoder_fingerprint(spec, variables, pre),
    num_features=getattr(model, "num_features", None),
    preprocess=pre,
    model=model,
    variables=variables,
    forward=choice.tag,
  )


# --------------------------------------------------------------------------------- input checks
def read_demo_manifest(cell: protocol.Cell, config, hint: str = "") -> tuple[str, dict]:
  """The manifest of the cell's demo set, or a ValueError naming the cell and the path.

  Args:
    cell: the cell (suite, task).
    config: the sweep config (``demo_dir``).
    hint: appended to the error (how to make the demos).

  Returns:
    ``(task directory, manifest)``.
  """
  from vipro_jax.data import demos as demo_io

  tdir = demo_io.task_dir(config.demo_dir, cell.suite, cell.task)
  man = demo_io.read_manifest(tdir)
  if man is None:
    raise ValueError(
      f"cell {cell.cell_id}: no demos for {cell.suite}/{cell.task} in "
      f"{config.demo_dir!r} ({tdir}/manifest.json missing{hint})"
    )
  return tdir, man


def check_demo_camera(cell: protocol.Cell, man: dict, tdir: str) -> None:
  """ValueError unless the demo set stores pixels of the cell's camera.

  Args:
    cell: the cell (camera).
    man: the demo manifest.
    tdir: its directory (for the message).

  Returns:
    None.
  """
  if not man.get("pixels", True):
    raise ValueError(
      f"cell {cell.cell_id}: demos in {tdir} have no pixels (--no_pixels); "
      f"camera {cell.camera!r} unavailable"
    )
  if cell.camera not in man.get("cameras", []):
    raise ValueError(
      f"cell {cell.cell_id}: camera {cell.camera!r} not in the demos of {tdir} "
      f"(they have {man.get('cameras')})"
    )


def check_cell_inputs(
  cell: protocol.Cell,
  config,
  needs_pixels: bool,
  hint: str = "; make them with `python -m data_prep.make_demos`",
) -> dict:
  """Validates the demo set of ``cell``: it exists, has enough demos, carries the camera and was
  rendered at the configured size (each failure a ValueError naming what and where).

  Args:
    cell: the protocol cell.
    config: the sweep config.
    needs_pixels: the encoder reads pixels (not ``"state"``).
    hint: appended to a missing-demos error (the sweep adds the exact commands instead).

  Returns:
    The demo manifest.
  """
  tdir, man = read_demo_manifest(cell, config, hint)
  have = len(man.get("episodes", []))
  if have < cell.num_demos:
    raise ValueError(
      f"cell {cell.cell_id}: needs {cell.num_demos} demos of {cell.suite}/"
      f"{cell.task}, {tdir} has only {have}"
    )
  if needs_pixels:
    check_demo_camera(cell, man, tdir)
    if int(man.get("image_size", config.image_size)) != int(config.image_size):
      raise ValueError(
        f"cell {cell.cell_id}: demos in {tdir} are {man.get('image_size')} px, "
        f"the config renders {config.image_size} px"
      )
    cell_size = float(config.get("render_mesh_cell", 0.0))
    if float(man.get("render_mesh_cell", 0.0)) != cell_size:
      raise ValueError(
        f"cell {cell.cell_id}: demos in {tdir} were rendered with render_mesh_cell="
        f"{man.get('render_mesh_cell', 0.0)}, the config renders with {cell_size} (make the demos "
        "with the same --render_mesh_cell)"
      )
  return man


def _demo_arrays(cell, config, bundle: EncoderBundle, cache: FeatureCache, progress: bool):
  """(features f32[K, T, D], proprio f32[K, T, P], actions f32[K, T, A]) of the cell's demos."""
  from vipro_jax.data.demos import load_demos

  man = check_cell_inputs(cell, config, bundle.uses_pixels)
  d = load_demos(
    config.demo_dir, cell.suite, cell.task, cameras=(), num_demos=cell.num_demos, load_pixels=False
  )
  if bundle.uses_pixels:
    feats = cache.demo_features(
      bundle.embed_fn,
      bundle.cache_key,
      config.demo_dir,
      cell.suite,
      cell.task,
      cell.camera,
      man["episodes"][: cell.num_demos],
      image_size=config.image_size,
      batch_size=config.embed_batch_size,
      progress=progress,
    )
  else:
    feats = d["state"].astype(np.float32)
  return feats, d["proprio"].astype(np.float32), d["actions"].astype(np.float32)


# --------------------------------------------------------------------------------- environments
def make_env_groups(cell, config, num_slots: int, render: bool):
  """One or two BatchedEnvs (two when ``config.eval.pipeline``) with ``num_slots`` envs in all.

  Args:
    cell: the protocol cell (suite, task, camera, seed).
    config: the sweep config.
    num_slots: envs in all.
    render: render pixels.

  Returns:
    The list of envs.
  """
  make = config.get("env_factory_override", None) or envs.make
  kw = dict(
    cameras=[cell.camera], image_size=int(config.image_size), render=render, seed=int(cell.seed)
  )
  if config.eval.get("workers"):
    kw["workers"] = config.eval.workers
  if config.get("render_mesh_cell", 0.0):
    kw["mesh_cell"] = float(config.render_mesh_cell)
  if config.eval.pipeline and num_slots >= 2:
    half = num_slots // 2
    return [
      make(cell.suite, cell.task, num_envs=half, **kw),
      make(cell.suite, cell.task, num_envs=num_slots - half, **kw),
    ]
  return [make(cell.suite, cell.task, num_envs=num_slots, **kw)]


class EnvPool:
  """Keeps the env groups of the last (suite, task, camera, size, slots) for the next cell.

  Consecutive groups of a sweep (the 5/10/25-demo sets of one task and camera) then reuse the
  same envs instead of rebuilding models and renderers. ``close()`` when done.
  """

  def __init__(self):
    self._key = None
    self._envs = None

  def get(self, cell, config, slots: int, render: bool):
    """The env groups for ``cell``: reused when the setting matches the last one, else rebuilt.

    Args:
      cell: the protocol cell.
      config: the sweep config.
      slots: envs in all.
      render: render pixels.

    Returns:
      The list of envs (`make_env_groups`).
    """
    key = (
      cell.suite,
      cell.task,
      cell.camera,
      int(config.image_size),
      int(slots),
      bool(render),
      bool(config.eval.pipeline),
    )
    if key != self._key:
      self.close()
      self._envs = make_env_groups(cell, config, slots, render)
      self._key = key
    return self._envs

  def close(self):
    """Closes the pooled envs (their worker processes and renderers)."""
    for env in self._envs or []:
      env.close()
    self._envs, self._key = None, None


def _features_of(bundle: EncoderBundle, obs: dict, camera: str):
  if bundle.uses_pixels:
    return bundle.embed_fn(obs["pixels"][camera])
  return jnp.asarray(obs["state"], jnp.float32)


def eval_slots(config, episodes_in_flight: int) -> int:
  """Envs stepped together: ``config.eval.num_envs`` caps them; 0 puts every episode of the
  evaluation in flight at once (one round: the encoder's batch is all of them, split over the
  two pipelined groups).

  Args:
    config: the sweep config.
    episodes_in_flight: the episodes one evaluation runs (seeds x episodes for a BC group).

  Returns:
    The slot count, in [1, episodes_in_flight].
  """
  cap = int(config.eval.num_envs)
  return max(1, min(cap, episodes_in_flight) if cap > 0 else episodes_in_flight)


def _horizon(envs_, config) -> int:
  h = int(envs_[0].horizon)
  m = int(config.eval.get("max_steps", 0) or 0)
  return min(h, m) if m else h


# ------------------------------------------------------------------------------------------ BC
@functools.lru_cache(maxsize=32)
def _bc_policy_actions(action_dim: int, hyper: bc_lib.BCHyper):
  """jit f(params[K], stats[K], features[N], proprio[N], slot_cell[N]) -> actions[N] (cached)."""
  act = bc_lib.make_act_fn(bc_lib.make_model(action_dim, hyper))

  @jax.jit
  def policy_actions(params, stats, f, prop, slot_cell):
    x = bc_lib.policy_inputs(f, prop)
    a = jax.vmap(act, in_axes=(0, 0, None))(params, stats, x)
    return select_cells(a, slot_cell)

  return policy_actions


def run_bc_group(
  cells,
  bundle: EncoderBundle,
  config,
  cache: FeatureCache,
  progress: bool = False,
  env_pool: EnvPool | None = None,
  save_policy: bool = False,
) -> list[dict]:
  """Trains and evaluates the seeds of one (encoder, suite, task, camera, demos) setting.

  The cells differ only in seed: they train together (one vmap) and evaluate together (one env
  batch, each slot running its own cell's policy).

  Args:
    cells: the protocol cells.
    bundle: the loaded encoder.
    config: the sweep config.
    cache: the feature cache.
    progress: show progress bars.
    env_pool: reuse envs across calls (the caller closes it); default: envs closed on return.
    save_policy: keep each cell's head at its best evaluation point and return it, with the
      encoder, under the result's ``"_policy"`` key (`policy_record`; the sweep writes it).

  Returns:
    One result dict per cell (``best_success`` in [0, 1], the curve, counts, timings).
  """
  cells = list(cells)
  if save_policy and (bundle.model is None or not bundle.uses_pixels):
    raise ValueError(
      f"save_policy: encoder {bundle.label!r} ({bundle.spec}) has no Flax model to save "
      "(a deployable policy reads images through an encoder loaded from a spec)"
    )
  if len({c.group_key for c in cells}) != 1:
    raise ValueError("run_bc_group: cells must differ only in seed")
  c0 = cells[0]
  t0 = time.perf_counter()
  feats, proprio, actions = _demo_arrays(c0, config, bundle, cache, progress)
  t_feat = time.perf_counter() - t0
  k_demos, t_len = actions.shape[:2]
  inputs = np.concatenate([feats, proprio], -1).reshape(k_demos * t_len, -1)
  targets = actions.reshape(k_demos * t_len, -1)
  n_valid = len(inputs)
  cap = int(config.bc.get("pad_to_demos", 0) or 0) * t_len
  if cap > n_valid:  # one compilation for the 5/10/25-demo sets
    inputs = np.concatenate([inputs, np.zeros((cap - n_valid, inputs.shape[1]), np.float32)])
    targets = np.concatenate([targets, np.zeros((cap - n_valid, targets.shape[1]), np.float32)])
  hyper = bc_lib.BCHyper.from_config(config.bc)
  policy_actions = _bc_policy_actions(int(targets.shape[-1]), hyper)

  k = len(cells)
  episodes = int(config.eval.num_episodes)
  slots = eval_slots(config, k * episodes)
  own_pool = env_pool is None
  pool = EnvPool() if own_pool else env_pool
  env_groups = pool.get(c0, config, slots, render=bundle.uses_pixels)
  horizon = _horizon(env_groups, config)
  current: dict[str, Any] = {}
  timing = {"env_s": 0.0, "wait_s": 0.0}
  counts: dict[int, np.ndarray] = {}  # evaluation index -> successes per cell
  best: dict[int, tuple] = {}  # cell index -> (success, params, batch_stats) at its best point

  def actor(obs, slot_cell, key):
    f = _features_of(bundle, obs, c0.camera)
    return {
      "action": policy_actions(
        current["params"], current["stats"], f, jnp.asarray(obs["proprio"], jnp.float32), slot_cell
      )
    }

  def evaluate(e, params, stats):
    current["params"], current["stats"] = params, stats
    seeds = np.concatenate([rollout_seeds(c.seed, e, episodes) for c in cells])
    job_cell = np.repeat(np.arange(k), episodes)
    r = run_episodes(
      env_groups,
      actor,
      seeds,
      job_cell=job_cell,
      horizon=horizon,
      progress=progress,
      desc=f"eval {e}",
    )
    timing["env_s"] += r.timing["env_s"]
    timing["wait_s"] += r.timing["wait_s"]
    per_cell = r.success.reshape(k, episodes)
    counts[int(e)] = per_cell.sum(1).astype(np.int64)
    rate = per_cell.mean(1)
    if save_policy:  # strictly better only: train_bc's best point is the first maximum
      for i in range(k):
        if i not in best or rate[i] > best[i][0]:
          pick = lambda t, i=i: jax.tree.map(lambda v: np.asarray(v[i]), t)
          best[i] = (float(rate[i]), pick(params), pick(stats))
    return rate

  keys = jnp.stack([jax.random.key(int(c.seed)) for c in cells])
  try:
    res = bc_lib.train_bc(
      inputs,
      targets,
      keys,
      hyper,
      evaluate,
      num_valid=n_valid,
      progress=progress,
      desc=f"bc {c0.task}/{c0.camera}/n{c0.num_demos}",
    )
  finally:
    if own_pool:
      pool.close()
  evals = sorted(counts)
  out = []
  for i, c in enumerate(cells):
    out.append(
      {
        "cell": c.to_dict(),
        "cell_id": c.cell_id,
        "method": "bc",
        "best_success": float(res.best_success[i]),
        "best_step": int(res.best_step[i]),
        "success_curve": res.success[i].tolist(),
        "eval_steps": res.eval_steps,
        "loss_curve": res.loss_curve[i].tolist(),
        "encoder_spec": bundle.spec,
        "encoder_fingerprint": bundle.fingerprint,
        "encoder_forward": bundle.forward,
        "num_train_samples": int(n_valid),
        "num_eval_episodes": episodes,
        "eval_episodes": [episodes] * len(evals),
        "eval_successes": [int(counts[e][i]) for e in evals],
        "eval_horizon": horizon,
        "trained_with_seeds": [c.seed for c in cells],
        "timing": {
          "features_s": t_feat,
          "train_s": res.train_seconds,
          "eval_s": res.eval_seconds,
          "env_s": timing["env_s"],
          "policy_wait_s": timing["wait_s"],
        },
      }
    )
    if save_policy:
      low, high = action_bounds(env_groups[0], int(targets.shape[-1]))
      out[-1]["_policy"] = policy_record(
        c,
        bundle,
        config,
        hyper,
        head={"params": best[i][1], "batch_stats": best[i][2]},
        proprio_dim=int(proprio.shape[-1]),
        action_low=low,
        action_high=high,
        best_success=best[i][0],
        best_step=int(res.best_step[i]),
      )
  return out


def action_bounds(env, action_dim: int) -> tuple[list[float], list[float]]:
  """The bounds the env clips actions to (both suites: [-1, 1] per dimension).

  Args:
    env: a BatchedEnv (``action_low`` / ``action_high`` of it or of its first task core).
    action_dim: A.

  Returns:
    ``(low, high)``, lists of A floats.
  """
  src = env
  if not hasattr(env, "action_low") and getattr(env, "cores", None):
    src = env.cores[0]
  low = getattr(src, "action_low", -1.0)
  high = getattr(src, "action_high", 1.0)
  as_list = lambda v: np.broadcast_to(np.asarray(v, np.float32), (action_dim,)).tolist()
  return as_list(low), as_list(high)


def policy_record(
  cell,
  bundle: EncoderBundle,
  config,
  hyper: bc_lib.BCHyper,
  *,
  head: dict,
  proprio_dim: int,
  action_low,
  action_high,
  best_success: float,
  best_step: int,
) -> dict:
  """What a saved policy holds: ``{"meta", "head", "encoder"}`` (`vipro_jax.deploy.write_policy`).

  Args:
    cell: the protocol cell.
    bundle: its loaded encoder (``model`` and ``variables`` set).
    config: the sweep config.
    hyper: the BC hyper-parameters.
    head: ``{"params", "batch_stats"}`` of the cell's head at its best evaluation point.
    proprio_dim: P.
    action_low, action_high: the env's action bounds.
    best_success: the success at that point.
    best_step: its BC step.

  Returns:
    The record.
  """
  enc = jax.tree.map(np.asarray, jax.device_get(bundle.variables))
  meta = {
    "cell": cell.to_dict(),
    "cell_id": cell.cell_id,
    "best_success": float(best_success),
    "best_step": int(best_step),
    "cameras": [cell.camera],
    "image_size": int(config.image_size),
    "proprio_dim": int(proprio_dim),
    "action_dim": len(action_low),
    "action_low": list(action_low),
    "action_high": list(action_high),
    "preprocess": bundle.preprocess.to_dict(),
    "head": {
      "hidden": [int(h) for h in hyper.hidden],
      "bn_eps": float(hyper.bn_eps),
      "last_layer_scale": float(hyper.last_layer_scale),
    },
    "encoder": {
      "spec": bundle.spec,
      "label": bundle.label,
      "fingerprint": bundle.fingerprint,
      "num_features": bundle.num_features,
      "model": policy_file.model_description(bundle.model),
      "variables_sha256": policy_file.encoder_variables_digest(enc),
    },
  }
  return {"meta": meta, "head": head, "encoder": enc}


# ----------------------------------------------------------------------------------------- PPO
def run_ppo_cell(
  cell, bundle: EncoderBundle, config, cache: FeatureCache | None = None, progress: bool = False
) -> dict:
  """PPO on frozen features from the env's dense reward (`vipro_jax.policies.ppo`), evaluated as
  the BC cells are.

  Args:
    cell: the protocol cell.
    bundle: the loaded encoder.
    config: the sweep config.
    cache: unused by PPO (accepted for a uniform runner signature).
    progress: show progress bars.

  Returns:
    The cell's result dict.
  """
  from vipro_jax.policies import ppo as ppo_lib

  if bundle.uses_pixels:
    from vipro_jax.data import demos as demo_io

    man = demo_io.read_manifest(demo_io.task_dir(config.demo_dir, cell.suite, cell.task))
    if man is not None and cell.camera not in man.get("cameras", [cell.camera]):
      raise ValueError(f"cell {cell.cell_id}: camera {cell.camera!r} not in the demos")
  hyper = ppo_lib.PPOHyper.from_config(config.ppo)
  episodes = int(config.eval.num_episodes)
  per_iter = int(config.ppo.episodes_per_iteration)
  slots = eval_slots(config, max(episodes, per_iter))
  env_groups = make_env_groups(cell, config, slots, render=bundle.uses_pixels)
  horizon = _horizon(env_groups, config)
  t0 = time.perf_counter()
  counts: dict[int, int] = {}  # iteration -> successful evaluation episodes

  def inputs_of(obs):
    return bc_lib.policy_inputs(_features_of(bundle, obs, cell.camera), jnp.asarray(obs["proprio"]))

  probe = env_groups[0].reset([0] * env_groups[0].num_envs)
  input_dim = int(inputs_of(probe).shape[-1])
  action_dim = int(env_groups[0].action_dim)

  def collect(it, policy_fn, key):
    def actor(obs, slot_cell, k):
      x = inputs_of(obs)
      return {"x": x, **policy_fn(x, k)}

    seeds = rollout_seeds(cell.seed, 10_000 + it, per_iter)
    r = run_episodes(
      env_groups,
      actor,
      seeds,
      key=key,
      record=True,
      horizon=horizon,
      progress=progress,
      desc=f"ppo collect {it}",
    )
    tr = r.trajectories
    tm = lambda a: np.swapaxes(a, 0, 1)  # [E, T, ...] -> [T, E, ...]
    done = tr["done"].copy()
    done[:, -1] = True  # the horizon ends the episode
    return {
      "x": tm(tr["x"]),
      "action": tm(tr["action"]),
      "logp": tm(tr["logp"]),
      "value": tm(tr["value"]),
      "reward": tm(tr["reward"]),
      "done": tm(done),
      "last_value": np.zeros(per_iter, np.float32),
    }

  def evaluate(it, mean_fn):
    def actor(obs, slot_cell, k):
      return {"action": mean_fn(inputs_of(obs))}

    r = run_episodes(
      env_groups,
      actor,
      rollout_seeds(cell.seed, it, episodes),
      horizon=horizon,
      progress=progress,
      desc=f"ppo eval {it}",
    )
    counts[int(it)] = int(r.success.sum())
    return {"success": float(r.success.mean()), "return": float(r.returns.mean())}

  try:
    res = ppo_lib.train_ppo(
      collect,
      evaluate,
      input_dim,
      action_dim,
      jax.random.key(int(cell.seed)),
      hyper,
      progress=progress,
      desc=f"ppo {cell.task}/{cell.camera}",
    )
  finally:
    for env in env_groups:
      env.close()
  return {
    "cell": cell.to_dict(),
    "cell_id": cell.cell_id,
    "method": "ppo",
    "best_success": res.best_success,
    "best_iteration": res.best_iteration,
    "success_curve": res.success.tolist(),
    "metrics": res.metrics,
    "train_return_curve": [m["mean_return"] for m in res.metrics],
    "eval_return_curve": [m.get("eval_return") for m in res.metrics],
    "lr_curve": [m["learning_rate"] for m in res.metrics],
    "encoder_spec": bundle.spec,
    "encoder_fingerprint": bundle.fingerprint,
    "encoder_forward": bundle.forward,
    "num_eval_episodes": episodes,
    "eval_episodes": [episodes] * len(counts),
    "eval_successes": [counts[it] for it in sorted(counts)],
    "eval_horizon": horizon,
    "timing": {"total_s": time.perf_counter() - t0},
  }
