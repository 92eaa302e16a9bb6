"""Typed result files: today's layouts read as schema 1; a corrupted or other-schema file stops a
sweep naming it (``--recompute_unreadable`` renames it and reruns its cell); tables name the cells
they lack and write a long-format CSV."""

import csv
import json
import os
import re
import subprocess
import sys
import zlib

import pytest

from experiments.configs import eval_bc
from vipro_jax import protocol, results
from vipro_jax.evaluation import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENCODERS = [("vipro", "state")]


def small_config(tmp_path):
  """1 encoder x (2 metaworld tasks x 1 camera) x 1 demo size x 2 seeds = 4 cells."""
  c = eval_bc.get_config("paper")
  c.suites = eval_bc._suites(["drawer-open", "hammer"], ["top_cap2"], [], [])
  c.seeds, c.demos = (100, 125), (5,)
  c.demo_dir = str(tmp_path / "demos")
  return c


def fake_runner(calls):
  def run(cells, bundle, config, cache):
    calls.extend(c.cell_id for c in cells)
    out = []
    for c in cells:
      k = zlib.crc32(c.cell_id.encode()) % 11
      out.append(
        {
          "cell": c.to_dict(),
          "cell_id": c.cell_id,
          "method": c.method,
          "best_success": k / 10,
          "num_eval_episodes": 10,
          "eval_episodes": [10, 10],
          "eval_successes": [0, k],
        }
      )
    return out

  return run


def run(config, wd, calls=None, **kw):
  calls = [] if calls is None else calls
  return sweep.run_sweep(
    config,
    ENCODERS,
    str(wd),
    group_runner=fake_runner(calls),
    progress=False,
    validate=False,
    **kw,
  )


def cell_paths(wd):
  return results.cell_files(str(wd))


# What this code wrote before results carried a schema (sweep results and final_metrics.json).
V1_BC = {
  "best_step": 2000,
  "best_success": 0.4,
  "cell": {
    "camera": "top_cap2",
    "encoder": "vipro",
    "method": "bc",
    "num_demos": 5,
    "seed": 100,
    "suite": "metaworld",
    "task": "drawer-open",
  },
  "cell_id": "bc/vipro/metaworld/drawer-open/top_cap2/demos5/seed100",
  "encoder_fingerprint": "abc",
  "encoder_label": "vipro",
  "encoder_spec": "state",
  "eval_episodes": [10, 10],
  "eval_successes": [2, 4],
  "method": "bc",
  "num_eval_episodes": 10,
  "settings": {"bc.num_steps": 20000, "encoder_spec": "state"},
  "success_curve": [0.2, 0.4],
  "timing": {"train_s": 1.0},
}
V1_OFFLINE = {
  "cell": dict(V1_BC["cell"], method="offline", camera="top_cap2"),
  "cell_id": "offline/vipro/metaworld/drawer-open/top_cap2/demos5/seed100",
  "method": "offline",
  "heldout": {"mse": 0.03, "r2_mean": 0.5},
  "curve": [{"step": 10, "mse": 0.03}],
}
V1_BRAX_PPO = {  # policies/brax_ppo.py: no cell_id, method ppo_mjx
  "cell": dict(V1_BC["cell"], method="ppo_mjx", encoder="state", camera="none", num_demos=0),
  "best_success": 0.0,
  "final_success": 0.0,
  "curve": [{"step": 0, "success": 0.0, "return": 1.0, "wall_s": 1.0}],
}
V1_PRETRAIN = {"step": 60, "loss": 0.88, "lr": 1e-4, "images_per_sec": 152.6}


def test_todays_layouts_read_as_schema_1_and_round_trip(tmp_path):
  for d, kind in [
    (V1_BC, results.BCCellResult),
    (V1_OFFLINE, results.OfflineCellResult),
    (V1_BRAX_PPO, results.PPOCellResult),
    (V1_PRETRAIN, results.PretrainResult),
  ]:
    p = tmp_path / f"{kind.KIND}.json"
    p.write_text(json.dumps(d))
    r = results.read(str(p), kind)
    assert type(r) is kind and r.schema == 1
    again = tmp_path / f"{kind.KIND}.again.json"
    results.write(str(again), r)
    written = json.loads(again.read_text())
    assert written.pop("schema") == 1 and written.pop("kind") == kind.KIND
    assert written == d  # nothing dropped, nothing added
  r = results.read(str(tmp_path / "bc.json"))
  assert (r.best_success, r.num_eval_episodes, r.encoder_label) == (0.4, 10, "vipro")
  assert r.settings["bc.num_steps"] == 20000 and r.extra["best_step"] == 2000
  assert results.read(str(tmp_path / "pretrain.json")).metrics["loss"] == 0.88
  assert results.read(str(tmp_path / "absent.json")) is None  # missing: to run, not an error
  with pytest.raises(results.ResultError, match="holds a bc result, not a pretrain one"):
    results.read(str(tmp_path / "bc.json"), results.PretrainResult)


