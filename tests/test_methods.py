"""Every method's tiny config trains through the trainer core (2-device mesh) and its loss falls;
Vi-PRoM stage 2 starts from a stage-1 (MoCo-v3) export; bad inputs fail before training."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh

from experiments.configs import mae as mae_cfg
from experiments.configs import mocov3 as mocov3_cfg
from experiments.configs import r3m as r3m_cfg
from experiments.configs import supervised as sup_cfg
from experiments.configs import vipro as vipro_cfg
from vipro_jax.methods import common, mae, mocov3, r3m, supervised, vipro
from vipro_jax.train import loop
from vipro_jax.train.export import load_exported_encoder
from vipro_jax.train.metrics import read_metrics


@pytest.fixture(scope="module")
def mesh():
  return Mesh(np.array(jax.devices()[:2]), ("data",))


def _losses(workdir):
  return [r["loss"] for r in read_metrics(workdir)]


def _assert_falls(workdir, frac=0.9):
  ls = _losses(workdir)
  assert len(ls) >= 4, ls
  n = max(2, len(ls) // 5)
  first, last = np.mean(ls[:n]), np.mean(ls[-n:])
  assert np.all(np.isfinite(ls)), ls
  assert last < frac * first, f"loss did not fall: {np.round(ls, 3)}"


@pytest.fixture(scope="module")
def mocov3_run(tmp_path_factory, mesh):
  wd = str(tmp_path_factory.mktemp("mocov3"))
  config = mocov3_cfg.get_config("tiny")
  final = loop.train(mocov3.MoCoV3Method, config, wd, mesh=mesh, progress=False)
  return wd, config, final


def test_mocov3_tiny_trains_and_beats_chance(mocov3_run):
  wd, config, final = mocov3_run
  _assert_falls(wd)
  # Below the loss of uniform predictions, 2 terms x 2T x log(B).
  chance = 2 * 2 * config.mocov3.temperature * math.log(config.batch_size)
  assert np.mean(_losses(wd)[-2:]) < chance
  assert final["moco_momentum"] > 0.999  # half-cosine reaches ~1 at the end
  model, variables, meta = load_exported_encoder(os.path.join(wd, "encoder"))
  assert meta["arch"] == "resnet10" and meta["model_kwargs"]["width"] == 8
  feats = model.apply(variables, jnp.zeros((2, 32, 32, 3)), train=False)
  assert feats.shape == (2, model.num_features)


@pytest.fixture(scope="module")
def mocov3_step(mesh):
  """A tiny MoCo-v3 method, its jitted step (`loop.make_train_step`) and the step's trace count."""
  config = mocov3_cfg.get_config("tiny")
  method = mocov3.MoCoV3Method(config)
  traces = []
  bound = method.train_step

  def counted(state, batch):  # runs once per trace, not per call
    traces.append(1)
    return bound(state, batch)

  method.train_step = counted
  return config, method, loop.make_train_step(method, mesh), traces


def test_mocov3_momentum_is_ema_of_base(mocov3_step, mesh):
  config, method, step, _ = mocov3_step
  batch = next(method.make_data())
  state = loop.init_state(method, config, batch, mesh)
  from vipro_jax.train import sharding

  p0 = jax.device_get(state.params["backbone"])
  m0_before = jax.device_get(state.extra["momentum_params"]["backbone"])
  jax.tree_util.tree_map(np.testing.assert_array_equal, p0, m0_before)  # init: copy
  sb = sharding.shard_batch(batch, mesh)
  state, _, _ = step(state, sb)  # lr(0) = 0 (warm-up): params unchanged, momentum = params
  state, _, _ = step(state, sb)
  p2 = jax.device_get(state.params["backbone"])
  mp2 = jax.device_get(state.extra["momentum_params"]["backbone"])
  assert not np.allclose(p2["conv1"]["kernel"], p0["conv1"]["kernel"])
  state, _, _ = step(state, sb)
  mp3 = jax.device_get(state.extra["momentum_params"]["backbone"])
  # MoCo-v3 updates the momentum encoder with the current (pre-step) parameters.
  m = float(common.mocov3_momentum(2, config.num_steps, config.mocov3.momentum))
  want = jax.tree_util.tree_map(lambda a, b: m * a + (1 - m) * b, mp2, p2)
  jax.tree_util.tree_map(
    lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), mp3, want
  )
  assert not np.allclose(mp3["conv1"]["kernel"], mp2["conv1"]["kernel"])


