"""Every entry point's contract with its user, from the command line: a bad input ends with a non-zero
exit and one short paragraph on stderr (no traceback, no usage text) and writes nothing; a Ctrl-C
ends with one message (where it stopped, what is kept, how to resume) and exit 130.

The bad-input runs are each entry point's cheapest mistakes, run side by side (each process pays
its own imports; most checks come before jax).
"""

import concurrent.futures
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from vipro_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# (module, arguments ({t}: the case's own empty directory, {f}: a plain file in it), what the
# message must say)
BAD_INPUTS = [
  (
    "experiments.train_ppo_mjx",
    [
      "--config=experiments/configs/ppo_mjx.py:tiny",
      "--config.task=drawer-close",
      "--workdir={t}/w",
    ],
    "unknown metaworld task 'drawer-close'",
  ),
  (
    "experiments.pretrain",
    ["--config=experiments/configs/mocov3.py:tiny", "--config.batch_size=0", "--workdir={t}/w"],
    "batch_size must be a positive int, got 0",
  ),
  (
    "experiments.pretrain",
    ["--config=experiments/configs/mocov3.py:tiny", "--workdir={f}"],
    "is not a directory",
  ),
  (
    "experiments.evaluate",
    [
      "--config=experiments/configs/eval_bc.py:tiny",
      "--config.bc.batch_size=0",
      "--encoder=scratch:resnet10",
      "--workdir={t}/w",
    ],
    "bc.batch_size must be a positive int, got 0",
  ),
  (
    "experiments.evaluate",
    [
      "--config=experiments/configs/eval_bc.py:tiny",
      "--encoder=torchvision:resnet999:{f}",
      "--workdir={t}/w",
    ],
    "unknown torchvision arch 'resnet999'",
  ),
  (
    "experiments.run_policy",
    ["--policy={f}", "--source=demos:{t}", "--max_steps=-1"],
    "--max_steps=-1",
  ),
  ("experiments.run_policy", ["--policy={t}/p.msgpack", "--source=demos:{t}"], "is not a file"),
  ("experiments.tables", ["--results={t}/none"], "is not a directory"),
  ("experiments.tables", ["--results={t}"], "no finished cell results"),
  ("experiments.quickstart", ["--stages=nope", "--workdir={t}/q"], "unknown stage(s) ['nope']"),
  (
    "experiments.extract_features",
    ["--encoder=scratch:resnet10", "--data={t}/none", "--output={t}/o.npz"],
    "is not a directory",
  ),
  (
    "experiments.pseudo_labels",
    ["--teacher=kmeans:4", "--data={t}/none", "--output={t}/o"],
    "is not a directory",
  ),
  ("data_prep.build_egonet", ["--ego4d_dir={t}/none", "--output_dir={t}/o"], "not a directory"),
  (
    "data_prep.build_imagefolder",
    ["--input_dir={t}/none", "--output_dir={t}/o"],
    "is not a directory",
  ),
  ("data_prep.export_rlds", ["--demos={t}/none", "--output_dir={t}/o"], "no demos"),
  ("data_prep.import_rlds", ["--builder_dir={t}/none", "--output_dir={t}/o"], "dataset_info.json"),
  (
    "data_prep.make_demos",
    ["--suite=metaworld", "--tasks=drawer-opn", "--output_dir={t}/o"],
    "drawer-opn",
  ),
  ("data_prep.make_demos", ["--num_demos=0", "--output_dir={t}/o"], "--num_demos=0"),
  ("data_prep.make_sim_videos", ["--output_dir={t}/o", "--tasks=reach-nope"], "reach-nope"),
  ("data_prep.verify", ["--dir={t}/none"], "none"),
]


def _env():
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  env.pop("PYTEST_CURRENT_TEST", None)
  return env


def _tree(d):
  return sorted(os.path.relpath(os.path.join(r, n), d) for r, ds, fs in os.walk(d) for n in ds + fs)


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory):
  cases = []
  for i, (module, args, _) in enumerate(BAD_INPUTS):
    t = tmp_path_factory.mktemp(f"case{i}")
    f = t / "plain.pth"
    f.write_text("not a checkpoint")
    cases.append((t, [a.format(t=t, f=f) for a in args], _tree(t), module))

  def run(case):
    t, args, _, module = case
    return subprocess.run(
      [sys.executable, "-m", module, *args],
      cwd=ROOT,
      env=_env(),
      capture_output=True,
      text=True,
      timeout=300,
    )

  # Threads only wait on the processes (each one imports its own packages).
  with concurrent.futures.ThreadPoolExecutor(4) as pool:
    results = list(pool.map(run, cases))
  return [(c[0], c[2], r) for c, r in zip(cases, results)]


@pytest.mark.parametrize(
  "i", range(len(BAD_INPUTS)), ids=[f"{m}-{i}" for i, (m, *_) in enumerate(BAD_INPUTS)]
)
def test_a_bad_input_fails_in_one_paragraph_and_writes_nothing(bad_runs, i):
  t, before, r = bad_runs[i]
  module, _, expected = BAD_INPUTS[i]
  err = r.stderr.strip()
  assert r.returncode not in (0, None), (module, r.stdout[-2000:], err[-2000:])
  assert expected in err, err[-3000:]
  assert "Traceback" not in err + r.stdout, err[-3000:]
  assert "\n\n" not in err and len(err.splitlines()) <= 3, err[-3000:]  # one short paragraph
  assert "USAGE" not in err and "Try --helpfull" not in err  # the cause, not the usage text
  assert _tree(t) == before, f"{module} wrote {set(_tree(t)) - set(before)}"