@pytest.mark.parametrize(
  "content, problem",
  [
    ('{"cell": {"method": "bc"', "is not valid JSON"),
    (json.dumps(V1_BC | {"schema": 2}), "schema version 2; this code reads version 1"),
    (
      json.dumps({k: v for k, v in V1_BC.items() if k != "best_success"}),
      "a bc result needs ['best_success']",
    ),
    (json.dumps(V1_BC | {"best_success": 40}), "best_success must be a rate in [0, 1]"),
    (json.dumps(V1_BC | {"kind": "dagger"}), "kind 'dagger' is not one of"),
    ("[1, 2]", "holds a JSON list"),
  ],
  ids=["corrupted", "other-schema", "no-best-success", "percent", "unknown-kind", "list"],
)
def test_an_unreadable_result_stops_the_sweep_naming_it_or_is_moved_aside_and_rerun(
  tmp_path, content, problem
):
  c = small_config(tmp_path)
  wd = tmp_path / "w"
  assert run(c, wd)["ran"] == 4
  bad = cell_paths(wd)[1]
  with open(bad, "w") as f:
    f.write(content)
  calls = []
  with pytest.raises(sweep.UnreadableResultsError) as e:
    run(c, wd, calls)
  msg = str(e.value)
  assert f"{bad}: {problem}" in msg and "--recompute_unreadable" in msg, msg
  assert calls == [] and open(bad).read() == content  # nothing ran, nothing overwritten
  # The tables refuse it too, naming the file (today it disappeared from them).
  with pytest.raises(results.ResultError, match=re.escape(problem)):
    protocol.load_results(str(wd))
  counts = run(c, wd, calls, recompute_unreadable=True)
  cell_id = os.path.relpath(bad, wd / "results")[: -len(".json")]
  assert counts == {"total": 4, "skipped": 3, "ran": 1} and calls == [cell_id]
  assert open(bad + ".unreadable").read() == content  # kept, renamed
  assert results.read(bad).schema == results.SCHEMA
  assert len(protocol.load_results(str(wd))) == 4


def test_a_deleted_result_reruns_only_its_cell_as_a_typed_result(tmp_path):
  c = small_config(tmp_path)
  wd = tmp_path / "w"
  run(c, wd)
  gone = cell_paths(wd)[2]
  os.remove(gone)
  calls = []
  assert run(c, wd, calls) == {"total": 4, "skipped": 3, "ran": 1}
  assert calls == [os.path.relpath(gone, wd / "results")[: -len(".json")]]
  on_disk = json.load(open(gone))
  assert on_disk["schema"] == results.SCHEMA and on_disk["kind"] == "bc"
  assert isinstance(results.read(gone), results.BCCellResult)


def _tables_cli(*args):
  return subprocess.run(
    [sys.executable, "-m", "experiments.tables", *args, "--no_figure"],
    cwd=ROOT,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
    capture_output=True,
    text=True,
    timeout=300,
  )


def test_tables_name_a_lacking_cell_and_write_a_long_csv(tmp_path):
  c = small_config(tmp_path)
  wd = tmp_path / "w"
  run(c, wd)
  paths = cell_paths(wd)
  gone = os.path.relpath(paths[0], wd / "results")[: -len(".json")]
  os.remove(paths[0])
  present = protocol.load_results(str(wd))
  assert [m["cell_id"] for m in sweep.lacking_cells([str(wd)], present)] == [gone]
  out, csv_path = tmp_path / "t", tmp_path / "cells.csv"
  r = _tables_cli(f"--results={wd}", f"--out={out}", f"--csv={csv_path}")
  assert r.returncode == 0, r.stderr[-3000:]
  md = (out / "tables.md").read_text()
  line = f"Lacks 1 planned cell (no result file): {gone}."
  assert "(3 cells; 1 planned cell has no result)" in md
  # Under each table that shows MetaWorld BC cells of label vipro, and only those.
  sections = {s.split("\n", 1)[0]: s for s in md.split("### ")[1:]}
  lacking = [t.split(":")[0].split(" (")[0] for t, s in sections.items() if line in s]
  assert lacking == ["Table IV", "Table V", "Table VI", "All encoders", "Per task"]
  assert f"# {line}" in (out / "per_task.csv").read_text()
  with open(csv_path, newline="") as f:
    rows = list(csv.DictReader(f))
  assert [r["cell_id"] for r in rows] == [m["cell_id"] for m in present]
  assert list(rows[0])[:8] == [
    "method",
    "encoder",
    "suite",
    "task",
    "camera",
    "num_demos",
    "seed",
    "best_success",
  ]
  by_id = {m["cell_id"]: m for m in present}
  for row in rows:
    m = by_id[row["cell_id"]]
    assert (row["encoder"], row["suite"], row["task"], row["camera"]) == (
      "vipro",
      "metaworld",
      m["cell"]["task"],
      "top_cap2",
    )
    assert int(row["seed"]) == m["cell"]["seed"] and int(row["num_demos"]) == 5
    assert float(row["best_success"]) == m["best_success"] and int(row["num_eval_episodes"]) == 10
    assert row["heldout_mse"] == ""  # a BC cell has no held-out error
  try:
    import pandas as pd
  except ImportError:
    return
  df = pd.read_csv(csv_path)
  assert len(df) == 3 and df["best_success"].dtype.kind == "f" and df["seed"].dtype.kind == "i"