def test_a_methods_step_compiles_once_and_takes_no_config(mocov3_step, mesh):
  import inspect

  from vipro_jax.train import sharding

  config, method, step, traces = mocov3_step
  data = method.make_data(start_step=5)
  state = loop.init_state(method, config, next(data), mesh)
  for _ in range(3):  # new batches each call: no new trace, one compiled program
    state, metrics, finite = step(state, sharding.shard_batch(next(data), mesh))
  assert bool(finite) and np.isfinite(float(metrics["loss"]))
  assert len(traces) == 1 and step._cache_size() == 1
  # What is jitted is a function of the state and the batch: its arguments are their arrays.
  assert list(inspect.signature(mocov3.MoCoV3Method.train_step).parameters) == [
    "self",
    "state",
    "batch",
  ]
  sb = sharding.shard_batch(next(data), mesh)
  args = step.lower(state, sb).args_info
  assert len(jax.tree_util.tree_leaves(args)) == len(jax.tree_util.tree_leaves((state, sb)))


@pytest.mark.parametrize("name", ["mae", "mocov3", "r3m", "supervised", "vipro"])
def test_a_method_reads_its_config_once_when_built(name):
  """Built from a recording config, a method reads nothing more when it is initialised or its
  step traced (jax.eval_shape: no compile)."""
  from vipro_jax import config_guard, methods, registry

  cfg = registry.load(f"experiments.configs.{name}").get_config("tiny")
  rec = config_guard.ReadRecorder(cfg)
  method = methods.get(name)(rec)
  assert isinstance(method, common.Method)
  batch = next(method.make_data())
  method.validate(batch)
  read = set(rec.reads)
  state = jax.eval_shape(method.init, jax.random.PRNGKey(0), batch)
  _, metrics = jax.eval_shape(method.train_step, state, batch)
  assert "loss" in metrics and rec.reads == read, sorted(rec.reads - read)


def test_methods_get_names_the_valid_methods():
  from vipro_jax import methods

  assert methods.get("mocov3") is mocov3.MoCoV3Method
  with pytest.raises(
    ValueError,
    match=r"unknown method 'nope'; valid: \['mae', 'mocov3', 'r3m', 'supervised', 'vipro'\]",
  ):
    methods.get("nope")


def test_momentum_schedule_and_lars_masks():
  np.testing.assert_allclose(common.mocov3_momentum(0, 100), 0.99, rtol=1e-7)
  np.testing.assert_allclose(common.mocov3_momentum(50, 100), 0.995, rtol=1e-7)
  np.testing.assert_allclose(common.mocov3_momentum(100, 100), 1.0, rtol=1e-7)
  config = mocov3_cfg.get_config("tiny")
  config.optim.warmup_steps = 0
  config.optim.weight_decay = 0.1
  params = {"w": jnp.full((2, 2), 2.0), "b": jnp.ones((2,))}
  grads = {"w": jnp.ones((2, 2)), "b": jnp.full((2,), 0.5)}
  tx = common.make_optimizer(config, params)
  upd, _ = tx.update(grads, tx.init(params), params)
  lr = common.learning_rate(config)
  np.testing.assert_allclose(upd["b"], -lr * grads["b"], rtol=1e-6)  # no wd, no trust ratio
  g = grads["w"] + 0.1 * params["w"]
  ratio = 0.001 * float(jnp.linalg.norm(params["w"]) / jnp.linalg.norm(g))
  np.testing.assert_allclose(upd["w"], -lr * ratio * g, rtol=1e-5)


@pytest.fixture(scope="module")
def stage1_export(tmp_path_factory):
  """A stage-1 export in the trainer's format (random ResNet-10 w8 with non-trivial BN stats);
  test_vipro_stage2_from_real_mocov3_run uses a real tiny MoCo-v3 run instead."""
  from vipro_jax.models import get_model
  from vipro_jax.train.export import save_encoder

  model = get_model("resnet10", width=8)
  v = jax.jit(model.init)(jax.random.PRNGKey(7), jnp.zeros((1, 32, 32, 3)))
  v = {
    "params": v["params"],
    "batch_stats": jax.tree_util.tree_map(lambda a: a + 0.25, v["batch_stats"]),
  }
  d = str(tmp_path_factory.mktemp("stage1") / "encoder")
  save_encoder(d, "resnet10", {"width": 8, "zero_init_last_bn": False}, v, {"method": "mocov3"})
  return d


def test_vipro_stage2_from_real_mocov3_run(mocov3_run, mesh, tmp_path):
  _check_vipro_from(os.path.join(mocov3_run[0], "encoder"), mesh, tmp_path)


