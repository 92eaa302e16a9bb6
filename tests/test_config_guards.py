"""A run never silently mixes with another, and no setting is silently ignored.

- Resume under a changed config: stops naming the keys; ``allow`` lets the safe ones through and
  the change is logged beside the run with the old config kept.
- Keys set on the command line that the run does not read (pretrain: recorded reads; evaluate:
  the sweep's declared reads) and input paths that do not exist are errors.
- A sweep whose cell settings changed under a finished result: error naming the cell and keys,
  or recompute with the old result kept.
"""

import json
import os
import re
import subprocess
import sys

import ml_collections
import numpy as np
import pytest

from experiments.configs import eval_bc, eval_ppo
from experiments.configs import mocov3 as mocov3_cfg
from vipro_jax import config_guard, protocol
from vipro_jax.evaluation import sweep
from vipro_jax.train import loop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ----------------------------------------------------------------------------- pure guard logic
def _cfg(**kw):
  c = ml_collections.ConfigDict(
    dict(seed=0, batch_size=16, num_steps=10, log_every=2, data=dict(source="synthetic", dir=""))
  )
  c.update(kw)
  return c


def test_flatten_and_diff_name_nested_keys():
  a, b = _cfg(), _cfg(batch_size=8)
  b.data.dir = "/x"
  assert config_guard.flatten(a)["data.source"] == "synthetic"
  assert config_guard.config_diff(a, b) == {"batch_size": (16, 8), "data.dir": ("", "/x")}
  c = _cfg()
  c.extra = 1  # a key only one side has
  assert config_guard.config_diff(a, c) == {"extra": (config_guard.MISSING, 1)}
  # Tuples and lists are the same JSON value (a config round-tripped through config.json).
  t, lst = _cfg(), _cfg()
  t.crop = (0.2, 1.0)
  lst.crop = [0.2, 1.0]
  assert config_guard.config_diff(t, lst) == {}


def test_check_resume_refuses_names_allows_and_records(tmp_path):
  wd = str(tmp_path)
  assert config_guard.check_resume(_cfg(), wd) == {}  # no saved config: a fresh run
  loop.save_config(_cfg(), wd)
  assert config_guard.check_resume(_cfg(), wd, resume_step=4) == {}
  changed = _cfg(batch_size=8, num_steps=20)
  with pytest.raises(config_guard.ConfigMismatchError) as e:
    config_guard.check_resume(changed, wd, resume_step=4)
  msg = str(e.value)
  assert "batch_size: 16 -> 8" in msg and "num_steps: 10 -> 20" in msg
  # Allowing num_steps does not let batch_size through; batch_size cannot be allowed at all.
  with pytest.raises(config_guard.ConfigMismatchError, match="batch_size: 16 -> 8"):
    config_guard.check_resume(changed, wd, allow=["num_steps"], resume_step=4)
  with pytest.raises(config_guard.ConfigMismatchError, match="batch_size cannot change"):
    config_guard.check_resume(changed, wd, allow="num_steps,batch_size", resume_step=4)
  with pytest.raises(config_guard.ConfigMismatchError, match="below the step 4"):
    config_guard.check_resume(_cfg(num_steps=3), wd, allow="num_steps", resume_step=4)
  assert config_guard.read_changes(wd) == []  # nothing recorded by refused resumes
  diff = config_guard.check_resume(
    _cfg(num_steps=20, log_every=5), wd, allow="num_steps,log_every", resume_step=4
  )
  assert diff == {"log_every": (2, 5), "num_steps": (10, 20)}
  (line,) = config_guard.read_changes(wd)
  assert line["step"] == 4 and line["changes"]["num_steps"] == {"old": 10, "new": 20}
  (old,) = os.listdir(tmp_path / "config_history")
  assert json.load(open(tmp_path / "config_history" / old))["num_steps"] == 10


def test_read_recorder_records_what_is_read():
  c = _cfg()
  r = config_guard.ReadRecorder(c)
  assert r.batch_size == 16 and r.data.source == "synthetic" and r.get("missing", 3) == 3
  assert "data" in r and "log_every" in r  # membership is not a read
  r.to_json_best_effort()  # nor is the JSON form (config.json)
  assert r.reads == {"batch_size", "data.source", "missing"}
  assert config_guard.unread(["data.dir", "batch_size", "log_every"], r.reads) == [
    "data.dir",
    "log_every",
  ]
  dict(r.data)
  assert "data.dir" in r.reads
  with pytest.raises(TypeError, match="read-only"):
    r.batch_size = 3


