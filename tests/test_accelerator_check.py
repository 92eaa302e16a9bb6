"""experiments/benchmarks/accelerator_check: the GPU script's code path at tiny sizes on the CPU.

The fast test runs the .sh wrapper with `--smoke --skip_mjx` (ResNet-18 width 8, 32 px) and
checks that every row ran, passed its CPU check, and that the table and JSON agree; the MJX row
(a 1-2 minute MJX compile on CPU) is behind `slow`. Timing values are not asserted.
"""

import json
import os
import subprocess
import sys

import pytest

from experiments.benchmarks import accelerator_check as ac

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "benchmarks", "accelerator_check.sh")


def _run_sh(tmp_path, *flags, timeout=900):
  js = str(tmp_path / "rows.json")
  env = dict(
    os.environ,
    ACCEL_CHECK_JSON=js,
    ACCEL_CHECK_TIMEOUT=str(timeout - 30),
    VIRTUAL_ENV=os.environ.get("VIRTUAL_ENV", sys.prefix),
  )
  env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
  p = subprocess.run(
    ["bash", SCRIPT, *flags], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
  )
  with open(js) as f:
    return p, json.load(f)


@pytest.mark.slow  # the benchmark script end to end: ~2 CPU minutes of compiles
@pytest.mark.timeout(960)  # the subprocess's own limit (900 s) must fire first, with its output
def test_smoke_without_mjx(tmp_path):
  # float32 train row: shares its compile with the f32 check (one MoCo-v3 compile on this CPU)
  p, res = _run_sh(tmp_path, "--smoke", "--skip_mjx", "--train_dtype=float32", "--budget_s=840")
  assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
  out = p.stdout
  assert "devices [" in out and "Accelerator check (smoke" in out
  names = [r["row"] for r in res["rows"]]
  assert names == [
    "(b) features f32",
    "(b) features bf16",
    "(a) train mocov3 f32",
    "(d) train f32 acc-vs-cpu",
  ]
  for r in res["rows"]:
    assert r["ok"] is True, r
    assert r["row"] in out
  feats = {r["row"]: r for r in res["rows"]}
  assert feats["(b) features f32"]["value"] > 0 and feats["(a) train mocov3 f32"]["value"] > 0
  # CPU vs CPU: identical numbers; bf16 features differ from f32 but within tolerance
  assert feats["(d) train f32 acc-vs-cpu"]["value"] == 0.0
  assert "rel err vs cpu f32 0.0e+00" in feats["(b) features f32"]["detail"]
  assert "rel err vs cpu f32 0.0e+00" not in feats["(b) features bf16"]["detail"]


def test_failing_row_is_reported_not_fatal(monkeypatch, capsys):
  def boom(*a, **k):
    raise RuntimeError("no such device")

  monkeypatch.setattr(ac, "bench_features", boom)
  rows = ac.main(["--smoke", "--skip_mjx", "--skip_train"])
  assert (
    len(rows) == 1
    and rows[0]["ok"] is False
    and "RuntimeError: no such device" in rows[0]["detail"]
  )
  out = capsys.readouterr().out
  assert "FAIL" in out and "(b) features" in out


def test_table_and_budget_skip():
  rows = ac.main(["--smoke", "--skip_mjx", "--budget_s=0"])
  assert [r.get("skipped") for r in rows] == [True, True, True]
  t = ac.format_table(
    [dict(row="x", config="c", device="gpu", value=1234.5, unit="img/s", ok=True, detail="d")]
  )
  assert "1,234" in t and "PASS" in t


@pytest.mark.slow
def test_smoke_mjx_only(tmp_path):
  p, res = _run_sh(
    tmp_path, "--smoke", "--skip_train", "--skip_features", "--budget_s=1400", timeout=1500
  )
  assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
  rows = {r["row"]: r for r in res["rows"]}
  assert rows["(c) mjx drawer-open"]["value"] > 0
  assert rows["(d) mjx qpos acc-vs-native"]["ok"] is True
  assert rows["(d) mjx qpos acc-vs-native"]["value"] < ac.TOL["mjx_qpos"]