def test_a_plain_ctrl_c_is_one_message_with_the_command_to_run_again():
  script = textwrap.dedent("""
    import time
    from vipro_jax import cli
    def main(argv):
      print("ready", flush=True)
      time.sleep(60)
    cli.run(main)
  """)
  p = subprocess.Popen(
    [sys.executable, "-c", script, "--verbosity=0"],
    cwd=ROOT,
    env=_env(),
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  assert p.stdout.readline().strip() == "ready"
  p.send_signal(signal.SIGINT)
  out, err = p.communicate(timeout=60)
  assert p.returncode == cli.INTERRUPT_EXIT
  assert err.strip().count("\n") == 0 and "interrupted; run python -m" in err, err
  assert "Traceback" not in err


def test_deferred_sigint_delivers_after_the_block():
  done = []
  with pytest.raises(KeyboardInterrupt):
    with cli.deferred_sigint():
      os.kill(os.getpid(), signal.SIGINT)
      time.sleep(0.05)
      done.append(True)  # the block was not cut
  assert done and signal.getsignal(signal.SIGINT) is signal.default_int_handler
  with cli.deferred_sigint(reraise=False):
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)


def test_ctrl_c_during_the_first_compile_of_a_pretraining(tmp_path):
  wd = tmp_path / "w"
  p = subprocess.Popen(
    [
      sys.executable,
      "-m",
      "experiments.pretrain",
      "--config=experiments/configs/mocov3.py:tiny",
      f"--workdir={wd}",
      "--no_progress",
    ],
    cwd=ROOT,
    env=_env(),
    stderr=subprocess.PIPE,
    text=True,
  )
  line = p.stderr.readline()  # printed just before the loop starts (data, init, compile)
  assert "method mocov3" in line, line + p.stderr.read()[-3000:]
  time.sleep(1.0)
  p.send_signal(signal.SIGINT)
  err = p.stderr.read()
  p.wait(timeout=120)
  assert p.returncode == cli.INTERRUPT_EXIT, err[-3000:]
  assert "Traceback" not in err and "Fatal Python error" not in err, err[-3000:]
  assert "pretrain: interrupted after step 0 of 60; no checkpoint was written yet" in err
  # Nothing to resume from: the same command starts the run again.
  assert "to resume" not in err, err
  assert (
    "no checkpoint was written yet; to start again: python -m experiments.pretrain"
    f" --config=experiments/configs/mocov3.py:tiny --workdir={wd}" in err
  )
  assert len(err.strip().splitlines()) == 1, err


def test_the_pretraining_interrupt_line_says_resume_only_with_a_checkpoint(tmp_path):
  from vipro_jax.train import loop

  cmd = "python -m experiments.pretrain --workdir=W"
  none = loop.TrainInterrupted(0, 60, None, str(tmp_path))
  assert f"{none.message}; {none.what_to_run(cmd)}" == (
    f"interrupted after step 0 of 60; no checkpoint was written yet; to start again: {cmd}"
  )
  kept = loop.TrainInterrupted(12, 60, 10, str(tmp_path))
  assert f"{kept.message}; {kept.what_to_run(cmd)}" == (
    f"interrupted after step 12 of 60; checkpoint step 10 in {tmp_path / 'checkpoints'} is kept;"
    f" to resume: {cmd}"
  )


@pytest.mark.slow
def test_ctrl_c_during_a_checkpoint_write_keeps_it_and_prints_one_line(tmp_path):
  # Minutes on a CPU (the tiny run's compile); the default suite interrupts during the compile.
  wd = tmp_path / "w"
  p = subprocess.Popen(
    [
      sys.executable,
      "-m",
      "experiments.pretrain",
      "--config=experiments/configs/mocov3.py:tiny",
      f"--workdir={wd}",
      "--no_progress",
      "--config.checkpoint_every=10",
    ],
    cwd=ROOT,
    env=_env(),
    stderr=subprocess.PIPE,
    text=True,
  )
  metrics = wd / "metrics.jsonl"
  deadline = time.time() + 1200
  while not (metrics.exists() and '"step": 10' in metrics.read_text()):
    assert p.poll() is None and time.time() < deadline, p.stderr.read()[-3000:]
    time.sleep(0.05)
  p.send_signal(signal.SIGINT)  # step 10 is logged, then checkpointed: the write is under way
  err = p.stderr.read()
  p.wait(timeout=300)
  assert p.returncode == cli.INTERRUPT_EXIT, err[-3000:]
  lines = err.strip().splitlines()
  assert len(lines) == 2 and lines[0].startswith("method mocov3"), err[-3000:]
  assert "checkpoint step 10 in" in lines[1] and "is kept; to resume:" in lines[1]
  assert sorted(os.listdir(wd / "checkpoints")) == ["10"]
