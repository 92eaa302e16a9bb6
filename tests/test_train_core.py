"""Trainer core: exact resume, sharded == unsharded, NaN stop with the last good checkpoint,
config validation, metrics/config/encoder files, no resume under a changed config, no unread
override."""

import json
import os

import jax
import numpy as np
import pytest

from tests import toy_method
from vipro_jax import config_guard, results
from vipro_jax.train import loop, sharding
from vipro_jax.train.checkpoint import Checkpointer
from vipro_jax.train.export import load_exported_encoder
from vipro_jax.train.metrics import read_metrics


def _params(workdir):
  model, variables, meta = load_exported_encoder(os.path.join(workdir, "encoder"))
  return variables, meta


def _flat(tree):
  return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
  wd = str(tmp_path_factory.mktemp("straight"))
  final = loop.train(toy_method.Toy, toy_method.get_config(), wd, progress=False)
  return wd, final


def test_run_writes_config_metrics_checkpoints_and_encoder(straight_run):
  wd, final = straight_run
  assert final["step"] == 6 and np.isfinite(final["loss"])
  cfg = json.load(open(os.path.join(wd, "config.json")))
  assert cfg["batch_size"] == 16 and cfg["method"] == "toy"
  rows = read_metrics(wd)
  assert [r["step"] for r in rows] == [2, 4, 6]
  assert Checkpointer(os.path.join(wd, "checkpoints")).all_steps() == [4, 6]  # keep_checkpoints=2
  variables, meta = _params(wd)
  assert (
    meta["arch"] == "resnet18" and meta["num_features"] == 64 and "fc" not in variables["params"]
  )
  assert os.path.isdir(os.path.join(wd, "tb"))


def test_resume_is_exact(tmp_path, straight_run):
  wd = str(tmp_path / "resumed")
  cfg = toy_method.get_config()
  first = loop.train(toy_method.Toy, cfg, wd, progress=False, stop_after=3)
  assert first["step"] == 3 and not os.path.exists(os.path.join(wd, "encoder"))
  loop.train(toy_method.Toy, cfg, wd, progress=False)
  a, _ = _params(straight_run[0])
  b, _ = _params(wd)
  np.testing.assert_array_equal(_flat(a), _flat(b))


