"""The quick-start's stage runner: order, reuse of finished stages, failure that keeps earlier work.

The stages themselves are the project's entry points, each tested at small size in its own test
file (make_sim_videos, build_egonet/verify, pretrain tiny, pseudo_labels, vipro stage 2,
make_demos, evaluate, tables); here they are replaced by tiny commands.
"""

import os
import sys

import pytest

from experiments import quickstart as qs


def _stage(name, code):
  return qs.Stage(
    name, f"stage {name}", lambda w, code=code: [[sys.executable, "-c", code.format(w=w)]]
  )


def test_stages_run_in_order_and_are_reused(tmp_path, capsys):
  root = str(tmp_path)
  a = _stage("a", "open(r'{w}/a.txt', 'w').write('1'); print('made a')")
  b = _stage(
    "b", "import os; assert os.path.exists(r'{w}/a.txt'); open(r'{w}/b.txt', 'w').write('2')"
  )
  assert qs.run_stage(a, root, 1, 2) >= 0 and qs.run_stage(b, root, 2, 2) >= 0
  out = capsys.readouterr().out
  assert "made a" in out and "[2/2] stage b: done in" in out
  assert os.path.exists(tmp_path / ".a.done") and os.path.exists(tmp_path / ".b.done")
  os.remove(tmp_path / "a.txt")
  qs.run_stage(a, root, 1, 2)  # finished: not run again
  assert "done earlier" in capsys.readouterr().out and not os.path.exists(tmp_path / "a.txt")
  assert "made a" in open(tmp_path / "logs" / "a.log").read()


def test_failing_stage_keeps_earlier_ones_and_says_how_to_continue(tmp_path, capsys):
  root = str(tmp_path)
  qs.run_stage(_stage("a", "print('ok')"), root, 1, 2)
  with pytest.raises(SystemExit) as e:
    qs.run_stage(_stage("b", "import sys; print('disk full'); sys.exit(3)"), root, 2, 2)
  assert e.value.code == 3
  out = capsys.readouterr().out
  assert "FAILED (exit 3)" in out and "disk full" in out and "re-run" in out and "--fresh" in out
  assert os.path.exists(tmp_path / ".a.done") and not os.path.exists(tmp_path / ".b.done")


def test_progress_bars_collapse_to_their_last_state_off_a_terminal(tmp_path, capsys):
  code = "import sys; [sys.stdout.write(f'\\rbar {{i}}/3') for i in range(4)]; print(); print('I1213 12:00:00.1 x.py] chatter'); print('end')"
  qs.run_stage(_stage("p", code), str(tmp_path), 1, 1)
  out = capsys.readouterr().out
  assert "bar 3/3" in out and "bar 1/3" not in out and "chatter" not in out and "end" in out
  assert "chatter" in open(tmp_path / "logs" / "p.log").read()


def test_verbosity_reaches_the_stages_and_brings_their_info_lines_back(tmp_path, capsys):
  code = "import sys; print('I1213 12:00:00.1 x.py] chatter', sys.argv[1:])"
  qs.run_stage(_stage("q", code), str(tmp_path), 1, 1, verbosity=1)
  assert "chatter ['--verbosity=1']" in capsys.readouterr().out


def test_every_stage_has_commands_naming_real_modules(tmp_path):
  import importlib.util

  names = [s.name for s in qs.stages()]
  assert names == ["corpus", "egonet", "mocov3", "labels", "vipro", "demos", "eval", "tables"]
  for s in qs.stages():
    for cmd in s.commands(str(tmp_path)):
      assert cmd[1] == "-m" and importlib.util.find_spec(cmd[2]) is not None, cmd


def test_eval_stage_uses_50_episodes_one_process_per_suite(tmp_path):
  from experiments.configs import eval_bc
  from vipro_jax.evaluation import sweep

  c = eval_bc.get_config("quickstart")
  assert c.eval.num_episodes >= 50 and c.bc.num_steps % c.bc.eval_every == 0
  st = {s.name: s for s in qs.stages()}
  w = str(tmp_path)
  for cmd in st["demos"].commands(w):  # demos rendered at the evaluation's size
    assert f"--image_size={c.image_size}" in cmd and "--num_demos=5" in cmd
  cmds = st["eval"].commands(w)
  assert sorted(x.split("=", 1)[1] for cmd in cmds for x in cmd if "only_suites" in x) == sorted(
    c.suites.keys()
  )
  for cmd in cmds:
    extra = [x.split("=", 1)[1] for x in cmd if x.startswith("--config.encoders=")][0]
    labels = ["scratch"] + [lab for lab, _ in sweep._pairs(extra, "encoders")]
    assert labels == ["scratch", "mocov3", "vipro"]
    assert "--encoder=scratch:resnet10:width=16,image_size=48" in cmd
  note = qs.scale_note()
  assert f"{c.eval.num_episodes} episodes" in note and "Wilson" in note


def test_stage_markers_keep_wall_and_cpu_time(tmp_path):
  import json

  busy = "import time; t = time.process_time(); exec('while time.process_time() - t < 0.3: pass')"
  qs.run_stage(_stage("busy", busy), str(tmp_path), 1, 1)
  m = json.load(open(tmp_path / ".busy.done"))
  assert m["cpu_seconds"] >= 0.3 and m["seconds"] >= 0.3
  lines = qs.stage_summary(str(tmp_path), ["busy", "never"]).splitlines()
  assert len(lines) == 1 and "busy" in lines[0] and "wall" in lines[0] and "CPU" in lines[0]
