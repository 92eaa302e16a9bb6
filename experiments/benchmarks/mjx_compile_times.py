r"""MJX compile time of every task's scene, a cold process then a warm one (persistent cache).

  python -m experiments.benchmarks.mjx_compile_times [--suites=metaworld,kitchen] \
      [--tasks=drawer-open,...] [--batch=64] [--steps=10] [--out=DIR]

For each task, two fresh processes of `env_throughput` (MJX only, impl="jax", fast_compile, one
batch) share an empty persistent compilation cache: the first compiles cold, the second is the
"second process start": it reads the traced program stored beside the cache
(`mjx_compile.StoredProgram`; `--nostored_program`: it traces again, as jax's cache alone cannot
hold a trace) and XLA's result from the cache. Reports, per task and process, tracing (or
reading the stored trace) seconds, XLA compile seconds and their sum, the env
steps/s at --batch, and whether the goals hold (MetaWorld <= 60 s, kitchen <= 120 s cold; warm
<= 10 s). Writes ``DIR/mjx_compile_times.json`` and a markdown table on stdout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_list("suites", ["metaworld", "kitchen"], "suites")
flags.DEFINE_list("tasks", [], "tasks (default: every task of the suites)")
flags.DEFINE_integer("batch", 64, "MJX batch size")
flags.DEFINE_integer("steps", 10, "env steps per scan")
flags.DEFINE_string("out", "", "directory for the JSON (default: a temporary one)")
flags.DEFINE_bool(
  "stored_program", True, "store the traced program beside the cache (else jax's cache alone)"
)

GOAL_COLD_S = {"metaworld": 60.0, "kitchen": 120.0}
GOAL_WARM_S = 10.0


def one_process(suite: str, task: str, cache: str, out: str) -> dict:
  """One `env_throughput` process (MJX only) on an existing cache directory.

  Args:
    suite: the suite.
    task: the task.
    cache: the persistent compilation cache directory.
    out: where the process writes its JSON.

  Returns:
    Its results plus ``process_wall_s`` (interpreter start to exit).
  """
  cmd = [
    sys.executable,
    "-m",
    "experiments.benchmarks.env_throughput",
    f"--suite={suite}",
    f"--task={task}",
    "--no_native",
    "--impls=jax",
    f"--mjx_batches={FLAGS.batch}",
    f"--mjx_steps={FLAGS.steps}",
    "--mjx_reps=2",
    f"--cache_dir={cache}",
    f"--out={out}",
  ] + ([] if FLAGS.stored_program else ["--no_stored_program"])
  t = time.perf_counter()
  proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
  wall = time.perf_counter() - t
  if proc.returncode != 0:
    raise RuntimeError(f"{suite}/{task}: env_throughput failed:\n{proc.stderr[-3000:]}")
  with open(out) as f:
    res = json.load(f)
  res["process_wall_s"] = wall
  return res


def main(argv):
  """Runs the sweep; prints the table; writes the JSON.

  Args:
    argv: unused.
  """
  del argv
  from vipro_jax.envs import suites  # pylint: disable=import-outside-toplevel

  out_dir = FLAGS.out or tempfile.mkdtemp(prefix="mjx_compile_")
  os.makedirs(out_dir, exist_ok=True)
  cells = []
  for suite in FLAGS.suites:
    tasks = [t for t in suites.list_tasks(suite) if not FLAGS.tasks or t in FLAGS.tasks]
    cells += [(suite, t) for t in tasks]
  b = FLAGS.batch
  tag = "mjx_jax_fast_compile"
  rows = []
  for suite, task in cells:
    cache = tempfile.mkdtemp(prefix=f"cache_{task}_", dir=out_dir)
    row = {"suite": suite, "task": task, "batch": b}
    for run in ("cold", "warm"):
      res = one_process(suite, task, cache, os.path.join(out_dir, f"{task}_{run}.json"))
      row[f"{run}_trace_s"] = res[f"{tag}_trace_s_b{b}"]
      row[f"{run}_xla_s"] = res[f"{tag}_xla_compile_s_b{b}"]
      row[f"{run}_compile_s"] = res[f"{tag}_compile_s_b{b}"]
      row[f"{run}_process_wall_s"] = res["process_wall_s"]
      row["env_steps_per_s"] = res[f"{tag}_env_steps_per_s_b{b}"]
      row[f"{run}_trace_read_from_disk"] = res.get(f"{tag}_trace_read_from_disk_b{b}", False)
    row["cold_goal_s"] = GOAL_COLD_S[suite]
    row["cold_ok"] = row["cold_compile_s"] <= GOAL_COLD_S[suite]
    row["warm_ok"] = row["warm_compile_s"] <= GOAL_WARM_S
    rows.append(row)
    print(json.dumps(row), flush=True)
  with open(os.path.join(out_dir, "mjx_compile_times.json"), "w") as f:
    json.dump(
      {"stored_program": FLAGS.stored_program, "load_avg_end": os.getloadavg(), "rows": rows},
      f,
      indent=1,
    )
  warm = "warm read / XLA / total s" if FLAGS.stored_program else "warm trace / XLA / total s"
  print(f"\n| task | cold trace / XLA / total s (goal) | {warm} | env steps/s at B={b} |")
  print("|---|---|---|---|")
  for r in rows:
    print(
      f"| {r['suite']}/{r['task']} | {r['cold_trace_s']:.1f} / {r['cold_xla_s']:.1f} / "
      f"{r['cold_compile_s']:.1f} (<= {r['cold_goal_s']:.0f}: {'yes' if r['cold_ok'] else 'no'}) | "
      f"{r['warm_trace_s']:.1f} / {r['warm_xla_s']:.1f} / {r['warm_compile_s']:.1f} "
      f"({'yes' if r['warm_ok'] else 'no'}) | {r['env_steps_per_s']:.0f} |"
    )
  print(f"\nresults: {out_dir}/mjx_compile_times.json; load average at the end {os.getloadavg()}")


if __name__ == "__main__":
  app.run(main)