@pytest.mark.slow  # the same checks as from the real run above, from a random export
def test_vipro_stage2_from_stage1_and_loss_falls(stage1_export, mesh, tmp_path):
  _check_vipro_from(stage1_export, mesh, tmp_path)


def _check_vipro_from(stage1, mesh, tmp_path):
  config = vipro_cfg.get_config("tiny")
  config.log_every = 1
  config.num_steps = 60
  config.vipro.init_from = stage1
  batch = next(vipro.ViProMethod(config).make_data())
  state = vipro.ViProMethod(config).init(jax.random.PRNGKey(0), batch)
  _, exported, _ = load_exported_encoder(stage1)
  jax.tree_util.tree_map(
    np.testing.assert_array_equal, jax.device_get(state.params["backbone"]), exported["params"]
  )
  jax.tree_util.tree_map(
    np.testing.assert_array_equal,
    jax.device_get(state.batch_stats["backbone"]),
    exported["batch_stats"],
  )
  wd = str(tmp_path / "vipro")
  final = loop.train(vipro.ViProMethod, config, wd, mesh=mesh, progress=False)
  _assert_falls(wd)
  rows = read_metrics(wd)
  assert rows[-1]["loss_td"] < rows[0]["loss_td"] and rows[-1]["loss_vs"] < rows[0]["loss_vs"]
  assert final["order_acc"] > 1 / 3
  np.testing.assert_allclose(
    rows[-1]["loss"], rows[-1]["loss_vs"] + 0.33 * rows[-1]["loss_td"], rtol=1e-4
  )


def test_vipro_bad_checkpoint_and_bad_frames(stage1_export, mesh, tmp_path):
  stage1 = stage1_export
  config = vipro_cfg.get_config("tiny")
  config.vipro.init_from = stage1
  batch = next(vipro.ViProMethod(config).make_data())
  wrong = vipro_cfg.get_config("tiny")
  wrong.vipro.init_from = stage1
  wrong.model.arch = "resnet34"
  with pytest.raises(ValueError, match="holds a 'resnet10' encoder"):
    loop.train(vipro.ViProMethod, wrong, str(tmp_path / "w1"), mesh=mesh, progress=False)
  assert not os.path.exists(tmp_path / "w1" / "checkpoints" / "1")
  wrong.model.arch, wrong.model.width = "resnet10", 16
  with pytest.raises(ValueError, match="width=8"):
    vipro.ViProMethod(wrong).init(jax.random.PRNGKey(0), batch)
  missing = vipro_cfg.get_config("tiny")
  missing.vipro.init_from = str(tmp_path / "nothing_here")
  with pytest.raises(FileNotFoundError, match="init_from"):
    vipro.ViProMethod(missing).init(jax.random.PRNGKey(0), batch)
  n4 = vipro_cfg.get_config("tiny")
  n4.vipro.num_frames = 4
  with pytest.raises(ValueError, match=r"num_frames=4 .* N=3"):
    vipro.ViProMethod(n4).validate(batch)
  bad = dict(batch, order=batch["order"][:, ::-1] * 0)
  with pytest.raises(ValueError, match="permutations"):
    vipro.ViProMethod(config).validate(bad)
  bad = dict(batch, pseudo_label=batch["pseudo_label"] + 100)
  with pytest.raises(ValueError, match="num_classes"):
    vipro.ViProMethod(config).validate(bad)
  off = vipro_cfg.get_config("tiny")
  off.vipro.use_vs = off.vipro.use_td = False
  with pytest.raises(ValueError, match="both off"):
    vipro.ViProMethod(off).validate(batch)


def test_supervised_tiny_trains(mesh, tmp_path):
  config = sup_cfg.get_config("tiny")
  final = loop.train(supervised.SupervisedMethod, config, str(tmp_path), mesh=mesh, progress=False)
  _assert_falls(str(tmp_path), 0.8)
  assert final["accuracy"] > 1 / 6
  batch = next(supervised.SupervisedMethod(config).make_data())
  with pytest.raises(ValueError, match="'label'"):
    supervised.SupervisedMethod(config).validate(dict(batch, label=batch["label"] + 6))
  with pytest.raises(ValueError, match="dtype uint8"):
    supervised.SupervisedMethod(config).validate(
      dict(batch, image=batch["image"].astype(np.float32))
    )
  with pytest.raises(ValueError, match="4 dims"):
    supervised.SupervisedMethod(config).validate(dict(batch, image=batch["image"][0]))