def test_tables_cli_names_an_unreadable_file(tmp_path):
  c = small_config(tmp_path)
  wd = tmp_path / "w"
  run(c, wd)
  bad = cell_paths(wd)[0]
  with open(bad, "w") as f:
    f.write(json.dumps(V1_BC | {"schema": 7}))
  r = _tables_cli(f"--results={wd}", f"--out={tmp_path / 't'}")
  assert r.returncode == 1, r.stdout[-2000:]
  err = r.stderr.strip()
  assert f"{bad}: schema version 7; this code reads version 1" in err, err
  assert "Traceback" not in err and len(err.splitlines()) == 1
  assert not (tmp_path / "t").exists()


def test_the_keys_that_choose_cells_are_derived_from_what_the_plan_reads(tmp_path, monkeypatch):
  from experiments.configs import eval_offline

  c = small_config(tmp_path)
  ex = sweep.not_cell_settings(c, ENCODERS)
  assert {"seeds", "demos", "only_tasks", "suites.metaworld.tasks", "encoders"} <= ex
  assert set(sweep.RUN_KNOBS) <= ex and not ex & {"demo_dir", "vmap_seeds", "bc.num_steps"}
  from vipro_jax.data import demos as demo_io

  off = eval_offline.get_config()
  off.demo_dir, off.datasets = str(tmp_path / "demos"), "metaworld/drawer-open"
  man = demo_io.new_manifest("metaworld", "drawer-open", 0, 3, ("top_cap2",), 64, True, 500)
  tdir = demo_io.task_dir(off.demo_dir, "metaworld", "drawer-open")
  demo_io.write_manifest(os.path.join(tdir, "manifest.json"), man)
  ex = sweep.not_cell_settings(off, ENCODERS)
  # The offline plan reads the demo sets' names, cameras and folder; the folder still counts.
  assert {"datasets", "cameras"} <= ex and "demo_dir" not in ex
  # A key a new plan reads (here: a camera filter) chooses cells without being listed anywhere.
  resolve = sweep.resolve_suites

  def with_camera_filter(config):
    out = resolve(config)
    keep = config.get("only_cameras", "")
    return {s: dict(v, cameras=[x for x in v["cameras"] if x in keep]) for s, v in out.items()}

  monkeypatch.setattr(sweep, "resolve_suites", with_camera_filter)
  c.only_cameras = "top_cap2"
  wd = tmp_path / "w"
  assert run(c, wd)["ran"] == 4
  c.only_cameras = "top_cap2,left_cap2"
  assert run(c, wd) == {"total": 4, "skipped": 4, "ran": 0}  # not "settings changed"
  # Results recording a key that no longer counts (every file before: "method") still resume.
  for p in cell_paths(wd):
    d = json.load(open(p))
    d["settings"] = d["settings"] | {"method": "bc"}
    open(p, "w").write(json.dumps(d))
  assert run(c, wd)["skipped"] == 4


def test_evaluate_cli_names_an_unreadable_result_and_renames_nothing_while_a_check_fails(tmp_path):
  config = eval_bc.get_config("tiny")
  wd = tmp_path / "w"
  first = sweep.plan(config, [("state", "state")])[0][0]
  bad = protocol.result_path(str(wd), first)
  os.makedirs(os.path.dirname(bad))
  with open(bad, "w") as f:
    f.write('{"cell": ')

  def evaluate(*flags):
    return subprocess.run(
      [
        sys.executable,
        "-m",
        "experiments.evaluate",
        f"--config={ROOT}/experiments/configs/eval_bc.py:tiny",
        "--encoder=state",
        f"--workdir={wd}",
        *flags,
      ],
      cwd=tmp_path,  # the tiny config's relative demo folder does not exist here
      env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"),
      capture_output=True,
      text=True,
      timeout=300,
    )

  r = evaluate()
  err = r.stderr.strip()
  assert r.returncode == 1 and "Traceback" not in err and len(err.splitlines()) == 1, err
  assert f"{bad}: is not valid JSON" in err and "--recompute_unreadable" in err, err
  # With the flag the file would be renamed, but the missing demos stop the run first: nothing
  # is renamed or written by a run that fails its checks.
  r = evaluate("--recompute_unreadable")
  assert r.returncode == 1 and "make the demos with" in r.stderr, r.stderr[-2000:]
  assert open(bad).read() == '{"cell": ' and not os.path.exists(bad + ".unreadable")
  assert sorted(os.listdir(wd)) == ["results"]
