"""Offline evaluation of frozen encoders on recorded demonstrations: the protocol's BC trained on N
episodes of a demo set, scored by held-out action error (MSE, per-dimension R^2) on held-out
episodes chosen by a seeded split that is the same for every encoder.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from vipro_jax import protocol
from vipro_jax.evaluation import cells
from vipro_jax.evaluation.features import FeatureCache
from vipro_jax.policies import bc as bc_lib

METHOD = "offline"


# ---------------------------------------------------------------------------------------- metric
def step_mask(lengths, num_steps: int) -> np.ndarray:
  """Valid steps of padded episodes.

  Args:
    lengths: int[E] episode lengths.
    num_steps: T, the padded length.

  Returns:
    bool[E, T], True for step t < lengths[e].
  """
  lengths = np.asarray(lengths, np.int64)
  if np.any(lengths < 0) or np.any(lengths > num_steps):
    raise ValueError(f"step_mask: lengths {lengths.tolist()} outside [0, {num_steps}]")
  return np.arange(num_steps)[None, :] < lengths[:, None]


def action_metrics(pred, target, mask=None) -> dict:
  """Held-out action error over the valid steps.

  ``mse`` is the mean over valid steps and action dimensions of the squared error (the BC loss's
  definition); ``r2[d] = 1 - SSE_d / SST_d`` with SST_d taken around the held-out mean of
  dimension d. A dimension that is constant over the held-out steps (SST_d = 0) has no R^2
  (None), and ``r2_mean`` averages the defined ones.

  Args:
    pred: f[..., A] predicted actions.
    target: f[..., A] recorded actions, same shape.
    mask: bool[...] valid steps (default all); padded steps are ignored.

  Returns:
    ``{"mse", "mse_per_dim", "r2_per_dim", "r2_mean", "num_steps"}`` (floats / lists; None where
    undefined).
  """
  pred = np.asarray(pred, np.float64)
  target = np.asarray(target, np.float64)
  if pred.shape != target.shape or pred.ndim < 1:
    raise ValueError(f"action_metrics: pred {pred.shape} and target {target.shape} differ")
  a = pred.shape[-1]
  m = np.ones(pred.shape[:-1], bool) if mask is None else np.asarray(mask, bool)
  if m.shape != pred.shape[:-1]:
    raise ValueError(f"action_metrics: mask {m.shape} does not match steps {pred.shape[:-1]}")
  p, y = pred[m].reshape(-1, a), target[m].reshape(-1, a)
  n = len(y)
  if n == 0:
    raise ValueError("action_metrics: no valid step")
  sse = np.sum(np.square(p - y), axis=0)
  sst = np.sum(np.square(y - y.mean(axis=0)), axis=0)
  # Relative to the spread of the targets: a dimension with no spread has no R^2.
  defined = sst > 1e-12 * np.maximum(1.0, np.sum(np.square(y), axis=0))
  r2 = [float(1.0 - s / t) if ok else None for s, t, ok in zip(sse, sst, defined)]
  vals = [v for v in r2 if v is not None]
  return {
    "mse": float(sse.sum() / (n * a)),
    "mse_per_dim": (sse / n).tolist(),
    "r2_per_dim": r2,
    "r2_mean": float(np.mean(vals)) if vals else None,
    "num_steps": int(n),
  }


# ----------------------------------------------------------------------------------------- split
def split_episodes(num_episodes: int, num_heldout: int, seed: int) -> tuple[list, list]:
  """The deterministic train / held-out split of a demo set's episodes.

  Depends only on (num_episodes, num_heldout, seed), so every encoder and every N sees the same
  held-out episodes; the N-episode training set is the first N of the training order, so the
  sets are nested (5 within 10 within 25).

  Args:
    num_episodes: episodes in the demo set.
    num_heldout: episodes held out, >= 1.
    seed: the split seed.

  Returns:
    ``(train_order, heldout)``: manifest indices, ``heldout`` sorted.
  """
  if num_heldout < 1:
    raise ValueError(f"offline split: num_heldout must be >= 1, got {num_heldout}")
  if num_episodes <= num_heldout:
    raise ValueError(
      f"offline split: {num_episodes} episodes leave none to train on after {num_heldout} held out"
    )
  perm = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0FF1])).permutation(
    num_episodes
  )
  return [int(i) for i in perm[num_heldout:]], sorted(int(i) for i in perm[:num_heldout])


# ---------------------------------------------------------------------------------- cell inputs
def _csv(text) -> list[str]:
  if isinstance(text, (list, tuple)):
    return [str(x) for x in text if str(x)]
  return [x.strip() for x in str(text or "").split(",") if x.strip()]


def resolve_datasets(config) -> dict[str, dict]:
  """The demo sets and cameras of an offline sweep.

  Args:
    config: the offline config: ``datasets`` (``"SUITE/TASK,..."`` under ``demo_dir``) and
      ``cameras`` (comma list; empty = every camera of each demo set's manifest).

  Returns:
    ``{suite: {"tasks": [...], "cameras": [...]}}`` as ``protocol.enumerate_cells`` takes it;
    ValueError for a malformed name, a missing demo set, or tasks of one suite whose cameras
    differ while ``cameras`` is empty.
  """
  from vipro_jax.data import demos as demo_io

  names = _csv(config.datasets)
  if not names:
    raise ValueError("offline: config.datasets is empty; set --config.datasets=SUITE/TASK")
  out: dict[str, dict] = {}
  for name in names:
    suite, sep, task = name.partition("/")
    if not sep or not suite or not task or "/" in task:
      raise ValueError(
        f"offline: dataset {name!r} is not SUITE/TASK (a folder of {config.demo_dir})"
      )
    tdir = demo_io.task_dir(config.demo_dir, suite, task)
    man = demo_io.read_manifest(tdir)
    if man is None:
      raise ValueError(
        f"offline: no demos for {name} in {config.demo_dir!r} ({tdir}/manifest.json missing)"
      )
    cams = _csv(config.cameras) or list(man.get("cameras", []))
    if not cams:
      raise ValueError(f"offline: demos in {tdir} list no camera; set --config.cameras")
    spec = out.setdefault(suite, {"tasks": [], "cameras": cams})
    if spec["cameras"] != cams:
      raise ValueError(
        f"offline: the demo sets of suite {suite!r} have different cameras ({spec['cameras']} vs "
        f"{cams} in {tdir}); name the cameras with --config.cameras"
      )
    if task not in spec["tasks"]:
      spec["tasks"].append(task)
  return out


def check_cell_inputs(cell: protocol.Cell, config) -> dict:
  """Validates an offline cell's demo set (each failure a ValueError naming what and where).

  The demo set must exist, hold at least ``num_demos + heldout.num_episodes`` episodes, store
  pixels of the cell's camera and have frames of ``config.image_size`` px.

  Args:
    cell: the offline cell.
    config: the offline config.

  Returns:
    The demo manifest.
  """
  tdir, man = cells.read_demo_manifest(cell, config)
  have = len(man.get("episodes", []))
  held = int(config.heldout.num_episodes)
  if have < cell.num_demos + held:
    raise ValueError(
      f"cell {cell.cell_id}: needs {cell.num_demos} training + {held} held-out episodes of "
      f"{cell.suite}/{cell.task}, {tdir} has only {have} (lower config.demos or "
      "config.heldout.num_episodes)"
    )
  cells.check_demo_camera(cell, man, tdir)
  size = man.get("image_size")
  if size is not None and int(size) != int(config.image_size):
    raise ValueError(
      f"cell {cell.cell_id}: demos in {tdir} are {size} px, the config says "
      f"{config.image_size} px (set --config.image_size={size})"
    )
  return man


def load_episode_arrays(root: str, suite: str, task: str) -> dict:
  """Proprio, actions and lengths of every episode of a demo set, padded to the longest.

  Episodes of different lengths (real recordings) are zero-padded by ``load_demos(..., pad=True)``;
  ``lengths`` gives the valid steps.

  Args:
    root: the demos root.
    suite, task: the demo set.

  Returns:
    ``{"proprio": f32[E, T, P], "actions": f32[E, T, A], "lengths": int32[E], "manifest"}``.
  """
  from vipro_jax.data.demos import load_demos

  d = load_demos(root, suite, task, cameras=(), load_pixels=False, pad=True)
  return {
    "proprio": np.asarray(d["proprio"], np.float32),
    "actions": np.asarray(d["actions"], np.float32),
    "lengths": np.asarray(d["lengths"], np.int32),
    "manifest": d["manifest"],
  }


def _pad_steps(arrays: list[np.ndarray], num_steps: int) -> np.ndarray:
  out = np.zeros((len(arrays), num_steps) + arrays[0].shape[1:], np.float32)
  for i, a in enumerate(arrays):
    out[i, : len(a)] = a
  return out


def _features(bundle, cache: FeatureCache, config, cell, episodes: list, lengths, num_steps: int):
  """f32[E, T, D] features of the listed manifest episodes (cached per episode), zero-padded."""
  feats = []
  for ep, n in zip(episodes, lengths):
    f = cache.demo_features(
      bundle.embed_fn,
      bundle.cache_key,
      config.demo_dir,
      cell.suite,
      cell.task,
      cell.camera,
      [ep],
      image_size=config.image_size,
      batch_size=config.embed_batch_size,
    )[0]
    if len(f) != int(n):
      raise ValueError(
        f"{cell.suite}/{cell.task}: {ep['file']} has {len(f)} frames of {cell.camera!r} but "
        f"{int(n)} actions"
      )
    feats.append(f)
  return _pad_steps(feats, num_steps)


@functools.lru_cache(maxsize=32)
def _predict_fn(action_dim: int, hyper: bc_lib.BCHyper):
  """jit f(params[K], stats[K], inputs f32[N, D]) -> actions f32[K, N, A] (cached)."""
  act = bc_lib.make_act_fn(bc_lib.make_model(action_dim, hyper))
  return jax.jit(jax.vmap(act, in_axes=(0, 0, None)))


# ------------------------------------------------------------------------------------------ run
def run_offline_group(
  cells, bundle, config, cache: FeatureCache, progress: bool = False
) -> list[dict]:
  """Trains the seeds of one (encoder, demo set, camera, N) setting and scores them held out.

  BC exactly as the protocol's cells train it (`bc_lib.train_bc`, the config's ``bc`` section,
  seeds in one vmap, rows padded to ``bc.pad_to_demos`` episodes for one compilation); at each
  evaluation point every seed's policy (inference-mode BatchNorm) predicts the held-out actions.
  The headline numbers are those of the final policy: the held-out episodes are a test set, so no
  evaluation point is chosen on them (the per-point curve is kept).

  Args:
    cells: offline cells that differ only in seed.
    bundle: the loaded encoder (`cells.EncoderBundle`, pixels).
    config: the offline config.
    cache: the feature cache.
    progress: show a progress bar.

  Returns:
    One result dict per cell: ``heldout`` (`action_metrics` of the final policy), the per-point
    ``curve``, the split's episode files, the train-mean baseline's MSE, timings.
  """
  cells = list(cells)
  if len({c.group_key for c in cells}) != 1:
    raise ValueError("run_offline_group: cells must differ only in seed")
  if not bundle.uses_pixels:
    raise ValueError(
      f"offline evaluation needs a pixel encoder, got {bundle.spec!r} (the demos' state is not "
      "an input here)"
    )
  c0 = cells[0]
  t0 = time.perf_counter()
  man = check_cell_inputs(c0, config)
  d = load_episode_arrays(config.demo_dir, c0.suite, c0.task)
  eps = man["episodes"]
  train_order, heldout = split_episodes(
    len(eps), int(config.heldout.num_episodes), int(config.heldout.split_seed)
  )
  train = train_order[: c0.num_demos]
  t_max = int(d["actions"].shape[1])

  def arrays(idx):
    lengths = d["lengths"][idx]
    f = _features(bundle, cache, config, c0, [eps[i] for i in idx], lengths, t_max)
    x = np.concatenate([f, d["proprio"][idx]], -1)
    return x, d["actions"][idx], step_mask(lengths, t_max)

  x_tr, y_tr, m_tr = arrays(train)
  x_ho, y_ho, m_ho = arrays(heldout)
  t_feat = time.perf_counter() - t0
  inputs, targets = x_tr[m_tr], y_tr[m_tr]  # valid training steps only
  n_valid = len(inputs)
  cap = int(config.bc.get("pad_to_demos", 0) or 0) * t_max
  if cap > n_valid:  # one compilation for every N (as the simulator cells pad)
    inputs = np.concatenate([inputs, np.zeros((cap - n_valid, inputs.shape[1]), np.float32)])
    targets = np.concatenate([targets, np.zeros((cap - n_valid, targets.shape[1]), np.float32)])
  hyper = bc_lib.BCHyper.from_config(config.bc)
  action_dim = int(targets.shape[-1])
  predict = _predict_fn(action_dim, hyper)
  x_flat = jnp.asarray(x_ho.reshape(-1, x_ho.shape[-1]))
  curve: list[list[dict]] = [[] for _ in cells]

  def evaluate(e, params, stats):
    pred = np.asarray(predict(params, stats, x_flat)).reshape((len(cells),) + y_ho.shape)
    mses = []
    for i in range(len(cells)):
      m = action_metrics(pred[i], y_ho, m_ho)
      m["step"] = (int(e) + 1) * hyper.eval_every
      curve[i].append(m)
      mses.append(m["mse"])
    return -np.asarray(mses, np.float32)  # train_bc keeps the max: the lowest error

  keys = jnp.stack([jax.random.key(int(c.seed)) for c in cells])
  res = bc_lib.train_bc(
    inputs,
    targets,
    keys,
    hyper,
    evaluate,
    num_valid=n_valid,
    progress=progress,
    desc=f"offline bc {c0.task}/{c0.camera}/n{c0.num_demos}",
  )
  # What predicting the training episodes' mean action scores on the held-out steps.
  baseline = action_metrics(np.broadcast_to(targets[:n_valid].mean(0), y_ho.shape), y_ho, m_ho)
  out = []
  for i, c in enumerate(cells):
    best = int(np.argmin([p["mse"] for p in curve[i]]))
    out.append(
      {
        "cell": c.to_dict(),
        "cell_id": c.cell_id,
        "method": METHOD,
        "heldout": {k: v for k, v in curve[i][-1].items() if k != "step"},
        "final_step": curve[i][-1]["step"],
        "curve": curve[i],
        "lowest_mse_step": curve[i][best]["step"],
        "loss_curve": res.loss_curve[i].tolist(),
        "eval_steps": res.eval_steps,
        "baseline_train_mean": {"mse": baseline["mse"], "r2_mean": baseline["r2_mean"]},
        "encoder_spec": bundle.spec,
        "encoder_fingerprint": bundle.fingerprint,
        "encoder_forward": bundle.forward,
        "split_seed": int(config.heldout.split_seed),
        "train_episodes": [eps[j]["file"] for j in train],
        "heldout_episodes": [eps[j]["file"] for j in heldout],
        "num_train_samples": int(n_valid),
        "num_heldout_samples": int(m_ho.sum()),
        "trained_with_seeds": [x.seed for x in cells],
        "timing": {
          "features_s": t_feat,
          "train_s": res.train_seconds,
          "eval_s": res.eval_seconds,
        },
      }
    )
  return out