def test_mae_tiny_trains(mesh, tmp_path):
  config = mae_cfg.get_config("tiny")
  loop.train(mae.MAEMethod, config, str(tmp_path), mesh=mesh, progress=False)
  _assert_falls(str(tmp_path))
  model, variables, meta = load_exported_encoder(os.path.join(tmp_path, "encoder"))
  assert meta["arch"] == "vit_tiny_patch16" and meta["model_kwargs"]["patch_size"] == 8
  assert meta["model_kwargs"]["depth"] == 3  # 3 of ViT-Tiny's 12 blocks
  assert sorted(k for k in variables["params"] if k.startswith("blocks_")) == [
    "blocks_0",
    "blocks_1",
    "blocks_2",
  ]
  assert model.apply(variables, jnp.zeros((1, 32, 32, 3))).shape == (1, 192)
  wrong = mae_cfg.get_config("tiny")
  wrong.model.arch = "resnet18"
  with pytest.raises(ValueError, match="ViT"):
    mae.MAEMethod(wrong).validate(next(mae.MAEMethod(config).make_data()))


def test_r3m_tiny_trains(mesh, tmp_path):
  config = r3m_cfg.get_config("tiny")
  loop.train(r3m.R3MMethod, config, str(tmp_path), mesh=mesh, progress=False)
  _assert_falls(str(tmp_path))
  batch = next(r3m.R3MMethod(config).make_data())
  with pytest.raises(ValueError, match="5"):
    r3m.R3MMethod(config).validate(dict(batch, frames=batch["frames"][:, :3]))
  with pytest.raises(ValueError, match="lang_dim"):
    r3m.R3MMethod(config).validate(dict(batch, lang=np.zeros((8, 7), np.float32)))


def test_bad_batches_fail_validation():
  mc = mocov3_cfg.get_config("tiny")
  b = next(mocov3.MoCoV3Method(mc).make_data())
  with pytest.raises(ValueError, match="missing key 'image'"):
    mocov3.MoCoV3Method(mc).validate({"frames": b["image"]})
  with pytest.raises(ValueError, match="dtype uint8"):
    mocov3.MoCoV3Method(mc).validate({"image": b["image"].astype(np.float32)})
  with pytest.raises(ValueError, match="RGB"):
    mocov3.MoCoV3Method(mc).validate({"image": b["image"][..., :1]})
  rc = r3m_cfg.get_config("tiny")
  rb = next(r3m.R3MMethod(rc).make_data())
  assert rb["frames"].shape[1] == 5
  r3m.R3MMethod(rc).validate(rb)
  with pytest.raises(ValueError, match="R3M needs 5"):
    r3m.R3MMethod(rc).validate(dict(rb, frames=rb["frames"][:, :3]))
  with pytest.raises(ValueError, match="lang_dim"):
    r3m.R3MMethod(rc).validate(dict(rb, lang=np.zeros((8, 7), np.float32)))
  ac = mae_cfg.get_config("tiny")
  ab = next(mae.MAEMethod(ac).make_data())
  mae.MAEMethod(ac).validate(ab)
  ac.model.arch = "resnet18"
  with pytest.raises(ValueError, match="ViT"):
    mae.MAEMethod(ac).validate(ab)


def test_paper_configs_follow_protocol():
  c = mocov3_cfg.get_config("paper")
  assert (c.batch_size, c.model.arch, c.mocov3.temperature, c.mocov3.momentum) == (
    4096,
    "resnet50",
    1.0,
    0.99,
  )
  assert (c.optim.name, c.optim.base_lr, c.optim.weight_decay) == ("lars", 0.6, 1e-6)
  assert (c.mocov3.proj_hidden, c.mocov3.dim, c.mocov3.pred_hidden) == (4096, 256, 4096)
  assert common.learning_rate(c) == pytest.approx(0.6 * 16)
  assert c.optim.warmup_steps * 10 == c.num_steps and c.model.zero_init_last_bn
  m = mae_cfg.get_config("paper")
  assert (m.mae.mask_ratio, m.mae.decoder_dim, m.mae.decoder_depth, m.mae.decoder_heads) == (
    0.75,
    512,
    8,
    16,
  )
  assert (m.optim.name, m.optim.b2, m.optim.weight_decay, m.optim.base_lr) == (
    "adamw",
    0.95,
    0.05,
    1.5e-4,
  )
  v = vipro_cfg.get_config("paper")
  assert (v.vipro.td_weight, v.vipro.num_frames, v.vipro.num_classes) == (0.33, 3, 1000)
  r = r3m_cfg.get_config("paper")
  assert (r.optim.name, r.optim.base_lr, r.r3m.l1_weight, r.r3m.l2_weight) == (
    "adam",
    1e-4,
    1e-5,
    1e-5,
  )
  assert common.learning_rate(r) == 1e-4
  for mod in (mocov3_cfg, mae_cfg, r3m_cfg, sup_cfg, vipro_cfg):
    with pytest.raises(ValueError, match="unknown variant"):
      mod.get_config("huge")


