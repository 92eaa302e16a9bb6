"""Offline evaluation: the held-out metric against numpy, the seeded split, validation, a sweep on
a tiny demo set made here (actions a function of the pixels), resume, and the offline table."""

import json
import os
import subprocess
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import eval_offline
from vipro_jax import protocol
from vipro_jax.convert import Preprocess
from vipro_jax.data import demos as demo_io
from vipro_jax.evaluation import intervals, offline, sweep, tables

# Never built: the sweeps here load `pooled_projection` in its place (no ResNet compile), and the
# entry-point rerun must skip every cell, so it never resolves this arch.
ENCODER = "scratch:pooled_projection"
CAMERA = "wrist"


def write_demo_set(root, suite="real", task="drawer", episodes=6, steps=20, size=32, seed=0):
  """Episodes whose frames are flat colours (red, green from a per-step u in [0, 1]^2) and whose
  actions are (2 u - 1, 0.5): two dimensions learnable from the pixels, one constant."""
  rng = np.random.default_rng(seed)
  tdir = demo_io.task_dir(str(root), suite, task)
  os.makedirs(tdir, exist_ok=True)
  man = demo_io.new_manifest(suite, task, seed, episodes, [CAMERA], size, True, steps)
  for k in range(episodes):
    u = rng.uniform(size=(steps, 2)).astype(np.float32)
    pix = np.empty((steps, size, size, 3), np.uint8)
    pix[..., 0] = (u[:, None, None, 0] * 255).astype(np.uint8)
    pix[..., 1] = (u[:, None, None, 1] * 255).astype(np.uint8)
    pix[..., 2] = 128
    actions = np.concatenate([2 * u - 1, np.full((steps, 1), 0.5, np.float32)], -1)
    demo_io.write_episode(
      os.path.join(tdir, demo_io.episode_file(k)),
      {
        f"pixels_{CAMERA}": pix,
        "proprio": rng.normal(size=(steps, 2)).astype(np.float32),
        "state": np.zeros((steps, 1), np.float32),
        "actions": actions,
        "rewards": np.zeros(steps, np.float32),
        "success": np.zeros(steps, bool),
      },
      compress=False,
    )
    man["episodes"].append({"file": demo_io.episode_file(k), "seed": k, "length": steps})
  man["complete"] = True
  demo_io.write_manifest(os.path.join(tdir, demo_io.MANIFEST), man)
  return str(root)


