"""The offline end-to-end quick-start (what ``make demo`` runs): the whole Vi-PRoM pipeline at toy
scale on a 2-core CPU, one stage after another, each with its own progress bar and result line.

    python -m experiments.quickstart [--workdir=runs/quickstart] [--fresh] [--stages=all|a,b,...]
        [--verbosity=1]

Stages (``stages()``: each is one or more entry-point commands): corpus (MetaWorld episodes filmed
by a moving head-like camera, Ego4D layout), egonet (the real builder + verify), mocov3 (stage 1),
labels (k-means over the stage-1 features, the documented stand-in for the ImageNet teacher),
vipro (stage 2), demos, eval (BC on frozen features, 50 episodes per cell), tables (Table IV +
Fig. 5). Each stage marks itself done (``.<stage>.done``) only on success; a re-run reuses finished
stages, ``--fresh`` starts over, and a failing stage keeps the earlier ones and says how to go on.
"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Callable

from absl import flags

_WORKDIR = flags.DEFINE_string("workdir", "runs/quickstart", "Where everything goes.")
_FRESH = flags.DEFINE_bool("fresh", False, "Delete --workdir and start over.")
_STAGES = flags.DEFINE_list("stages", ["all"], "Stages to run (default all, in order).")
_MIN_FREE_GB = flags.DEFINE_float(
  "min_free_gb", 2.0, "Refuse to start with less free disk than this."
)

PY = sys.executable
_ABSL_INFO = re.compile(r"^\s*I\d{4} \d\d:\d\d:\d\d")


@dataclass
class Stage:
  name: str
  title: str
  commands: Callable[[str], list[list[str]]]  # workdir -> commands


def _stage_dir(root, name):
  return os.path.join(root, name)


def stages() -> list[Stage]:
  """The quick-start's stages, in run order.

  Returns:
    corpus, egonet, mocov3, labels, vipro, demos, eval and tables, each a `Stage` whose
    ``commands(workdir)`` gives the entry-point command lines it runs.
  """

  def corpus(w):
    return [
      [
        PY,
        "-m",
        "data_prep.make_sim_videos",
        f"--output_dir={w}/corpus",
        "--num_videos=6",
        "--seconds=8",
        "--size=112",
      ]
    ]

  def egonet(w):
    return [
      [
        PY,
        "-m",
        "data_prep.build_egonet",
        f"--ego4d_dir={w}/corpus",
        f"--output_dir={w}/egonet",
        "--short_side=80",
        "--shard_size=64",
        "--noembed_narrations",
      ],
      [PY, "-m", "data_prep.verify", f"--dir={w}/egonet"],
    ]

  def mocov3(w):
    return [
      [
        PY,
        "-m",
        "experiments.pretrain",
        "--config=experiments/configs/mocov3.py:quickstart",
        f"--config.data.data_dir={w}/egonet",
        f"--workdir={w}/mocov3",
      ]
    ]

  def labels(w):
    return [
      [
        PY,
        "-m",
        "experiments.pseudo_labels",
        "--teacher=kmeans:16",
        f"--kmeans_encoder=vipro:{w}/mocov3/encoder",
        f"--data={w}/egonet",
        f"--output={w}/labels",
      ]
    ]

  def vipro(w):
    return [
      [
        PY,
        "-m",
        "experiments.pretrain",
        "--config=experiments/configs/vipro.py:quickstart",
        f"--config.data.data_dir={w}/egonet",
        f"--config.data.pseudo_labels={w}/labels",
        f"--config.vipro.init_from={w}/mocov3/encoder",
        f"--workdir={w}/vipro",
      ]
    ]

  def demos(w):
    # All 5 attempts in one batch (no second round); MetaWorld renders in worker processes
    # (its expert needs only the observation; the kitchen expert reads the true state in-process).
    # The tasks, cameras and render size are the evaluation config's: the demos must match them.
    c = _eval_config()
    common = ["--num_demos=5", "--num_envs=5", "--seed=0", f"--image_size={c.image_size}"]
    common.append(f"--render_mesh_cell={c.render_mesh_cell}")
    workers = {"metaworld": ["--workers=processes"], "kitchen": []}
    return [
      [PY, "-m", "data_prep.make_demos", f"--suite={suite}"]
      + [f"--tasks={','.join(c.suites[suite].tasks)}"]
      + [f"--cameras={','.join(c.suites[suite].cameras)}", *workers[suite], *common]
      + [f"--output_dir={w}/demos"]
      for suite in ("metaworld", "kitchen")
    ]

  def evaluate(w):
    # One process per suite evaluates the three encoders (labels = the rows of the paper's
    # Table IV, vipro_jax/evaluation/tables.py) one after another on the same envs and the same
    # compiled BC step.
    return [
      [
        PY,
        "-m",
        "experiments.evaluate",
        "--config=experiments/configs/eval_bc.py:quickstart",
        f"--encoder={scratch_spec()}",
        "--label=scratch",
        f"--config.encoders=mocov3=vipro:{w}/mocov3/encoder,vipro=vipro:{w}/vipro/encoder",
        f"--config.only_suites={suite}",
        f"--config.demo_dir={w}/demos",
        f"--workdir={w}/results",
      ]
      for suite in ("kitchen", "metaworld")
    ]

  def tables(w):
    return [[PY, "-m", "experiments.tables", f"--results={w}/results", f"--out={w}/tables"]]

  return [
    Stage("corpus", "offline egocentric corpus (MetaWorld, moving camera)", corpus),
    Stage("egonet", "EgoNet shards from the corpus (real builder) + verify", egonet),
    Stage("mocov3", "MoCo-v3 stage 1", mocov3),
    Stage("labels", "pseudo-labels (k-means over stage-1 features)", labels),
    Stage("vipro", "Vi-PRoM stage 2 (pseudo-labels + frame order)", vipro),
    Stage("demos", "expert demonstrations (MetaWorld drawer-open, kitchen ldoor_open)", demos),
    Stage("eval", "BC on frozen features: Scratch, MoCo-v3, Vi-PRoM", evaluate),
    Stage("tables", "Table IV layout + Fig. 5", tables),
  ]


def _fmt(seconds: float) -> str:
  m, s = divmod(int(round(seconds)), 60)
  return f"{m}m{s:02d}s" if m else f"{s}s"


def _relay(stream, log, show_info: bool = False) -> None:
  """Copy a child's output to the log and the terminal, keeping progress bars on one line.

  tqdm redraws with carriage returns: on a terminal those redraws replace each other in place;
  elsewhere (CI logs, files) only the last state of each bar is printed. absl INFO lines go to
  the log alone unless ``show_info`` (``--verbosity`` >= 1).
  """
  tty = sys.stdout.isatty()
  buf, pending = b"", ""
  while True:
    chunk = os.read(stream.fileno(), 65536)
    if not chunk:
      break
    buf += chunk
    while True:
      cut = min((i for i in (buf.find(b"\n"), buf.find(b"\r")) if i >= 0), default=-1)
      if cut < 0:
        break
      piece, sep, buf = buf[:cut].decode(errors="replace"), buf[cut : cut + 1], buf[cut + 1 :]
      if sep == b"\r":
        if piece.strip():
          pending = piece
          if tty:
            sys.stdout.write("\r    " + piece[: shutil.get_terminal_size().columns - 5])
            sys.stdout.flush()
        continue
      log.write(piece + "\n")
      if not show_info and _ABSL_INFO.match(piece):
        continue
      if not tty and pending and not piece.strip():
        piece = pending
      pending = ""
      if piece.strip():
        sys.stdout.write(("\r" if tty else "") + "    " + piece + "\n")
        sys.stdout.flush()
  if buf:
    log.write(buf.decode(errors="replace"))
  if pending and not tty:
    sys.stdout.write("    " + pending + "\n")
  log.flush()


def _children_cpu() -> float:
  """User + system CPU seconds of every finished child process (and their waited-for children)."""
  r = resource.getrusage(resource.RUSAGE_CHILDREN)
  return r.ru_utime + r.ru_stime


def run_stage(stage: Stage, root: str, index: int, total: int, verbosity: int = 0) -> float:
  """Runs one stage's commands (or reuses it when marked done).

  Each command is an entry point that quiets its libraries itself; ``verbosity`` >= 1 is passed
  on to them as ``--verbosity`` and their INFO lines are shown.

  The ``.done`` marker keeps the wall and CPU seconds, the CPU time being what a shared machine's
  load does not inflate much (what the stage costs on a quiet machine of the same kind).

  Args:
    stage: the `Stage`.
    root: the quick-start workdir (stage outputs, ``logs/<stage>.log``, ``.<stage>.done``).
    index: the stage's 1-based position, for the progress lines.
    total: the number of stages run.
    verbosity: library log level passed to the commands (0: quiet).

  Returns:
    The wall seconds (0.0 when reused); a failing command raises SystemExit with its exit code.
  """
  sdir = _stage_dir(root, stage.name)
  marker = os.path.join(root, f".{stage.name}.done")
  if os.path.exists(marker):
    print(f"[{index}/{total}] {stage.title}: done earlier, reusing {sdir}", flush=True)
    return 0.0
  print(f"[{index}/{total}] {stage.title} ...", flush=True)
  os.makedirs(os.path.join(root, "logs"), exist_ok=True)
  logpath = os.path.join(root, "logs", f"{stage.name}.log")
  t0, cpu0 = time.time(), _children_cpu()
  env = dict(os.environ)
  env.setdefault("MUJOCO_GL", "egl")
  env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
  env.setdefault("HF_HUB_OFFLINE", "1")
  env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
  with open(logpath, "a") as log:
    for cmd in stage.commands(root):
      if verbosity >= 1:
        cmd = [*cmd, f"--verbosity={verbosity}"]
      log.write(f"$ {' '.join(cmd)}\n")
      log.flush()
      # Progress bars go to the terminal (stderr); everything is also kept in the log.
      proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
      _relay(proc.stdout, log, show_info=verbosity >= 1)
      rc = proc.wait()
      if rc != 0:
        print(
          f"\n[{index}/{total}] {stage.title}: FAILED (exit {rc}) after {_fmt(time.time() - t0)}.\n"
          f"    command: {' '.join(cmd)}\n    log: {logpath}\n"
          f"    Earlier stages are kept. Fix the cause above and re-run the same command "
          f"(`make demo` or `python -m experiments.quickstart --workdir={root}`): finished stages "
          f"are reused; --fresh starts over.",
          flush=True,
        )
        raise SystemExit(rc)
  dt, cpu = time.time() - t0, _children_cpu() - cpu0
  with open(marker, "w") as f:
    json.dump({"seconds": dt, "cpu_seconds": cpu, "finished": time.time()}, f)
  print(f"[{index}/{total}] {stage.title}: done in {_fmt(dt)} (CPU {_fmt(cpu)})", flush=True)
  return dt


def stage_summary(root: str, names) -> str:
  """One line per stage marked done: wall and CPU time (from the ``.done`` markers).

  Args:
    root: the quick-start workdir.
    names: the stage names, in order.

  Returns:
    The lines joined by newlines ("" when none is done).
  """
  rows = []
  for n in names:
    try:
      with open(os.path.join(root, f".{n}.done")) as f:
        m = json.load(f)
    except (OSError, ValueError):
      continue
    cpu = m.get("cpu_seconds")
    rows.append(
      f"  {n:<8} {_fmt(m['seconds']):>7} wall  {_fmt(cpu) if cpu is not None else '-':>7} CPU"
    )
  return "\n".join(rows)


def _eval_config():
  from experiments.configs import eval_bc

  return eval_bc.get_config("quickstart")


def _stage1_config():
  from experiments.configs import mocov3

  return mocov3.get_config("quickstart")


def scratch_spec() -> str:
  """The Scratch row's encoder: stage 1's architecture, width and crop size, untrained.

  Returns:
    The ``scratch:ARCH:...`` spec of ``experiments.evaluate --encoder``.
  """
  m = _stage1_config()
  return f"scratch:{m.model.arch}:width={m.model.width},image_size={m.aug.out_size}"


def scale_note() -> str:
  """What the quick-start's Table IV is (read from the evaluation config it runs).

  Returns:
    A one-paragraph note on the toy scale, for under the table.
  """
  c = _eval_config()
  m = _stage1_config()
  arch = m.model.arch.replace("resnet", "ResNet-")
  evals = c.bc.num_steps // c.bc.eval_every
  return (
    f"(toy scale: {arch} width {m.model.width} at {m.aug.out_size} px, {c.image_size} px renders, "
    f"{c.demos[0]} demos, "
    f"{len(c.seeds)} seed, BC {c.bc.num_steps} steps, {evals} evaluation point(s) of "
    f"{c.eval.num_episodes} episodes, MetaWorld capped at {c.eval.max_steps} steps; entries: "
    "mean [95 % Wilson interval over episodes] (per-seed values); '(paper)' columns are the "
    "paper's ResNet-50 numbers. PPO columns: "
    "python -m experiments.evaluate --config=experiments/configs/eval_ppo.py:tiny ...)"
  )


def main(argv):
  """Runs (or reuses) the ``--stages`` in ``--workdir``; prints Table IV and the stage times.

  Args:
    argv: absl's leftover arguments (unused).
  """
  from vipro_jax import verbosity

  level = verbosity.quiet()
  del argv
  root = os.path.abspath(_WORKDIR.value)
  # Every check before --workdir is touched: a run that fails them leaves nothing behind.
  all_stages = stages()
  names = [s.name for s in all_stages]
  wanted = names if _STAGES.value == ["all"] else _STAGES.value
  unknown = sorted(set(wanted) - set(names))
  if unknown:
    raise ValueError(f"--stages: unknown stage(s) {unknown}; valid: {names}")
  if os.path.exists(root) and not os.path.isdir(root):
    raise NotADirectoryError(f"--workdir={_WORKDIR.value!r} exists and is not a directory")
  existing = root
  while not os.path.exists(existing):
    existing = os.path.dirname(existing)
  free_gb = shutil.disk_usage(existing).free / 2**30
  if free_gb < _MIN_FREE_GB.value:
    raise ValueError(
      f"only {free_gb:.1f} GB free under {existing}; the quick-start needs about "
      f"{_MIN_FREE_GB.value} GB (free some space or pass --workdir elsewhere)"
    )
  if _FRESH.value and os.path.exists(root):
    shutil.rmtree(root)
  os.makedirs(root, exist_ok=True)
  t0, load0 = time.time(), os.getloadavg()[0]
  chosen = [s for s in all_stages if s.name in wanted]
  for i, s in enumerate(chosen, 1):
    run_stage(s, root, i, len(chosen), verbosity=level)
  tables_md = os.path.join(root, "tables", "tables.md")
  if os.path.exists(tables_md):
    text = open(tables_md).read()
    start = text.find("### Table IV")
    end = text.find("\n### ", start + 1)
    if start >= 0:
      print("\n" + text[start : end if end > 0 else None].strip())
      print(scale_note())
  print(f"\nquick-start finished in {_fmt(time.time() - t0)}; everything is under {root}")
  print(
    f"stage times (this run or an earlier one; load average {load0:.1f} at the start, "
    f"{os.getloadavg()[0]:.1f} at the end on {os.cpu_count()} CPUs):\n"
    + stage_summary(root, [s.name for s in chosen])
  )
  print(
    f"  tables: {os.path.join(root, 'tables')}  (Markdown + CSV, fig5.png)  logs: {os.path.join(root, 'logs')}"
  )


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(
    main,
    on_interrupt=lambda: (
      "quickstart: interrupted; finished stages are kept (their markers in --workdir); run the same command to go on from the interrupted stage"
    ),
  )