def _manifest(d, **counts):
  import json

  fmt = "vipro-imagefolder-v1" if "records_written" in counts else "vipro-egonet-v1"
  os.makedirs(d, exist_ok=True)
  with open(os.path.join(d, "manifest.json"), "w") as f:
    json.dump({"format": fmt, "counts": counts, "shards": []}, f)
  return str(d)


def test_paper_epochs_count_the_data_actually_built(tmp_path):
  ego = _manifest(tmp_path / "ego", clips_written=10_000, frames_written=30_000)
  c = mocov3_cfg.get_config("paper")
  c.data.data_dir = ego
  r = mocov3.MoCoV3Method.resolve_config(c)
  assert r.num_steps == 100 * (30_000 // 4096) and r.data.num_examples == 30_000
  assert r.optim.warmup_steps * 10 == r.num_steps and c.num_steps == 0  # input left as it was
  v = vipro_cfg.get_config("paper")
  v.data.data_dir = ego
  rv = vipro.ViProMethod.resolve_config(v)
  assert (rv.num_steps, rv.optim.warmup_steps) == (20 * (10_000 // 512), 10_000 // 512)
  m = mae_cfg.get_config("paper")
  m.data.data_dir = ego
  assert mae.MAEMethod.resolve_config(m).num_steps == 400 * (30_000 // 4096)
  s = sup_cfg.get_config("paper")
  s.data.data_dir = _manifest(tmp_path / "inet", records_written=1_281_167)
  rs = supervised.SupervisedMethod.resolve_config(s)
  assert (rs.num_steps, rs.optim.warmup_steps) == (90 * 1251, 5 * 1251)
  # Fixed-step variants are untouched; an epoch count needs records data.
  t = mocov3_cfg.get_config("tiny")
  assert mocov3.MoCoV3Method.resolve_config(t) is t
  c.data.source = "synthetic"
  with pytest.raises(ValueError, match="set config.num_steps"):
    mocov3.MoCoV3Method.resolve_config(c)
  c.data.source, c.data.data_dir = "records", _manifest(tmp_path / "few", frames_written=100)
  with pytest.raises(ValueError, match="less than one batch"):
    mocov3.MoCoV3Method.resolve_config(c)


def test_vipro_per_frame_labels_and_masks_are_validated():
  config = vipro_cfg.get_config("tiny")
  batch = next(vipro.ViProMethod(config).make_data())
  b, n = batch["order"].shape
  assert vipro_cfg.get_config("paper").vipro.per_frame_labels
  pf = vipro_cfg.get_config("tiny")
  pf.vipro.per_frame_labels = True
  with pytest.raises(ValueError, match="frame_pseudo_label"):
    vipro.ViProMethod(pf).validate(batch)  # per-clip labels only: say what is missing
  lab = np.repeat(batch["pseudo_label"][:, None], n, 1)
  good = dict(batch, frame_pseudo_label=lab, frame_pseudo_mask=np.ones((b, n), bool))
  vipro.ViProMethod(pf).validate(good)
  with pytest.raises(ValueError, match="negative label"):
    vipro.ViProMethod(pf).validate(dict(good, frame_pseudo_label=lab - 1 - lab.max()))
  with pytest.raises(ValueError, match="negative label"):
    vipro.ViProMethod(config).validate(dict(batch, pseudo_label=batch["pseudo_label"] * 0 - 1))
  with pytest.raises(ValueError, match="frame_pseudo_mask"):
    vipro.ViProMethod(pf).validate(dict(good, frame_pseudo_mask=np.ones((b,), bool)))
  with pytest.raises(ValueError, match="image_hw"):
    vipro.ViProMethod(config).validate(dict(batch, image_hw=np.full((b, 2), 1000, np.int32)))
  bad_head = vipro_cfg.get_config("tiny")
  bad_head.vipro.order_head = "pairs"
  with pytest.raises(ValueError, match="order_head"):
    vipro.ViProMethod(bad_head).validate(batch)