def test_mocov3_reads_depend_on_the_chosen_data_source_and_optimizer(tmp_path):
  """The recorded reads of the real MoCo-v3 setup (the method's build, data, checks, init)."""
  cfg = mocov3_cfg.get_config("tiny")
  over = ["data.data_dir", "optim.b1", "optim.trust_coefficient", "mocov3.temperature", "seed"]
  with pytest.raises(loop.ConfigError) as e:
    loop.train(
      __import__("vipro_jax.methods.mocov3", fromlist=["x"]).MoCoV3Method,
      cfg,
      str(tmp_path / "w"),
      progress=False,
      overrides=over,
    )
  msg = str(e.value)
  assert "--config.data.data_dir, --config.optim.b1 set on the command line" in msg
  assert "data.source='synthetic'" in msg and "optim.name='lars'" in msg
  assert "trust_coefficient" not in msg and "temperature" not in msg


def test_pretrain_cli_passes_its_overrides_to_the_guards(tmp_path):
  """The command line's --config.* keys reach the trainer's checks (here: a missing input path,
  refused before any model is built)."""
  r = subprocess.run(
    [
      sys.executable,
      "-m",
      "experiments.pretrain",
      "--config=experiments/configs/mocov3.py:tiny",
      f"--workdir={tmp_path / 'w'}",
      "--config.data.data_dir=/nonexistent/egonet",
    ],
    cwd=ROOT,
    env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"),
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert r.returncode != 0
  assert "config.data.data_dir='/nonexistent/egonet' does not exist" in r.stderr
  assert not os.path.exists(tmp_path / "w")


def test_check_paths(tmp_path):
  config_guard.check_paths({"a": str(tmp_path), "b": ""}, ["a", "b", "c"])
  with pytest.raises(config_guard.ConfigError, match="config.a='/no/such' does not exist"):
    config_guard.check_paths({"a": "/no/such"}, ["a"])


# ------------------------------------------------------------------------------------ evaluation
def test_sweep_reads_depend_on_encoders_and_schedule(tmp_path):
  bc = eval_bc.get_config("tiny")
  state = [("state", "state")]
  scratch = [("s", "scratch:resnet18")]
  with pytest.raises(config_guard.ConfigError, match="--config.encoder_seed, --config.image_size"):
    sweep.check_overrides(bc, state, ["encoder_seed", "image_size", "bc.num_steps", "demos"])
  with pytest.raises(config_guard.ConfigError, match="--config.variant"):
    sweep.check_overrides(bc, scratch, ["variant"])
  sweep.check_overrides(bc, scratch, ["encoder_seed", "image_size", "feature_cache_dir"])
  with pytest.raises(config_guard.ConfigError, match="allow_torchscript"):
    sweep.check_overrides(bc, scratch, ["allow_torchscript"])
  with pytest.raises(config_guard.ConfigError, match="use_state"):
    sweep.check_overrides(bc, scratch, ["use_state"], explicit_encoders=True)
  sweep.check_overrides(bc, state, ["use_state"], explicit_encoders=False)
  bc.demo_dir = str(tmp_path / "nothing")
  with pytest.raises(config_guard.ConfigError, match="demo_dir=.*does not exist"):
    sweep.check_overrides(bc, state, ["demo_dir"])
  ppo = eval_ppo.get_config("tiny")  # schedule "cos": the adaptive-KL keys are not read
  with pytest.raises(config_guard.ConfigError, match=r"--config.ppo.desired_kl.*schedule='cos'"):
    sweep.check_overrides(ppo, scratch, ["ppo.desired_kl", "ppo.learning_rate"])
  ppo.ppo.schedule = "adaptive"
  sweep.check_overrides(ppo, scratch, ["ppo.desired_kl", "ppo.episodes_per_iteration"])
  with pytest.raises(config_guard.ConfigError, match="demo_dir"):
    sweep.check_overrides(ppo, state, ["demo_dir"])  # PPO on the state reads no demos
  # Every BC key of the config is one the BC cell reads.
  bc_keys = {k for k in config_guard.flatten(bc) if k.startswith("bc.")}
  assert bc_keys <= sweep.config_reads(bc, scratch)


def test_only_suites_and_tasks_must_match():
  c = eval_bc.get_config("tiny")
  c.only_tasks = "drawer-opn"
  with pytest.raises(ValueError, match=r"only_tasks: \['drawer-opn'\]"):
    sweep.resolve_suites(c)
  c.only_tasks, c.only_suites = "", "kitchn"
  with pytest.raises(ValueError, match=r"only_suites: \['kitchn'\]"):
    sweep.resolve_suites(c)


def _fake_runner(cells, bundle, config, cache):
  return [
    {
      "cell": c.to_dict(),
      "cell_id": c.cell_id,
      "method": c.method,
      "best_success": float(config.bc.num_steps) / 1e5,
      "success_curve": [0.0],
    }
    for c in cells
  ]


def test_sweep_refuses_changed_cell_settings_or_recomputes(tmp_path):
  c = eval_bc.get_config("tiny")
  encs = [("vipro", "state")]
  wd = str(tmp_path / "w")
  kw = dict(group_runner=_fake_runner, progress=False, validate=False)
  assert sweep.run_sweep(c, encs, wd, **kw)["ran"] == 4
  first = protocol.load_results(wd)
  assert first[0]["settings"]["bc.num_steps"] == 400 and first[0]["settings"]["encoder_spec"]
  # Keys that only choose cells (here: fewer seeds) or speed do not count as a change.
  fewer = eval_bc.get_config("tiny")
  fewer.seeds = (100,)
  fewer.eval.workers = "processes"
  assert sweep.run_sweep(fewer, encs, wd, **kw) == {"total": 2, "skipped": 2, "ran": 0}
  changed = eval_bc.get_config("tiny")
  changed.bc.num_steps = 600
  with pytest.raises(sweep.CellSettingsError) as e:
    sweep.run_sweep(changed, encs, wd, **kw)
  msg = str(e.value)
  assert "4 finished cell(s)" in msg and "bc/vipro/kitchen/knob1_on" in msg
  assert "bc.num_steps: 400 -> 600" in msg and "--recompute_changed" in msg
  with pytest.raises(sweep.CellSettingsError, match="encoder_spec"):
    sweep.run_sweep(c, [("vipro", "scratch:resnet18")], wd, **kw)
  assert sweep.run_sweep(changed, encs, wd, recompute_changed=True, **kw)["ran"] == 4
  again = protocol.load_results(wd)
  assert len(again) == 4 and all(r["settings"]["bc.num_steps"] == 600 for r in again)
  np.testing.assert_allclose([r["best_success"] for r in again], 0.006)
  kept = [p for p in os.popen(f"find {wd} -name '*.replaced'").read().split() if p]
  assert len(kept) == 4


@pytest.mark.parametrize(
  "key, value, match",
  [
    ("bc.batch_size", 0, "bc.batch_size must be a positive int, got 0"),
    ("bc.num_steps", -5, "bc.num_steps must be a positive int"),
    ("eval.num_episodes", 0, "eval.num_episodes must be a positive int"),
    ("eval.max_steps", -1, "eval.max_steps must be an int >= 0"),
    ("seeds", (), "seeds is empty"),
  ],
)
def test_sweep_refuses_numbers_that_cannot_work_before_writing(tmp_path, key, value, match):
  c = eval_bc.get_config("tiny")
  sec, _, name = key.rpartition(".")
  (c[sec] if sec else c)[name] = value
  wd = tmp_path / "w"
  with pytest.raises(config_guard.ConfigError, match=re.escape(match)):
    sweep.run_sweep(c, [("s", "state")], str(wd), group_runner=_fake_runner, progress=False)
  assert not wd.exists()


def test_missing_demos_name_the_make_demos_command_and_nothing_is_written(tmp_path):
  c = eval_bc.get_config("tiny")
  c.demo_dir = str(tmp_path / "demos")
  wd = tmp_path / "w"
  with pytest.raises(ValueError) as e:
    sweep.run_sweep(c, [("s", "scratch:resnet10")], str(wd), progress=False)
  msg = str(e.value)
  assert (
    "python -m data_prep.make_demos --suite=metaworld --tasks=drawer-open --cameras=top_cap2 "
    f"--num_demos=5 --output_dir={c.demo_dir} --image_size=64" in msg
  )
  assert "--suite=kitchen --tasks=knob1_on --cameras=left_cap2 --num_demos=5" in msg
  assert not wd.exists()


def test_the_end_of_run_table_has_one_row_per_setting_with_its_interval(tmp_path):
  c = eval_bc.get_config("tiny")
  wd = str(tmp_path / "w")
  sweep.run_sweep(
    c, [("s", "state")], wd, group_runner=_fake_runner, progress=False, validate=False
  )
  groups = sweep.plan(c, [("s", "state")])
  table = sweep.cells_table(sweep.finished(wd, groups)).splitlines()
  assert len(table) == 2  # two tasks x one camera x one demo count, 2 seeds each
  (mw,) = [row for row in table if "s metaworld drawer-open top_cap2 demos=5" in row]
  assert re.search(r"success 0\.004 \[0\.\d+, 0\.\d+\]  \(2 seeds\)", mw), table


def test_ctrl_c_mid_sweep_names_the_finished_cells_kept(tmp_path):
  c = eval_bc.get_config("tiny")
  encs = [("s", "state")]
  calls = []

  def runner(cells, bundle, config, cache):
    calls.append(1)
    if len(calls) == 2:
      raise KeyboardInterrupt
    return _fake_runner(cells, bundle, config, cache)

  wd = str(tmp_path / "w")
  with pytest.raises(KeyboardInterrupt):
    sweep.run_sweep(c, encs, wd, group_runner=runner, progress=False, validate=False)
  msg = sweep.interrupted_message(wd, sweep.plan(c, encs), "python -m experiments.evaluate ARGS")
  assert "2 of this shard's 4 cells are finished and kept in" in msg
  assert msg.endswith("to resume: python -m experiments.evaluate ARGS")
