"""Protocol bookkeeping: cells, shards, atomic results, resumable sweeps, bad-input errors."""

import json
import os
import subprocess
import sys
import textwrap
import zlib

import numpy as np
import pytest

from experiments.configs import eval_bc
from vipro_jax import protocol
from vipro_jax.evaluation import sweep, tables
from vipro_jax.evaluation.cells import check_cell_inputs
from vipro_jax.results import ResultError


def small_config(tmp_path):
  c = eval_bc.get_config("paper")
  c.suites = eval_bc._suites(
    ["drawer-open", "hammer"], ["top_cap2", "left_cap2"], ["knob1_on"], ["left_cap2"]
  )
  c.demo_dir = str(tmp_path / "demos")
  return c


def fake_result(cell):
  """Deterministic fake success per cell (what a real runner would compute)."""
  h = zlib.crc32(cell.cell_id.encode()) % 1000 / 1000.0
  return {
    "cell": cell.to_dict(),
    "cell_id": cell.cell_id,
    "method": cell.method,
    "best_success": h,
    "success_curve": [h / 2, h],
  }


def fake_runner(cells, bundle, config, cache):
  return [fake_result(c) for c in cells]


def test_enumerate_and_shard(tmp_path):
  c = small_config(tmp_path)
  groups = sweep.plan(c, [("a", "state"), ("b", "state")])
  cells = [x for g in groups for x in g]
  # 2 encoders x (2 tasks x 2 cams + 1 task x 1 cam) x 3 demo sizes x 3 seeds
  assert len(cells) == 2 * 5 * 3 * 3 == len({x.cell_id for x in cells})
  assert all(len(g) == 3 and len({x.group_key for x in g}) == 1 for g in groups)
  shards = [sweep.plan(c, [("a", "state"), ("b", "state")], (i, 4)) for i in range(4)]
  ids = [x.cell_id for s in shards for g in s for x in g]
  assert sorted(ids) == sorted(x.cell_id for x in cells)  # disjoint and complete
  assert protocol.parse_shard("2/5") == (2, 5)
  assert protocol.parse_shard(
    None, {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_MIN": "1"}
  ) == (2, 4)
  assert protocol.parse_shard(None, {}) == (0, 1)
  for bad in ("4/4", "x", "1/0"):
    with pytest.raises(ValueError, match="shard"):
      protocol.parse_shard(bad)


def test_atomic_results_and_partial_files(tmp_path):
  cell = protocol.Cell("bc", "vipro", "metaworld", "drawer-open", "top_cap2", 5, 100)
  assert not protocol.is_done(str(tmp_path), cell)
  p = protocol.result_path(str(tmp_path), cell)
  os.makedirs(os.path.dirname(p))
  with open(p, "w") as f:
    f.write('{"cell": {"method": "bc"')  # a torn write from a non-atomic writer
  with pytest.raises(ResultError, match="seed100.json: is not valid JSON"):  # not "to run"
    protocol.is_done(str(tmp_path), cell)
  protocol.write_result(p, fake_result(cell) | {"arr": np.arange(3), "x": np.float32(0.5)})
  assert protocol.is_done(str(tmp_path), cell)
  assert protocol.read_result(p)["arr"] == [0, 1, 2]
  assert [r["cell_id"] for r in protocol.load_results(str(tmp_path))] == [cell.cell_id]


def _tables_bytes(results_dir, out):
  paths = tables.write_tables(protocol.load_results(results_dir), out, figure=False)
  return {os.path.basename(p): open(p, "rb").read() for p in paths.values()}


def test_killed_then_resumed_sweep_gives_same_tables(tmp_path):
  c = small_config(tmp_path)
  encs = [("vipro", "state"), ("scratch", "state")]
  full = tmp_path / "full"
  counts = sweep.run_sweep(
    c, encs, str(full), group_runner=fake_runner, progress=False, validate=False
  )
  assert counts == {"total": 90, "skipped": 0, "ran": 90}
  # Interrupted: the runner dies on its 4th group; earlier groups' results stay on disk.
  part = tmp_path / "part"
  calls = []

  def dying(cells, *a):
    calls.append(1)
    if len(calls) == 4:
      raise KeyboardInterrupt
    return fake_runner(cells, *a)

  with pytest.raises(KeyboardInterrupt):
    sweep.run_sweep(c, encs, str(part), group_runner=dying, progress=False, validate=False)
  assert len(protocol.load_results(str(part))) == 9
  # Resume in two shards (as two hosts would); each skips what is done.
  done = [
    sweep.run_sweep(
      c, encs, str(part), shard=(i, 2), group_runner=fake_runner, progress=False, validate=False
    )
    for i in range(2)
  ]
  assert sum(d["skipped"] for d in done) == 9 and sum(d["ran"] for d in done) == 81
  assert (
    sweep.run_sweep(c, encs, str(part), group_runner=fake_runner, progress=False, validate=False)[
      "ran"
    ]
    == 0
  )
  assert _tables_bytes(str(full), str(tmp_path / "t1")) == _tables_bytes(
    str(part), str(tmp_path / "t2")
  )
  cfg = json.load(open(part / "config.bc.json"))
  assert cfg["config"]["bc"]["num_steps"] == 20000 and cfg["encoders"][0] == ["vipro", "state"]


def test_sigkill_mid_sweep_then_resume(tmp_path):
  """A real SIGKILL (no cleanup) in a child process; the rerun completes the same set."""
  script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        import test_evaluation_protocol as t
        from vipro_jax.evaluation import sweep
        n = []
        def runner(cells, *a):
            n.append(1)
            if len(n) == 3 and os.environ.get("DIE"):
                os.kill(os.getpid(), signal.SIGKILL)
            return t.fake_runner(cells, *a)
        import pathlib
        c = t.small_config(pathlib.Path({str(tmp_path)!r}))
        sweep.run_sweep(c, [("vipro", "state")], {str(tmp_path / "w")!r}, group_runner=runner,
                        progress=False, validate=False)
    """)
  env = dict(os.environ, DIE="1", JAX_PLATFORMS="cpu")
  cwd = os.path.dirname(os.path.dirname(__file__))
  r = subprocess.run([sys.executable, "-c", script], env=env, cwd=cwd, capture_output=True)
  assert r.returncode == -9, r.stderr.decode()[-2000:]
  assert len(protocol.load_results(str(tmp_path / "w"))) == 6
  env.pop("DIE")
  r = subprocess.run([sys.executable, "-c", script], env=env, cwd=cwd, capture_output=True)
  assert r.returncode == 0, r.stderr.decode()[-2000:]
  assert len(protocol.load_results(str(tmp_path / "w"))) == 45


def _write_manifest(root, suite, task, n, cameras=("top_cap2",), image_size=256, pixels=True):
  from vipro_jax.data import demos as demo_io

  man = demo_io.new_manifest(suite, task, 0, n, cameras, image_size, pixels, 500)
  man["episodes"] = [
    {"file": f"episode_{k}.npz", "seed": k, "length": 500, "success": True} for k in range(n)
  ]
  demo_io.write_manifest(os.path.join(demo_io.task_dir(root, suite, task), "manifest.json"), man)


def test_bad_inputs_name_the_problem(tmp_path):
  c = small_config(tmp_path)
  cell = protocol.Cell("bc", "vipro", "metaworld", "drawer-open", "left_cap2", 10, 100)
  with pytest.raises(ValueError, match="no demos for metaworld/drawer-open"):
    check_cell_inputs(cell, c, True)
  _write_manifest(c.demo_dir, "metaworld", "drawer-open", 5)
  with pytest.raises(ValueError, match="needs 10 demos.*only 5"):
    check_cell_inputs(cell, c, True)
  _write_manifest(c.demo_dir, "metaworld", "drawer-open", 25)
  with pytest.raises(ValueError, match="camera 'left_cap2' not in the demos"):
    check_cell_inputs(cell, c, True)
  assert check_cell_inputs(cell, c, False)["num_demos"] == 25  # state input needs no camera
  _write_manifest(c.demo_dir, "metaworld", "drawer-open", 25, cameras=("left_cap2",), image_size=64)
  with pytest.raises(ValueError, match="64 px"):
    check_cell_inputs(cell, c, True)
  c.image_size, c.render_mesh_cell = 64, 0.008  # demos rendered with the meshes as they are
  with pytest.raises(ValueError, match="render_mesh_cell=0.0, the config renders with 0.008"):
    check_cell_inputs(cell, c, True)
  c.image_size, c.render_mesh_cell = 256, 0.0
  with pytest.raises(ValueError, match="does not resolve.*nope.pth"):
    sweep.resolve_encoders(c, "mocov3:/nope.pth")
  with pytest.raises(ValueError, match="unknown kind"):
    sweep.resolve_encoders(c, "resnet:/x")
  with pytest.raises(ValueError, match="no encoder"):
    sweep.resolve_encoders(c)
  c.official = "IN-sup=/a.pth"
  with pytest.raises(ValueError, match="IN-sup.*torchvision:resnet50:/a.pth"):
    sweep.resolve_encoders(c)
  c.official = "Foo=/a.pth"
  with pytest.raises(ValueError, match="unknown official encoder 'Foo'"):
    sweep.resolve_encoders(c)


def test_official_variant_lists_encoders_by_path(tmp_path):
  files = {}
  for row in ("IN-sup", "MoCo-v3", "CLIP"):
    p = tmp_path / f"{row}.pth"
    p.write_bytes(b"x")
    files[row] = str(p)
  c = eval_bc.get_config("official")
  c.official = ",".join(f"{k}={v}" for k, v in files.items())
  encs = sweep.resolve_encoders(c)
  assert encs == [
    ("IN-sup", f"torchvision:resnet50:{files['IN-sup']}"),
    ("MoCo-v3", f"mocov3:{files['MoCo-v3']}"),
    ("CLIP", f"clip:{files['CLIP']}"),
  ]
  assert tuple(c.seeds) == (100, 125, 150) and c.bc.num_steps == 20000