class PooledProjection(nn.Module):
  """A frozen random projection of 4x4-pooled pixels (a stand-in encoder)."""

  @nn.compact
  def __call__(self, x, train=False):
    b, h, w, c = x.shape
    x = x.reshape(b, 4, h // 4, 4, w // 4, c).mean((2, 4)).reshape(b, -1)
    return nn.Dense(16, kernel_init=nn.initializers.normal(0.5))(x)


def pooled_projection(spec, seed=0, allow_torchscript=False):
  model = PooledProjection()
  variables = model.init(jax.random.key(seed), jnp.zeros((1, 32, 32, 3)))
  return model, variables, Preprocess.for_size(32)


def tiny_config(demo_dir):
  c = eval_offline.get_config("tiny")
  c.demo_dir = str(demo_dir)
  c.datasets = "real/drawer"
  return c


def test_metric_against_a_hand_computed_case_and_numpy():
  # Episode 0: 3 valid steps; episode 1: 1 valid step then 2 padded steps holding garbage.
  target = np.array([[[0, 1], [1, 1], [2, 1]], [[3, 1], [9e9, 9], [-5, 7]]], np.float64)
  pred = np.array([[[0, 0], [1, 1], [2, 1]], [[4, 1], [0, 0], [1e3, 1]]], np.float64)
  mask = offline.step_mask([3, 1], 3)
  assert mask.tolist() == [[True, True, True], [True, False, False]]
  m = offline.action_metrics(pred, target, mask)
  # Valid rows: targets (0,1) (1,1) (2,1) (3,1); errors dim0 (0,0,0,1), dim1 (1,0,0,0).
  # MSE = 2 / 8; dim 0: SSE 1, SST around 1.5 = 5 -> R^2 0.8; dim 1 constant -> undefined.
  assert m["mse"] == pytest.approx(0.25)
  assert m["mse_per_dim"] == pytest.approx([0.25, 0.25])
  assert m["r2_per_dim"][0] == pytest.approx(0.8) and m["r2_per_dim"][1] is None
  assert m["r2_mean"] == pytest.approx(0.8) and m["num_steps"] == 4
  # A random case against numpy written out per dimension.
  rng = np.random.default_rng(1)
  y, p = rng.normal(size=(4, 7, 3)), rng.normal(size=(4, 7, 3))
  mk = offline.step_mask([7, 2, 5, 1], 7)
  m = offline.action_metrics(p, y, mk)
  yv, pv = y[mk], p[mk]
  for d in range(3):
    sst = np.sum((yv[:, d] - yv[:, d].mean()) ** 2)
    assert m["r2_per_dim"][d] == pytest.approx(1 - np.sum((pv[:, d] - yv[:, d]) ** 2) / sst)
  assert m["mse"] == pytest.approx(np.mean((pv - yv) ** 2))
  with pytest.raises(ValueError, match="mask"):
    offline.action_metrics(p, y, mk[:2])


def test_split_is_seeded_disjoint_nested_and_t_interval():
  tr, ho = offline.split_episodes(30, 5, 0)
  assert (tr, ho) == offline.split_episodes(30, 5, 0)
  assert sorted(tr + ho) == list(range(30)) and len(ho) == 5
  assert offline.split_episodes(30, 5, 1)[1] != ho
  with pytest.raises(ValueError, match="none to train"):
    offline.split_episodes(5, 5, 0)
  from scipy import stats

  v = [0.1, 0.3, 0.2]
  mean, lo, hi = intervals.t_interval(v)
  ref = stats.t.interval(0.95, 2, loc=np.mean(v), scale=stats.sem(v))
  assert (lo, hi) == pytest.approx(ref) and mean == pytest.approx(0.2)
  assert intervals.t_interval([0.1]) is None


def test_bad_inputs_name_the_problem(tmp_path):
  c = tiny_config(tmp_path / "demos")
  with pytest.raises(ValueError, match="no demos for real/drawer"):
    offline.resolve_datasets(c)
  write_demo_set(tmp_path / "demos", episodes=5, steps=4)
  c.datasets = "drawer"
  with pytest.raises(ValueError, match="not SUITE/TASK"):
    offline.resolve_datasets(c)
  c.datasets = "real/drawer"
  assert offline.resolve_datasets(c) == {"real": {"tasks": ["drawer"], "cameras": [CAMERA]}}
  cell = protocol.Cell("offline", "r18", "real", "drawer", CAMERA, 4, 100)
  with pytest.raises(ValueError, match="needs 4 training \\+ 2 held-out.*only 5"):
    offline.check_cell_inputs(cell, c)
  with pytest.raises(ValueError, match="camera 'front' not in the demos"):
    offline.check_cell_inputs(protocol.Cell("offline", "r", "real", "drawer", "front", 2, 1), c)
  c.image_size = 64
  with pytest.raises(ValueError, match="32 px.*image_size=32"):
    offline.check_cell_inputs(protocol.Cell("offline", "r", "real", "drawer", CAMERA, 2, 1), c)
  c.image_size = 32
  c.cameras = "front"
  # The whole sweep is validated before any encoder loads or any cell trains.
  with pytest.raises(ValueError, match="camera 'front'"):
    sweep.run_sweep(c, [("r18", ENCODER)], str(tmp_path / "w"), progress=False)
  assert not os.path.exists(tmp_path / "w" / "results")


def test_offline_sweep_learns_resumes_and_tabulates(tmp_path):
  demo_dir = write_demo_set(tmp_path / "demos", episodes=6, steps=20)
  c = tiny_config(demo_dir)
  c.bc.update(num_steps=300, eval_every=150)
  wd = str(tmp_path / "w")
  counts = sweep.run_sweep(
    c, [("r18", ENCODER)], wd, progress=False, encoder_loader=pooled_projection
  )
  assert counts == {"total": 4, "skipped": 0, "ran": 4}
  results = protocol.load_results(os.path.join(wd, "results"))
  assert [r["cell_id"] for r in results] == [
    f"offline/r18/real/drawer/{CAMERA}/demos{n}/seed{s}" for n in (2, 4) for s in (100, 125)
  ]
  held = {tuple(r["heldout_episodes"]) for r in results}
  assert len(held) == 1 and len(next(iter(held))) == 2  # one split for every cell
  for r in results:
    assert not set(r["train_episodes"]) & set(r["heldout_episodes"])
    assert len(r["train_episodes"]) == r["cell"]["num_demos"]
    assert r["num_heldout_samples"] == 40 and [p["step"] for p in r["curve"]] == [150, 300]
    h = r["heldout"]
    assert h["r2_per_dim"][2] is None  # the constant action dimension
    assert h == {k: v for k, v in r["curve"][-1].items() if k != "step"}
  # The pixels carry the actions: with 4 demos the policy beats the training-mean predictor.
  for r in results:
    if r["cell"]["num_demos"] == 4:
      assert r["heldout"]["r2_mean"] > 0.2, r["heldout"]
      assert r["heldout"]["mse"] < r["baseline_train_mean"]["mse"]
  # The training sets are nested and the held-out ones fixed: N=2 is within N=4.
  by_n = {r["cell"]["num_demos"]: r["train_episodes"] for r in results}
  assert by_n[4][:2] == by_n[2]

  # A rerun through the entry point skips every finished cell.
  env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  out = subprocess.run(
    [
      sys.executable,
      "-m",
      "experiments.evaluate",
      "--config=experiments/configs/eval_offline.py:tiny",
      f"--config.demo_dir={demo_dir}",
      "--config.datasets=real/drawer",
      "--config.bc.num_steps=300",
      "--config.bc.eval_every=150",
      f"--encoder={ENCODER}",
      "--label=r18",
      f"--workdir={wd}",
      "--no_progress",
    ],
    capture_output=True,
    text=True,
    env=env,
    timeout=300,
  )
  assert out.returncode == 0, out.stderr[-3000:]
  assert "cells: 4 in shard, 4 already done, 0 run" in out.stdout
  assert json.load(open(os.path.join(wd, "config.offline.json")))["config"]["method"] == "offline"

  # The table: a row for the encoder, a column per N, entries from the per-seed values.
  paths = tables.write_tables(results, str(tmp_path / "tables"))
  md = open(paths["markdown"]).read()
  assert "Offline: real/drawer" in md and "| Encoder | Camera | N=2 | N=4 |" in md
  assert "table_I" not in paths and "fig5" not in paths
  rows = open(paths["offline"]).read().splitlines()
  assert rows[0].startswith("suite,task,encoder,camera,num_demos,mse_mean,ci_low,ci_high")
  assert len(rows) == 3
  for n in (2, 4):
    per = [r["heldout"]["mse"] for r in results if r["cell"]["num_demos"] == n]
    e = tables.summarize_offline([r for r in results if r["cell"]["num_demos"] == n])
    assert e.mse == pytest.approx(np.mean(per)) and [v for _, v in e.per_seed] == per
    assert e.ci == pytest.approx(intervals.t_interval(per, low=0.0)[1:])  # an MSE: cut at 0
    assert tables.fmt_offline(e) in md


def test_offline_table_rows_encoders_columns_demos_next_to_simulator_tables(tmp_path):
  def res(enc, n, seed, mse, r2):
    cell = protocol.Cell("offline", enc, "real", "drawer", CAMERA, n, seed)
    return {
      "cell": cell.to_dict(),
      "cell_id": cell.cell_id,
      "method": "offline",
      "heldout": {"mse": mse, "r2_mean": r2},
      "heldout_episodes": ["a", "b"],
    }

  sim = protocol.Cell("bc", "vipro", "metaworld", "drawer-open", "top_cap2", 5, 100)
  results = [
    res("a", 5, 100, 0.1, 0.5),
    res("a", 5, 125, 0.3, None),
    res("a", 10, 100, 0.05, 0.7),
    res("b", 5, 100, 0.2, 0.1),
    {"cell": sim.to_dict(), "cell_id": sim.cell_id, "method": "bc", "best_success": 0.5},
  ]
  t = tables.build_offline_tables([r for r in results if r["method"] == "offline"])
  assert len(t) == 1 and t[0].header == ["Encoder", "Camera", "N=5", "N=10"]
  assert [row[:2] for row in t[0].rows] == [["a", CAMERA], ["b", CAMERA]]
  assert t[0].rows[0][2].startswith("0.2 [") and t[0].rows[0][2].endswith("(0.1 / 0.3); R² 0.500")
  assert t[0].rows[0][3] == "0.05 [n/a] (1 seed); R² 0.700" and t[0].rows[1][3] == "-"
  paths = tables.write_tables(results, str(tmp_path / "t"), figure=False)
  md = open(paths["markdown"]).read()
  assert "Offline: real/drawer" in md and "Table I:" in md and "table_I" in paths


def _padding_load_demos(root, suite, task, cameras=(), num_demos=None, load_pixels=True, pad=False):
  """load_demos with ``pad=True`` as its contract reads: episodes zero-padded to the longest,
  ``lengths`` the true lengths (arrays only; what offline evaluation reads)."""
  assert pad and not load_pixels
  tdir = demo_io.task_dir(root, suite, task)
  man = demo_io.read_manifest(tdir)
  eps = [np.load(os.path.join(tdir, e["file"])) for e in man["episodes"]]
  lengths = np.array([len(z["actions"]) for z in eps], np.int32)
  out = {"lengths": lengths, "manifest": man}
  for key in ("proprio", "actions"):
    arr = np.full((len(eps), lengths.max()) + eps[0][key].shape[1:], 7e3, np.float32)
    for i, z in enumerate(eps):
      arr[i, : lengths[i]] = z[key]
    out[key] = arr
  return out


@pytest.mark.parametrize("padding", ["load_demos", "garbage"])
def test_variable_length_episodes_are_masked(tmp_path, monkeypatch, padding):
  root = tmp_path / "demos"
  write_demo_set(root, episodes=5, steps=12)
  tdir = demo_io.task_dir(str(root), "real", "drawer")
  for k, n in ((1, 5), (3, 9)):  # shorten two episodes
    path = os.path.join(tdir, demo_io.episode_file(k))
    with np.load(path) as z:
      ep = {key: z[key][:n] for key in z.files}
    demo_io.write_episode(path, ep, compress=False)
  if padding == "garbage":  # padded steps hold 7e3: any that reached the error would show
    monkeypatch.setattr(demo_io, "load_demos", _padding_load_demos)
  c = tiny_config(root)
  c.demos = (2,)
  c.seeds = (100,)
  c.bc.update(hidden=(16, 16), num_steps=100, eval_every=100, pad_to_demos=0)
  from vipro_jax.evaluation import cells as cells_lib
  from vipro_jax.evaluation.features import FeatureCache

  bundle = cells_lib.load_encoder_bundle(ENCODER, "proj", image_size=32, loader=pooled_projection)
  cell = protocol.Cell("offline", "proj", "real", "drawer", CAMERA, 2, 100)
  (r,) = offline.run_offline_group([cell], bundle, c, FeatureCache(None))
  lengths = {demo_io.episode_file(k): n for k, n in enumerate((12, 5, 12, 9, 12))}
  assert r["num_heldout_samples"] == sum(lengths[f] for f in r["heldout_episodes"])
  assert r["num_train_samples"] == sum(lengths[f] for f in r["train_episodes"])
  # The padding (7e3) never reaches the error: predictions are near the [-1, 1] actions.
  assert r["heldout"]["mse"] < 10 and np.isfinite(r["loss_curve"]).all()


def test_offline_evaluation_of_an_exported_then_imported_rlds_dataset(tmp_path):
  """The user's path: a dataset in RLDS -> data_prep.import_rlds -> offline evaluation."""
  from data_prep import export_rlds, import_rlds
  from vipro_jax.evaluation import cells as cells_lib
  from vipro_jax.evaluation.features import FeatureCache

  write_demo_set(tmp_path / "sim", episodes=5, steps=12)
  export_rlds.export(str(tmp_path / "sim"), str(tmp_path / "rlds"), progress=False)
  man = import_rlds.import_dataset(
    str(tmp_path / "rlds"), str(tmp_path / "demos"), suite="real", task="drawer", progress=False
  )
  assert man["complete"] and len(man["episodes"]) == 5
  c = tiny_config(tmp_path / "demos")
  c.demos, c.seeds = (2,), (100,)
  c.bc.update(hidden=(16, 16), num_steps=100, eval_every=100, pad_to_demos=0)
  bundle = cells_lib.load_encoder_bundle(ENCODER, "proj", image_size=32, loader=pooled_projection)
  cell = protocol.Cell("offline", "proj", "real", "drawer", CAMERA, 2, 100)
  offline.check_cell_inputs(cell, c)
  (r,) = offline.run_offline_group([cell], bundle, c, FeatureCache(None))
  assert r["num_train_samples"] == 24 and r["num_heldout_samples"] == 24
  assert np.isfinite(r["heldout"]["mse"]) and len(r["heldout"]["r2_per_dim"]) == 3
