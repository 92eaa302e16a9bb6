"""Tables: the paper's metric and its intervals on hand-computed cases, fallback rows marked in the
table, layouts with paper numbers, Fig. 5 with interval bars, old result files, CLI."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

from vipro_jax import protocol
from vipro_jax.evaluation import tables
from vipro_jax.evaluation.intervals import pooled_wilson, wilson_interval


def R(enc, suite, task, cam, seed, best, demos=5, method="bc", episodes=50, counts=True):
  """A result with two evaluation points, the best one at ``best`` (a multiple of 1/episodes)."""
  c = protocol.Cell(method, enc, suite, task, cam, demos, seed)
  r = {"cell": c.to_dict(), "cell_id": c.cell_id, "best_success": best}
  if counts:
    k = int(round(best * episodes))
    r |= {"eval_episodes": [episodes, episodes], "eval_successes": [k // 2, k]}
  return r


def test_metric_mean_over_tasks_cameras_then_seeds_with_its_interval():
  res = [
    # seed 100: tasks (a: cams .2, .4) (b: .6, .8) -> mean 0.5; seed 125: all 0.7 -> 0.7
    R("vipro", "metaworld", "a", "c1", 100, 0.2),
    R("vipro", "metaworld", "a", "c2", 100, 0.4),
    R("vipro", "metaworld", "b", "c1", 100, 0.6),
    R("vipro", "metaworld", "b", "c2", 100, 0.8),
    R("vipro", "metaworld", "a", "c1", 125, 0.7),
    R("vipro", "metaworld", "a", "c2", 125, 0.7),
    R("vipro", "metaworld", "b", "c1", 125, 0.7),
    R("vipro", "metaworld", "b", "c2", 125, 0.7),
    R("vipro", "metaworld", "a", "c1", 100, 1.0, demos=25),  # other demo-set size: not in Table IV
    R("vipro", "kitchen", "k", "l", 100, 0.1),
  ]
  sc = tables.per_seed_scores(res, "bc", "vipro", "metaworld", 5)
  np.testing.assert_allclose([sc[100], sc[125]], [50.0, 70.0])
  e = tables.summarize(tables.select(res, "bc", "vipro", "metaworld", 5))
  assert e.mean == pytest.approx(60.0) and e.per_seed == ((100, 50.0), (125, 70.0))
  # 8 cells of equal weight, 50 episodes each: Wilson on the pooled best-point counts,
  # (10 + 20 + 30 + 40 + 4 * 35) / 400 = 240 / 400.
  lo, hi = wilson_interval(240, 400)
  assert e.ci == pytest.approx((100 * lo, 100 * hi)) and e.episodes == 400 and e.cells == 8
  assert tables.fmt(e) == f"60.0 [{100 * lo:.1f}, {100 * hi:.1f}] (50.0 / 70.0)"
  assert tables.fmt(None) == "-"
  t = tables.build_table("IV", res)
  vip = [r for r in t.rows if r[0] == "Vi-PRoM"][0]
  assert t.header[1:5] == ["Kitchen BC", "Kitchen BC (paper)", "Kitchen PPO", "Kitchen PPO (paper)"]
  k_lo, k_hi = wilson_interval(5, 50)
  assert vip[1:9] == [
    f"10.0 [{100 * k_lo:.1f}, {100 * k_hi:.1f}] (1 seed)",
    "43.8",
    "-",
    "39.5",
    tables.fmt(e),
    "63.5",
    "-",
    "46.8",
  ]
  scratch = [r for r in t.rows if r[0] == "Scratch"][0]
  assert scratch[1] == "-" and scratch[2] == "22.3" and "not evaluated" in scratch[-1]
  assert t.notes == []  # no fallback used
  per_task = tables.build_per_task(res).rows
  # task a: seed 100 -> mean(20, 40) = 30, seed 125 -> 70: 50; pooled counts (10+20+35+35)/200
  a_lo, a_hi = wilson_interval(100, 200)
  assert [
    "bc",
    "vipro",
    "metaworld",
    "a",
    "5",
    f"50.0 [{100 * a_lo:.1f}, {100 * a_hi:.1f}] (30.0 / 70.0)",
    "2",
    "c1,c2",
  ] in per_task


def test_unequal_cells_per_seed_weigh_as_the_mean_does():
  # seed 100 has two cells (.2, .6), seed 125 one (.9): mean = (40 + 90) / 2 = 65 %
  res = [
    R("x", "metaworld", "a", "c1", 100, 0.2),
    R("x", "metaworld", "b", "c1", 100, 0.6),
    R("x", "metaworld", "a", "c1", 125, 0.9, episodes=20),
  ]
  e = tables.summarize(res)
  m, lo, hi, _ = pooled_wilson([(0.25, 10, 50), (0.25, 30, 50), (0.5, 18, 20)])
  assert e.mean == pytest.approx(65.0) == pytest.approx(100 * m)
  assert e.ci == pytest.approx((100 * lo, 100 * hi)) and e.episodes == 120


def test_old_result_files_still_load():
  derived = R("x", "metaworld", "a", "c1", 100, 0.3, counts=False) | {
    "success_curve": [0.1, 0.3],
    "num_eval_episodes": 10,
  }
  e = tables.summarize([derived])
  lo, hi = wilson_interval(3, 10)
  assert e.ci == pytest.approx((100 * lo, 100 * hi)) and e.episodes == 10
  bare = R("x", "metaworld", "a", "c1", 125, 0.5, counts=False)  # no counts at all
  e = tables.summarize([derived, bare])
  assert e.mean == pytest.approx(40.0) and e.ci is None and e.episodes == 0
  assert tables.fmt(e) == "40.0 [n/a] (30.0 / 50.0)"
  # counts that contradict best_success are an error naming the cell
  bad = R("x", "metaworld", "a", "c1", 100, 0.3) | {"eval_successes": [1, 2]}
  with pytest.raises(ValueError, match="bc/x/metaworld/a/c1/demos5/seed100.*disagrees"):
    tables.summarize([bad])
  with pytest.raises(ValueError, match="outside"):
    tables.best_counts(R("x", "metaworld", "a", "c1", 1.0, 1.0) | {"eval_successes": [0, 60]})


def test_fallback_rows_are_marked_in_the_table(tmp_path):
  res = []
  for s in (100, 125):
    res += [
      R("R3M", "metaworld", "drawer-open", "top_cap2", s, 0.5),  # the official checkpoint
      R("r3m", "kitchen", "knob1_on", "left_cap2", s, 0.2),  # this project's R3M
      R("MoCo-v3", "metaworld", "drawer-open", "top_cap2", s, 0.4),
      R("vipro", "metaworld", "drawer-open", "top_cap2", s, 0.6),
    ]
  t = tables.build_table("IV", res)
  r3m = [r for r in t.rows if r[0].startswith("R3M")][0]
  assert r3m[0] == "R3M †" and r3m[-1] == "R3M/r3m"
  assert r3m[1].startswith("20.0 ") and r3m[5].startswith("50.0 ")
  assert len(t.notes) == 1 and t.notes[0].startswith("† R3M: filled from label 'R3M'")
  assert "official R3M" in t.notes[0] and "(columns: MetaWorld BC)" in t.notes[0]
  assert [r[0] for r in t.rows if r[0] != "R3M †"] == ["Scratch", "MoCo-v3", "Vi-PRoM"]
  # Own label present for every column: no marker.
  own = tables.build_table("IV", [r for r in res if r["cell"]["encoder"] != "R3M"])
  assert own.notes == [] and [r[0] for r in own.rows][1] == "R3M"
  # Table I's ImageNet row from the official MoCo-v3 is marked; Table VI's MoCo-v3 row is that
  # checkpoint by definition and is not.
  t1 = tables.build_table("I", res)
  assert t1.rows[0][:2] == ["ResNet-50 †", "ImageNet"] and "official MoCo-v3" in t1.notes[0]
  assert "(columns: MetaWorld)" in t1.notes[0]
  t6 = tables.build_table("VI", res)
  assert t6.notes == [] and "MoCo-v3" in [r[0] for r in t6.rows]
  # Two fallback rows in one table get two markers.
  t3 = tables.build_table("III", res + [R("MAE", "kitchen", "k", "l", 100, 0.1)])
  assert [r[0] for r in t3.rows[:2]] == ["MAE †", "MoCo-v3 ‡"] and len(t3.notes) == 2
  # Markdown and CSV carry the marker and the footnote.
  paths = tables.write_tables(res, str(tmp_path), figure=False)
  md = open(paths["markdown"]).read()
  assert "| R3M † |" in md and "\n† R3M: filled from label 'R3M'" in md
  lines = open(paths["table_IV"]).read().splitlines()
  assert lines[-1].startswith("# † R3M: filled from label 'R3M'")
  rows = list(csv.reader([x for x in lines if not x.startswith("#")]))
  assert [r[0] for r in rows[1:]] == ["Scratch", "R3M †", "MoCo-v3", "Vi-PRoM"]
  ent = list(csv.DictReader(open(paths["entries"])))
  r3m_mw = [
    x for x in ent if x["table"] == "IV" and x["row"] == "R3M" and x["column"] == "MetaWorld BC"
  ]
  assert r3m_mw[0]["fallback"] == "yes" and r3m_mw[0]["label"] == "R3M"
  assert float(r3m_mw[0]["mean"]) == 50.0 and r3m_mw[0]["per_seed"] == "[50.0, 50.0]"
  lo, hi = wilson_interval(50, 100)
  assert float(r3m_mw[0]["ci_low"]) == pytest.approx(100 * lo, abs=1e-4)
  assert float(r3m_mw[0]["ci_high"]) == pytest.approx(100 * hi, abs=1e-4)


def test_every_table_lists_the_paper_numbers_and_fig5(tmp_path):
  res = []
  for lab in ("IN-sup", "MoCo-v3", "vipro"):
    for n in (5, 10, 25):
      for s in (100, 125, 150):
        for suite, task in (("metaworld", "drawer-open"), ("kitchen", "knob1_on")):
          # 0.02 n + (seed - 100) / 250: multiples of 1/50
          res.append(R(lab, suite, task, "cam", s, min(1.0, 0.02 * n + (s - 100) / 250), demos=n))
  paths = tables.write_tables(res, str(tmp_path))
  md = open(paths["markdown"]).read()
  for title in (
    "Table I",
    "Table II",
    "Table III",
    "Table IV",
    "Table V",
    "Table VI",
    "All encoders",
  ):
    assert title in md
  assert "Wilson" in md and "per-seed" in md
  rows = list(csv.reader(open(paths["table_VI"])))
  assert rows[0] == [
    "Method",
    "Franka Kitchen",
    "Franka Kitchen (paper)",
    "MetaWorld",
    "MetaWorld (paper)",
    "labels",
  ]
  by = {r[0]: r for r in rows[1:]}
  assert (
    by["ImageNet Supervised"][2] == "16.5" and by["MDETR"][4] == "59.5" and by["MDETR"][1] == "-"
  )
  # 5 demos: 0.1 + (0, .1, .2) -> mean 20 %, per seed 10 / 20 / 30, pooled 30 of 150 episodes
  lo, hi = wilson_interval(30, 150)
  want = f"20.0 [{100 * lo:.1f}, {100 * hi:.1f}] (10.0 / 20.0 / 30.0)"
  assert by["MoCo-v3"][1] == want and by["Vi-PRoM"][3] == want
  assert open(paths["fig5"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
  curve = tables.demo_curve(res, "bc", "vipro", "metaworld")
  assert sorted(curve) == [5, 10, 25] and curve[25].mean > curve[5].mean
  ns, means, lows, highs = tables.fig5_series(res)["metaworld"]["vipro"]
  assert ns == [5, 10, 25] and means[0] == pytest.approx(20.0)
  assert (lows[0], highs[0]) == pytest.approx((100 * lo, 100 * hi))
  assert all(lo_ < m < hi_ for lo_, m, hi_ in zip(lows, means, highs))


def test_tables_cli(tmp_path):
  d = tmp_path / "run"
  for r in [R("vipro", "metaworld", "drawer-open", "top_cap2", s, 0.5) for s in (100, 125)]:
    protocol.atomic_write_json(protocol.result_path(str(d), protocol.Cell(**r["cell"])), r)
  out = tmp_path / "out"
  p = subprocess.run(
    [sys.executable, "-m", "experiments.tables", f"--results={d}", f"--out={out}", "--no_figure"],
    cwd=os.path.dirname(os.path.dirname(__file__)),
    capture_output=True,
    text=True,
  )
  assert p.returncode == 0, p.stderr[-2000:]
  lo, hi = wilson_interval(50, 100)
  e = f"50.0 [{100 * lo:.1f}, {100 * hi:.1f}] (50.0 / 50.0)"
  assert f'Vi-PRoM,-,43.8,"{e}",63.5,vipro' in open(out / "table_VI.csv").read()
  assert f"| Vi-PRoM | - | 43.8 | {e} | 63.5 | vipro |" in open(out / "tables.md").read()
  p = subprocess.run(
    [sys.executable, "-m", "experiments.tables", f"--results={tmp_path / 'none'}"],
    cwd=os.path.dirname(os.path.dirname(__file__)),
    capture_output=True,
    text=True,
  )
  assert p.returncode != 0 and "not a directory" in p.stderr


def test_brax_ppo_on_mjx_is_its_own_column_with_its_counts():
  """A brax PPO result of the MJX backend (as `brax_ppo.train_and_evaluate` writes it) and a
  native PPO cell of the same task: two columns, neither mixed into the other, the MJX one with an
  interval from its evaluation episodes."""
  native = R("state", "metaworld", "drawer-open", "none", 100, 0.42, demos=0, method="ppo")
  c = protocol.Cell("ppo_mjx", "state", "metaworld", "drawer-open", "none", 0, 0)
  mjx = {
    "cell": c.to_dict(),
    "cell_id": c.cell_id,
    "best_success": 0.25,
    "backend": "mjx",
    "num_eval_episodes": 16,
    "success_curve": [0.0, 0.125, 0.25],
  }
  table = tables.build_all_encoders([native, mjx])
  cols = {h: i for i, h in enumerate(table.header)}
  assert "MetaWorld PPO" in cols and "MetaWorld PPO (MJX backend)" in cols, table.header
  (row,) = [r for r in table.rows if r[0] == "state"]
  assert row[cols["MetaWorld PPO"]].startswith("42.0")
  lo, hi = wilson_interval(4, 16)
  assert row[cols["MetaWorld PPO (MJX backend)"]].startswith(
    f"25.0 [{100 * lo:.1f}, {100 * hi:.1f}]"
  )