def test_sharded_step_matches_single_device():
  assert jax.device_count() == 8, "conftest forces 8 CPU devices"
  cfg = toy_method.get_config()
  method = toy_method.Toy(cfg)
  batch = next(method.make_data())
  results = []
  for devices in (jax.devices()[:1], jax.devices()):
    mesh = sharding.make_mesh(devices)
    state = loop.init_state(method, cfg, batch, mesh)
    step = loop.make_train_step(method, mesh)
    for _ in range(2):
      state, metrics, _ = step(state, sharding.shard_batch(batch, mesh))
    results.append(
      (jax.device_get(state.params), jax.device_get(state.batch_stats), float(metrics["loss"]))
    )
  (p1, s1, l1), (p8, s8, l8) = results
  np.testing.assert_allclose(l1, l8, rtol=1e-5)
  np.testing.assert_allclose(_flat(p1), _flat(p8), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(_flat(s1), _flat(s8), rtol=1e-5, atol=1e-5)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
  cfg = toy_method.get_config()
  cfg.nan_at_step = 3  # steps 0..2 are fine; step index 3 (the 4th) is NaN
  wd = str(tmp_path / "nan")
  with pytest.raises(loop.NonFiniteLossError, match="step 4") as e:
    loop.train(toy_method.Toy, cfg, wd, progress=False)
  assert "loss" in str(e.value)
  assert Checkpointer(os.path.join(wd, "checkpoints")).latest_step() == 2


@pytest.mark.parametrize(
  "key,value,match",
  [("batch_size", 12, "divisible"), ("num_steps", 0, "num_steps"), ("log_every", -1, "log_every")],
)
def test_bad_config_stops_before_work(tmp_path, key, value, match):
  cfg = toy_method.get_config()
  cfg[key] = value
  with pytest.raises(loop.ConfigError, match=match):
    loop.train(toy_method.Toy, cfg, str(tmp_path / "bad"), progress=False)
  assert not os.path.exists(tmp_path / "bad" / "checkpoints")


def test_trainer_refuses_a_changed_config_and_logs_an_allowed_one(tmp_path):
  wd = str(tmp_path / "run")
  cfg = toy_method.get_config()
  loop.train(toy_method.Toy, cfg, wd, progress=False, stop_after=2)
  changed = toy_method.get_config()
  changed.log_every = 3
  changed.lr = 0.1
  with pytest.raises(loop.ConfigMismatchError, match=r"lr: 0\.05 -> 0\.1.*log_every: 2 -> 3"):
    loop.train(toy_method.Toy, changed, wd, progress=False, allow_config_change=["log_every"])
  assert json.load(open(os.path.join(wd, "config.json")))["log_every"] == 2  # untouched
  changed.lr = 0.05
  final = loop.train(toy_method.Toy, changed, wd, progress=False, allow_config_change=["log_every"])
  assert final["step"] == 6
  assert json.load(open(os.path.join(wd, "config.json")))["log_every"] == 3
  (line,) = config_guard.read_changes(wd)
  assert line["step"] == 2 and line["changes"] == {"log_every": {"old": 2, "new": 3}}
  assert [r["step"] for r in read_metrics(wd)] == [2, 3, 6]
  assert Checkpointer(os.path.join(wd, "checkpoints")).latest_step() == 6


def test_trainer_refuses_overrides_it_does_not_read(tmp_path):
  cfg = toy_method.get_config()
  cfg.unused_knob = 3  # a key nothing in the toy method reads
  wd = str(tmp_path / "w")
  with pytest.raises(loop.ConfigError) as e:
    loop.train(toy_method.Toy, cfg, wd, progress=False, overrides=["unused_knob", "lr", "seed"])
  msg = str(e.value)
  assert "--config.unused_knob" in msg and "--config.lr" not in msg and "--config.seed" not in msg
  assert not os.path.exists(os.path.join(wd, "config.json"))  # stopped before any work


def test_resume_drops_metric_rows_past_the_checkpoint(tmp_path):
  with open(tmp_path / "metrics.jsonl", "w") as f:
    for s in range(1, 7):
      f.write(json.dumps({"step": s, "loss": 1.0 / s}) + "\n")
  assert loop.drop_metrics_after(str(tmp_path), 3) == 3
  assert [r["step"] for r in read_metrics(str(tmp_path))] == [1, 2, 3]
  assert loop.drop_metrics_after(str(tmp_path), 3) == 0
  assert loop.drop_metrics_after(str(tmp_path / "none"), 0) == 0


def test_rerun_of_a_finished_run_keeps_its_final_metrics(straight_run):
  wd, final = straight_run
  again = loop.train(toy_method.Toy, toy_method.get_config(), wd, progress=False)
  on_disk = json.load(open(os.path.join(wd, "final_metrics.json")))
  assert on_disk.pop("schema") == results.SCHEMA and on_disk.pop("kind") == "pretrain"
  assert again == on_disk == final
  assert again["step"] == 6 and again["loss"] == final["loss"]  # not just {"step": 6}


def test_images_per_sec_counts_from_after_the_first_compile(tmp_path, monkeypatch):
  import types

  # A clock that moves only inside steps: the first one (the compile) takes 100 s, the others 1 s.
  clock = [0.0]
  monkeypatch.setattr(loop, "time", types.SimpleNamespace(time=lambda: clock[0]))
  real = loop.make_train_step

  def timed_steps(method, mesh):
    fn = real(method, mesh)

    def step(state, batch):
      clock[0] += 100.0 if clock[0] == 0 else 1.0
      return fn(state, batch)

    return step

  monkeypatch.setattr(loop, "make_train_step", timed_steps)
  final = loop.train(toy_method.Toy, toy_method.get_config(), str(tmp_path / "w"), progress=False)
  # Steps 2-6 (5 x 16 images) in 5 s; counted from the start it would be 96 / 105 s.
  assert final["images_per_sec"] == pytest.approx(16.0)


def test_ctrl_c_mid_run_names_the_step_and_the_kept_checkpoint(tmp_path):
  import signal

  class Interrupted(toy_method.Toy):
    def make_data(self, **kw):
      for i, b in enumerate(super().make_data(**kw)):
        if i == 4:
          raise KeyboardInterrupt
        yield b

  wd = str(tmp_path / "w")
  with pytest.raises(loop.TrainInterrupted) as e:
    loop.train(Interrupted, toy_method.get_config(), wd, progress=False)
  assert (e.value.step, e.value.checkpoint_step) == (4, 4)
  assert isinstance(e.value, KeyboardInterrupt)
  assert "after step 4 of 6" in e.value.message and "checkpoint step 4" in e.value.message
  assert Checkpointer(os.path.join(wd, "checkpoints")).all_steps() == [2, 4]
  assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_tensorboard_is_installed_and_reads_the_runs_events(straight_run):
  # `make install` installs the viz extra: the README's `tensorboard --logdir=WORKDIR/tb` works.
  from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

  wd, final = straight_run
  acc = EventAccumulator(os.path.join(wd, "tb"))
  acc.Reload()
  loss = acc.Scalars("loss")
  assert [e.step for e in loss] == [2, 4, 6]
  assert loss[-1].value == pytest.approx(final["loss"], rel=1e-6)
