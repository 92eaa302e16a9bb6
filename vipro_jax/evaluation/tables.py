"""The paper's Tables I-VI and Fig. 5 from per-cell result dicts (JSONs): `write_tables(results,
out_dir)` writes Markdown, CSVs and the figure; entries read ``mean [low, high] (per-seed values)``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from vipro_jax.evaluation.intervals import pooled_wilson, t_interval

SUITE_COLUMNS = (("kitchen", "Franka Kitchen"), ("metaworld", "MetaWorld"))

# Labels of official checkpoints that may stand in for a row this project pre-trains itself.
FALLBACKS = {
  "R3M": "the official R3M ResNet-50 checkpoint (trained on Ego4D by R3M's authors), "
  "not R3M pre-trained on EgoNet by this project",
  "MoCo-v3": "the official MoCo-v3 ResNet-50 ImageNet checkpoint (its authors' epochs and "
  "recipe), not MoCo-v3 pre-trained on ImageNet by this project",
  "MAE": "the official MAE ViT-B/16 ImageNet checkpoint (its authors' recipe), "
  "not MAE pre-trained on ImageNet by this project",
}
MARKERS = ("†", "‡", "§", "¶")


class Row(NamedTuple):
  cells: tuple[str, ...]  # the row's first-column texts
  labels: tuple[str, ...]  # encoder labels that fill it, in order of preference
  paper: tuple[float, ...]  # the paper's numbers, one per column
  fallbacks: tuple[str, ...] = ()  # which of ``labels`` are fallbacks (notes in FALLBACKS)


# Column titles of the cell methods; brax's PPO on the MJX scenes is its own column, never mixed
# with the protocol's PPO on the native backend.
METHOD_TITLES = {"bc": "BC", "ppo": "PPO", "ppo_mjx": "PPO (MJX backend)", "offline": "offline"}

# name -> (title, first-column headers, rows, columns [(header, method, suite)])
_KM = [("Franka Kitchen", "bc", "kitchen"), ("MetaWorld", "bc", "metaworld")]
TABLES = {
  "I": (
    "Table I: pre-training datasets (MoCo-v3, ResNet-50)",
    ("Model", "Dataset"),
    [
      Row(
        ("ResNet-50", "ImageNet"), ("mocov3-r50-imagenet", "MoCo-v3"), (31.1, 54.1), ("MoCo-v3",)
      ),
      Row(("ResNet-50", "EgoNet"), ("mocov3-r50-egonet",), (40.5, 61.2)),
    ],
    _KM,
  ),
  "II": (
    "Table II: model architectures (MoCo-v3, EgoNet)",
    ("Model", "Dataset"),
    [
      Row(("ResNet-34", "EgoNet"), ("mocov3-r34-egonet",), (22.6, 52.4)),
      Row(("ResNet-50", "EgoNet"), ("mocov3-r50-egonet",), (40.5, 61.2)),
      Row(("ResNet-101", "EgoNet"), ("mocov3-r101-egonet",), (40.0, 61.6)),
    ],
    _KM,
  ),
  "III": (
    "Table III: pre-training methods",
    ("Learning method", "Dataset"),
    [
      Row(("MAE", "ImageNet"), ("mae-imagenet", "MAE"), (11.4, 50.3), ("MAE",)),
      Row(("MoCo-v3", "ImageNet"), ("mocov3-r50-imagenet", "MoCo-v3"), (31.1, 54.1), ("MoCo-v3",)),
      Row(("MAE", "EgoNet"), ("mae-egonet",), (18.0, 49.8)),
      Row(("MoCo-v3", "EgoNet"), ("mocov3-r50-egonet",), (40.5, 61.2)),
    ],
    _KM,
  ),
  "IV": (
    "Table IV: comparison with the state of the art (ResNet-50, EgoNet)",
    ("Method",),
    [
      Row(("Scratch",), ("scratch",), (22.3, 15.2, 26.5, 28.8)),
      Row(("R3M",), ("r3m", "R3M"), (27.4, 18.3, 61.7, 38.6), ("R3M",)),
      Row(("MoCo-v3",), ("mocov3-r50-egonet", "mocov3"), (40.5, 36.8, 61.2, 43.6)),
      Row(("Vi-PRoM",), ("vipro", "Vi-PRoM"), (43.8, 39.5, 63.5, 46.8)),
    ],
    [
      ("Kitchen BC", "bc", "kitchen"),
      ("Kitchen PPO", "ppo", "kitchen"),
      ("MetaWorld BC", "bc", "metaworld"),
      ("MetaWorld PPO", "ppo", "metaworld"),
    ],
  ),
  "V": (
    "Table V: ablation (CL = contrastive, VS = visual semantics, TD = temporal dynamics)",
    ("CL", "VS", "TD"),
    [
      Row(("x", "", ""), ("mocov3-r50-egonet", "vipro-cl"), (40.5, 61.2)),
      Row(("x", "x", ""), ("vipro-cl+vs",), (43.2, 62.0)),
      Row(("x", "", "x"), ("vipro-cl+td",), (40.7, 62.6)),
      Row(("x", "x", "x"), ("vipro", "Vi-PRoM"), (43.8, 63.5)),
    ],
    _KM,
  ),
  "VI": (
    "Table VI: official models",
    ("Method",),
    [
      Row(("ImageNet Supervised",), ("IN-sup",), (16.5, 51.9)),
      Row(("MDETR",), ("MDETR",), (19.8, 59.5)),
      Row(("CLIP",), ("CLIP",), (11.0, 53.0)),
      Row(("MAE",), ("MAE",), (11.4, 50.3)),
      Row(("MVP",), ("MVP",), (11.4, 53.2)),
      Row(("MoCo-v3",), ("MoCo-v3",), (31.1, 54.1)),
      Row(("Vi-PRoM",), ("Vi-PRoM", "vipro"), (43.8, 63.5)),
    ],
    _KM,
  ),
}


class Table(NamedTuple):
  title: str
  header: list[str]
  rows: list[list[str]]
  notes: Sequence[str] = ()  # footnote lines printed under the table


@dataclasses.dataclass(frozen=True)
class Entry:
  """One table entry: success rates in percent."""

  mean: float
  per_seed: tuple[tuple[int, float], ...]  # (seed, score), increasing seed
  ci: tuple[float, float] | None  # 95 % interval; None when a cell has no episode counts
  episodes: int  # episodes at the cells' best evaluation points (0 when unknown)
  cells: int

  @property
  def num_seeds(self) -> int:
    """Returns: how many seeds the entry averages."""
    return len(self.per_seed)


# ---------------------------------------------------------------------------------- cell counts
def best_counts(result: dict) -> tuple[int, int] | None:
  """(successes, episodes) at a cell's best evaluation point; None when the file has no counts.

  Args:
    result: one cell's result dict (``protocol.read_result``).

  Returns:
    The counts from ``eval_successes``/``eval_episodes``, else derived from ``success_curve`` and
    ``num_eval_episodes`` (each point a multiple of 1/episodes), else None.

  Raises:
    ValueError naming the cell when the counts contradict ``best_success``.
  """
  cid = result.get("cell_id", "?")
  best = float(result["best_success"])
  if result.get("eval_successes") is not None and result.get("eval_episodes") is not None:
    k = np.asarray(result["eval_successes"], np.int64)
    n = np.asarray(result["eval_episodes"], np.int64)
    if k.shape != n.shape or k.ndim != 1 or len(k) == 0 or np.any(n <= 0):
      raise ValueError(
        f"result {cid}: eval_successes {k.tolist()} / eval_episodes {n.tolist()} are not "
        "matching non-empty lists with positive episode counts"
      )
    if np.any((k < 0) | (k > n)):
      raise ValueError(f"result {cid}: eval_successes {k.tolist()} outside [0, episodes]")
  elif result.get("success_curve") and result.get("num_eval_episodes"):
    n_ep = int(result["num_eval_episodes"])
    curve = np.asarray(result["success_curve"], np.float64)
    k = np.round(curve * n_ep).astype(np.int64)
    if np.any(np.abs(k / n_ep - curve) > 1e-4):
      return None  # not a plain success fraction over num_eval_episodes: no counts to trust
    n = np.full_like(k, n_ep)
  else:
    return None
  rates = k / n
  i = int(np.argmax(rates))
  if abs(rates[i] - best) > 1e-4:
    raise ValueError(
      f"result {cid}: best_success {best} disagrees with the best of its evaluation counts "
      f"({int(k[i])}/{int(n[i])})"
    )
  return int(k[i]), int(n[i])


# --------------------------------------------------------------------------------------- entries
def select(
  results: Iterable[dict],
  method: str,
  label: str,
  suite: str,
  num_demos: int | None,
  task: str | None = None,
) -> list[dict]:
  """The results of one table entry.

  Args:
    results: per-cell result dicts.
    method: ``"bc"`` or ``"ppo"``.
    label: encoder label.
    suite: suite.
    num_demos: demo-set size (PPO cells ignore it; None: any).
    task: one task (None: every task).

  Returns:
    The matching result dicts.
  """
  out = []
  for r in results:
    c = r["cell"]
    if (
      c["method"] != method
      or c["encoder"] != label
      or c["suite"] != suite
      or (num_demos is not None and method == "bc" and int(c["num_demos"]) != int(num_demos))
      or (task is not None and c["task"] != task)
    ):
      continue
    out.append(r)
  return out


def per_seed_scores(
  results: Iterable[dict],
  method: str,
  label: str,
  suite: str,
  num_demos: int | None,
  task: str | None = None,
) -> dict[int, float]:
  """Per-seed scores of one entry.

  Args:
    results, method, label, suite, num_demos, task: as in `select`.

  Returns:
    ``{seed: mean best success (percent) over the (task, camera) cells of that seed}``.
  """
  acc: dict[int, list[float]] = {}
  for r in select(results, method, label, suite, num_demos, task):
    acc.setdefault(int(r["cell"]["seed"]), []).append(100.0 * float(r["best_success"]))
  return {s: float(np.mean(v)) for s, v in sorted(acc.items())}


def summarize(cells: Sequence[dict]) -> Entry | None:
  """The entry of a set of cell results: mean over seeds of per-seed cell means, interval.

  Args:
    cells: result dicts (one entry's worth, e.g. from ``select``).

  Returns:
    An ``Entry`` (None for no cells). Each cell weighs 1 / (seeds x cells of its seed), as in the
    mean; the interval is ``pooled_wilson`` over those weights and the best-point counts.
  """
  if not cells:
    return None
  by_seed: dict[int, list[dict]] = {}
  for r in cells:
    by_seed.setdefault(int(r["cell"]["seed"]), []).append(r)
  seeds = sorted(by_seed)
  per_seed = tuple(
    (s, float(np.mean([100.0 * float(r["best_success"]) for r in by_seed[s]]))) for s in seeds
  )
  mean = float(np.mean([v for _, v in per_seed]))
  parts, complete = [], True
  for s in seeds:
    for r in by_seed[s]:
      kn = best_counts(r)
      if kn is None:
        complete = False
        break
      parts.append((1.0 / (len(seeds) * len(by_seed[s])), kn[0], kn[1]))
  ci, episodes = None, 0
  if complete:
    _, lo, hi, _ = pooled_wilson(parts)
    ci = (100.0 * lo, 100.0 * hi)
    episodes = int(sum(n for _, _, n in parts))
  return Entry(mean=mean, per_seed=per_seed, ci=ci, episodes=episodes, cells=len(cells))


def fmt(e: Entry | None) -> str:
  """An entry as text: ``43.8 [38.1, 49.6] (42.0 / 44.1 / 45.3)``.

  Args:
    e: an `Entry` or None.

  Returns:
    The text; ``-`` for no entry, ``[n/a]`` without an interval, ``(1 seed)`` for one seed.
  """
  if e is None:
    return "-"
  ci = f"[{e.ci[0]:.1f}, {e.ci[1]:.1f}]" if e.ci is not None else "[n/a]"
  seeds = " / ".join(f"{v:.1f}" for _, v in e.per_seed) if e.num_seeds > 1 else "1 seed"
  return f"{e.mean:.1f} {ci} ({seeds})"


def _entry(results, labels: Sequence[str], method: str, suite: str, num_demos):
  present = {r["cell"]["encoder"] for r in results}
  for lab in labels:
    if lab in present:
      e = summarize(select(results, method, lab, suite, num_demos))
      if e is not None:
        return e, lab
  return None, None


def _table_entries(name: str, results: list[dict], num_demos: int):
  """[(row, [(column header, Entry | None, label | None)])] of table ``name``."""
  _, _, rows, cols = TABLES[name]
  return [
    (row, [(h, *_entry(results, row.labels, m, s, num_demos)) for h, m, s in cols]) for row in rows
  ]


def build_table(name: str, results: list[dict], num_demos: int = 5) -> Table:
  """One of the paper's tables from the results.

  Rows are encoder labels given at evaluation time (``--label``); each row lists the labels that
  fill it (``TABLES``), the first present wins. A row filled from a fallback label (an official
  checkpoint standing in for a model this project pre-trains, ``FALLBACKS``) carries a marker and
  a footnote naming the checkpoint and the columns. Missing rows show "-" next to the paper's
  number.

  Args:
    name: a key of ``TABLES``.
    results: per-cell result dicts.
    num_demos: the demonstration-set size of BC cells (the paper's default 5).

  Returns:
    A `Table`: each row [row cells..., ours, paper, ours, paper, ..., labels], and footnotes.
  """
  title, first, _, cols = TABLES[name]
  header = list(first)
  for h, _, _ in cols:
    header += [h, f"{h} (paper)"]
  header.append("labels")
  out, notes, marker_of = [], [], {}
  for row, entries in _table_entries(name, results, num_demos):
    line = list(row.cells)
    used = set()
    fallback_cols: dict[str, list[str]] = {}
    for (h, e, lab), p in zip(entries, row.paper):
      if lab:
        used.add(lab)
        if lab in row.fallbacks:
          fallback_cols.setdefault(lab, []).append(h)
      line += [fmt(e), f"{p:.1f}"]
    for lab, hs in sorted(fallback_cols.items()):
      key = (lab, tuple(row.cells))
      marker_of[key] = MARKERS[len(marker_of) % len(MARKERS)] * (1 + len(marker_of) // len(MARKERS))
      line[0] = f"{line[0]} {marker_of[key]}"
      notes.append(
        f"{marker_of[key]} {' '.join(c for c in row.cells if c)}: filled from label {lab!r}, "
        f"{FALLBACKS[lab]} (columns: {', '.join(hs)})."
      )
    line.append(
      "/".join(sorted(used)) if used else "(" + " or ".join(row.labels) + ": not evaluated)"
    )
    out.append(line)
  return Table(title, header, out, notes)


def _demo_sizes(results, method, label):
  return sorted(
    {
      int(r["cell"]["num_demos"])
      for r in results
      if r["cell"]["encoder"] == label and r["cell"]["method"] == method
    }
  )


def build_all_encoders(results: list[dict], num_demos: int | None = None) -> Table:
  """Every (encoder, demo-set size) found; BC and PPO columns per suite.

  Args:
    results: per-cell result dicts.
    num_demos: not used (every demo-set size found is listed); accepted like the other builders.

  Returns:
    A `Table`.
  """
  labels = sorted({r["cell"]["encoder"] for r in results})
  methods = sorted({r["cell"]["method"] for r in results})
  header = ["Encoder", "Demos"] + [
    f"{t} {METHOD_TITLES.get(m, m.upper())}" for m in methods for _, t in SUITE_COLUMNS
  ]
  rows = []
  for lab in labels:
    sizes = sorted({n for m in methods for n in _demo_sizes(results, m, lab) if m == "bc"}) or [
      None
    ]
    for n in sizes:
      rows.append(
        [lab, "-" if n is None else str(n)]
        + [fmt(summarize(select(results, m, lab, s, n))) for m in methods for s, _ in SUITE_COLUMNS]
      )
  return Table("All encoders (every demo-set size found; PPO uses no demos)", header, rows)


def build_per_task(results: list[dict], num_demos: int | None = None) -> Table:
  """One row per (method, encoder, suite, task, demo-set size) found.

  Args:
    results: per-cell result dicts.
    num_demos: not used (every demo-set size found is listed); accepted like the other builders.

  Returns:
    A `Table` of success %, seeds and cameras.
  """
  keys = sorted(
    {
      (
        r["cell"]["method"],
        r["cell"]["encoder"],
        r["cell"]["suite"],
        r["cell"]["task"],
        int(r["cell"]["num_demos"]),
      )
      for r in results
    }
  )
  header = ["Method", "Encoder", "Suite", "Task", "Demos", "Success %", "Seeds", "Cameras"]
  rows = []
  for m, lab, s, t, n in keys:
    sel = select(results, m, lab, s, n, task=t)
    e = summarize(sel)
    if e is None:
      continue
    cams = sorted({r["cell"]["camera"] for r in sel})
    rows.append([m, lab, s, t, str(n), fmt(e), str(e.num_seeds), ",".join(cams)])
  return Table("Per task (mean over seeds of the camera mean)", header, rows)


def build_entries(results: list[dict], num_demos: int = 5) -> Table:
  """One line per entry of Tables I-VI, in numbers (for plotting or other tools).

  Args:
    results: per-cell result dicts.
    num_demos: demo-set size of the BC entries.

  Returns:
    A `Table` (mean, interval, per-seed values, episodes, source per entry).
  """
  header = [
    "table",
    "row",
    "column",
    "label",
    "fallback",
    "mean",
    "ci_low",
    "ci_high",
    "seeds",
    "per_seed",
    "episodes",
    "cells",
    "paper",
  ]
  rows = []
  for name in TABLES:
    for row, entries in _table_entries(name, results, num_demos):
      for (h, e, lab), p in zip(entries, row.paper):
        rows.append(
          [
            name,
            " / ".join(c for c in row.cells if c),
            h,
            lab or "",
            "yes" if lab in row.fallbacks else "",
            "" if e is None else f"{e.mean:.4f}",
            "" if e is None or e.ci is None else f"{e.ci[0]:.4f}",
            "" if e is None or e.ci is None else f"{e.ci[1]:.4f}",
            "" if e is None else " ".join(str(s) for s, _ in e.per_seed),
            "" if e is None else json.dumps([round(v, 4) for _, v in e.per_seed]),
            "" if e is None or e.ci is None else str(e.episodes),
            "" if e is None else str(e.cells),
            f"{p:.1f}",
          ]
        )
  return Table("Entries of Tables I-VI", header, rows)


def to_markdown(title, header, rows, notes: Sequence[str] = ()) -> str:
  """A Markdown table under a ``###`` title, footnotes below.

  Args:
    title: heading.
    header: column names.
    rows: lists of cells.
    notes: footnotes.

  Returns:
    The Markdown text.
  """
  lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
  if notes:
    lines += [""] + [f"{n}  " for n in notes]
  return "\n".join(lines) + "\n"


def to_csv(header, rows, notes: Sequence[str] = ()) -> str:
  """CSV text; footnotes follow as lines starting with ``# `` (``pandas.read_csv(comment="#")``).

  Args:
    header: column names.
    rows: lists of cells.
    notes: footnotes.

  Returns:
    The CSV text.
  """
  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(header)
  w.writerows(rows)
  for n in notes:
    buf.write("# " + n.replace("\n", " ") + "\n")
  return buf.getvalue()


def demo_curve(results, method, label, suite) -> dict[int, Entry]:
  """One Fig. 5 curve.

  Args:
    results: per-cell result dicts.
    method: ``"bc"``.
    label: encoder label.
    suite: suite.

  Returns:
    ``{num_demos: Entry}``.
  """
  ns = sorted(
    {
      int(r["cell"]["num_demos"])
      for r in results
      if r["cell"]["encoder"] == label
      and r["cell"]["suite"] == suite
      and r["cell"]["method"] == method
    }
  )
  return {n: summarize(select(results, method, label, suite, n)) for n in ns}


def fig5_series(results: list[dict], labels: Sequence[str] | None = None) -> dict:
  """Fig. 5's data.

  Args:
    results: per-cell result dicts.
    labels: encoder labels (default every BC label found).

  Returns:
    ``{suite: {label: (demos, means, lows, highs)}}`` (NaN: no interval).
  """
  labels = (
    sorted({r["cell"]["encoder"] for r in results if r["cell"]["method"] == "bc"})
    if labels is None
    else list(labels)
  )
  out = {}
  for suite, _ in SUITE_COLUMNS:
    out[suite] = {}
    for lab in labels:
      curve = {n: e for n, e in demo_curve(results, "bc", lab, suite).items() if e is not None}
      if not curve:
        continue
      ns = sorted(curve)
      lo = [curve[n].ci[0] if curve[n].ci else np.nan for n in ns]
      hi = [curve[n].ci[1] if curve[n].ci else np.nan for n in ns]
      out[suite][lab] = (ns, [curve[n].mean for n in ns], lo, hi)
  return out


def plot_fig5(results: list[dict], path: str, labels: Sequence[str] | None = None) -> None:
  """Success vs demonstrations, error bars = the entries' 95 % intervals (matplotlib Agg).

  Args:
    results: per-cell result dicts.
    path: output image.
    labels: encoder labels (default every BC label found).

  Returns:
    None.
  """
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  series = fig5_series(results, labels)
  fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
  for ax, (suite, name) in zip(axes, SUITE_COLUMNS):
    labs = list(series[suite])
    for i, lab in enumerate(labs):
      ns, means, lo, hi = series[suite][lab]
      m = np.asarray(means)
      err = np.stack([m - np.asarray(lo), np.asarray(hi) - m])
      dodge = 0.3 * (i - (len(labs) - 1) / 2)  # side by side, so overlapping bars stay readable
      x = np.asarray(ns, np.float64) + dodge
      ax.errorbar(x, m, yerr=np.nan_to_num(err), marker="o", capsize=3, label=lab)
    ax.set_title(name)
    ax.set_xlabel("number of demonstrations")
    ax.set_ylabel("success rate (%), 95 % interval")
    ax.set_xticks([5, 10, 25])
    ax.set_xlim(3, 27)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
      ax.legend(fontsize=8)
  fig.suptitle("Fig. 5: success vs demonstrations")
  fig.tight_layout()
  fig.savefig(path, dpi=120, metadata={"Software": None})
  plt.close(fig)


LEGEND = (
  "Success rate (%) of the best evaluation point per cell, averaged over tasks and cameras, then "
  "over seeds. Each entry: `mean [95 % interval] (per-seed values, increasing seed)`. The "
  "interval is a Wilson score interval over the evaluation episodes of each cell's best "
  "evaluation point, pooled over the entry's cells; it covers episode sampling, not the choice "
  "of the best point nor training seeds (see the per-seed values). `[n/a]`: some of the entry's "
  "result files carry no episode counts. '(paper)' columns are the paper's numbers; a marker "
  "on a row label means an official checkpoint stood in for that row (footnote under the table)."
)


# ---------------------------------------------------------------------------- offline tables
OFFLINE = "offline"

OFFLINE_LEGEND = (
  "Offline evaluation: held-out action MSE of the protocol's BC trained on N demonstrations "
  "(the final policy; lower is better). Each entry: `mean MSE [95 % interval] (per-seed values, "
  "increasing seed); R² mean`. The interval is a Student-t interval over training seeds (it "
  "covers seed-to-seed variation of training; the held-out episodes are one fixed set, the same "
  "for every encoder, so their sampling is not in it); `[n/a]` with one seed. R² is the mean over "
  "action dimensions of 1 - SSE/SST on the held-out steps (SST around the held-out mean; "
  "dimensions constant there are left out), averaged over seeds."
)


@dataclasses.dataclass(frozen=True)
class OfflineEntry:
  """One offline table entry: held-out MSE over seeds and the mean R^2."""

  mse: float
  ci: tuple[float, float] | None  # 95 % t-interval over seeds, cut at 0; None with one seed
  per_seed: tuple[tuple[int, float], ...]  # (seed, MSE), increasing seed
  r2: float | None  # mean over seeds of the cells' mean R^2 (None: undefined everywhere)
  per_seed_r2: tuple[tuple[int, float | None], ...]
  cells: int


def summarize_offline(cells: Sequence[dict]) -> OfflineEntry | None:
  """The entry of a set of offline cell results (one per seed, usually).

  Args:
    cells: offline result dicts of one (encoder, demo set, camera, N).

  Returns:
    An `OfflineEntry` (None for no cells): per seed, the mean over that seed's cells of the
    held-out MSE and R^2; the entry is the mean over seeds with a t-interval over them.
  """
  if not cells:
    return None
  by_seed: dict[int, list[dict]] = {}
  for r in cells:
    by_seed.setdefault(int(r["cell"]["seed"]), []).append(r)
  per_seed, per_r2 = [], []
  for s in sorted(by_seed):
    per_seed.append((s, float(np.mean([float(r["heldout"]["mse"]) for r in by_seed[s]]))))
    r2s = [r["heldout"].get("r2_mean") for r in by_seed[s]]
    r2s = [float(v) for v in r2s if v is not None]
    per_r2.append((s, float(np.mean(r2s)) if r2s else None))
  t = t_interval([v for _, v in per_seed], low=0.0)  # a squared error is never negative
  defined = [v for _, v in per_r2 if v is not None]
  return OfflineEntry(
    mse=float(np.mean([v for _, v in per_seed])),
    ci=None if t is None else (t[1], t[2]),
    per_seed=tuple(per_seed),
    r2=float(np.mean(defined)) if defined else None,
    per_seed_r2=tuple(per_r2),
    cells=len(cells),
  )


def fmt_offline(e: OfflineEntry | None) -> str:
  """An offline entry as text: ``0.0123 [0.0101, 0.0145] (0.011 / 0.0125 / 0.0134); R² 0.62``.

  Args:
    e: an `OfflineEntry` or None.

  Returns:
    The text; ``-`` for no entry.
  """
  if e is None:
    return "-"
  ci = f"[{e.ci[0]:.4g}, {e.ci[1]:.4g}]" if e.ci is not None else "[n/a]"
  seeds = " / ".join(f"{v:.4g}" for _, v in e.per_seed) if len(e.per_seed) > 1 else "1 seed"
  r2 = "n/a" if e.r2 is None else f"{e.r2:.3f}"
  return f"{e.mse:.4g} {ci} ({seeds}); R² {r2}"


def _offline_keys(results):
  """{(suite, task): (sorted (encoder, camera) rows, sorted N)} of the offline results."""
  out: dict[tuple, tuple[set, set]] = {}
  for r in results:
    c = r["cell"]
    rows, ns = out.setdefault((c["suite"], c["task"]), (set(), set()))
    rows.add((c["encoder"], c["camera"]))
    ns.add(int(c["num_demos"]))
  return {k: (sorted(v[0]), sorted(v[1])) for k, v in sorted(out.items())}


def _offline_select(results, suite, task, encoder, camera, n):
  return [
    r
    for r in results
    if (r["cell"]["suite"], r["cell"]["task"], r["cell"]["encoder"], r["cell"]["camera"])
    == (suite, task, encoder, camera)
    and int(r["cell"]["num_demos"]) == n
  ]


def build_offline_tables(results: list[dict]) -> list[Table]:
  """One table per demo set: rows (encoder, camera), columns N demonstrations.

  Args:
    results: offline result dicts (``cell.method == "offline"``).

  Returns:
    The `Table` list (empty without offline results).
  """
  tables = []
  for (suite, task), (rows, ns) in _offline_keys(results).items():
    header = ["Encoder", "Camera"] + [f"N={n}" for n in ns]
    lines = [
      [enc, cam]
      + [
        fmt_offline(summarize_offline(_offline_select(results, suite, task, enc, cam, n)))
        for n in ns
      ]
      for enc, cam in rows
    ]
    held = sorted(
      {
        len(r.get("heldout_episodes", []))
        for r in results
        if r["cell"]["suite"] == suite and r["cell"]["task"] == task
      }
    )
    title = f"Offline: {suite}/{task}, held-out action MSE (held-out episodes: {'/'.join(map(str, held))})"
    tables.append(Table(title, header, lines))
  return tables


def build_offline_entries(results: list[dict]) -> Table:
  """Every offline entry in numbers, one line each (for plotting or other tools).

  Args:
    results: offline result dicts.

  Returns:
    A `Table`.
  """
  header = [
    "suite",
    "task",
    "encoder",
    "camera",
    "num_demos",
    "mse_mean",
    "ci_low",
    "ci_high",
    "seeds",
    "per_seed_mse",
    "r2_mean",
    "per_seed_r2",
    "cells",
  ]
  rows = []
  for (suite, task), (keys, ns) in _offline_keys(results).items():
    for enc, cam in keys:
      for n in ns:
        e = summarize_offline(_offline_select(results, suite, task, enc, cam, n))
        if e is None:
          continue
        rows.append(
          [
            suite,
            task,
            enc,
            cam,
            str(n),
            f"{e.mse:.6g}",
            "" if e.ci is None else f"{e.ci[0]:.6g}",
            "" if e.ci is None else f"{e.ci[1]:.6g}",
            " ".join(str(s) for s, _ in e.per_seed),
            json.dumps([round(v, 6) for _, v in e.per_seed]),
            "" if e.r2 is None else f"{e.r2:.6g}",
            json.dumps([None if v is None else round(v, 6) for _, v in e.per_seed_r2]),
            str(e.cells),
          ]
        )
  return Table("Offline entries", header, rows)


MAX_LISTED = 8  # cell ids named in a "lacks" line; the rest are counted


def lacking_note(missing: Sequence[dict], keep=lambda c: True) -> list[str]:
  """The line under a table naming the planned cells it lacks (no result file).

  Args:
    missing: the planned cells without a result (``Cell.to_dict()`` form with ``cell_id``).
    keep: which of them feed this table (a predicate on such a dict).

  Returns:
    ``[]`` when none is lacking, else one line.
  """
  ids = sorted(c["cell_id"] for c in missing if keep(c))
  if not ids:
    return []
  more = f" (and {len(ids) - MAX_LISTED} more)" if len(ids) > MAX_LISTED else ""
  return [
    f"Lacks {len(ids)} planned cell{'s' if len(ids) > 1 else ''} (no result file): "
    + ", ".join(ids[:MAX_LISTED])
    + more
    + "."
  ]


def _paper_table_feeds(name: str, num_demos: int):
  _, _, rows, cols = TABLES[name]
  labels = {lab for row in rows for lab in row.labels}
  columns = {(m, s) for _, m, s in cols}
  return lambda c: (
    (c["method"], c["suite"]) in columns
    and c["encoder"] in labels
    and (c["method"] != "bc" or int(c["num_demos"]) == int(num_demos))
  )


TIDY_COLUMNS = (
  "method",
  "encoder",
  "suite",
  "task",
  "camera",
  "num_demos",
  "seed",
  "best_success",
  "num_eval_episodes",
  "heldout_mse",
  "heldout_r2_mean",
  "encoder_spec",
  "cell_id",
)


def tidy_rows(results: Sequence[dict]) -> list[dict]:
  """One row per cell result (encoder x suite x task x camera x demos x seed), long format.

  Args:
    results: cell result dicts.

  Returns:
    Dicts with `TIDY_COLUMNS`: the cell's fields, ``best_success`` (0-1; BC and PPO),
    ``num_eval_episodes``, ``heldout_mse`` and ``heldout_r2_mean`` (offline); None where a
    kind has no such number.
  """
  out = []
  for r in sorted(results, key=lambda r: r["cell_id"]):
    c, held = r["cell"], r.get("heldout") or {}
    out.append(
      {
        **{k: c[k] for k in ("method", "encoder", "suite", "task", "camera")},
        "num_demos": int(c["num_demos"]),
        "seed": int(c["seed"]),
        "best_success": r.get("best_success"),
        "num_eval_episodes": r.get("num_eval_episodes"),
        "heldout_mse": held.get("mse"),
        "heldout_r2_mean": held.get("r2_mean"),
        "encoder_spec": r.get("encoder_spec"),
        "cell_id": r["cell_id"],
      }
    )
  return out


def write_tidy_csv(results: Sequence[dict], path: str) -> str:
  """Writes `tidy_rows` as CSV (empty where a kind has no such number; ``pandas.read_csv`` and
  seaborn read it as it is).

  Args:
    results: cell result dicts.
    path: the CSV file.

  Returns:
    ``path``.
  """
  parent = os.path.dirname(os.path.abspath(path))
  os.makedirs(parent, exist_ok=True)
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(TIDY_COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in tidy_rows(results):
      w.writerow({k: "" if v is None else v for k, v in row.items()})
  return path


def write_offline_tables(
  results: list[dict], out_dir: str, missing: Sequence[dict] = ()
) -> tuple[list[str], dict]:
  """Writes ``offline.csv`` (the tables' entries, long form) and ``offline_<k>.csv`` per table.

  Args:
    results: offline result dicts.
    out_dir: output directory.
    missing: planned offline cells without a result (`lacking_note`); each table names its own,
      the section's head those of a demo set with no table.

  Returns:
    (Markdown parts, ``{name: path}``).
  """
  parts, paths = ["## Offline evaluation\n", OFFLINE_LEGEND + "\n"], {}
  keys = set(_offline_keys(results))
  parts += [n + "\n" for n in lacking_note(missing, lambda c: (c["suite"], c["task"]) not in keys)]
  for k, (key, t) in enumerate(zip(sorted(keys), build_offline_tables(results))):
    t = t._replace(
      notes=[*t.notes, *lacking_note(missing, lambda c, key=key: (c["suite"], c["task"]) == key)]
    )
    parts.append(to_markdown(t.title, t.header, t.rows, t.notes))
    p = os.path.join(out_dir, f"offline_{k}.csv")
    with open(p, "w") as f:
      f.write(to_csv(t.header, t.rows, t.notes))
    paths[f"offline_{k}"] = p
  ent = build_offline_entries(results)
  paths["offline"] = os.path.join(out_dir, "offline.csv")
  with open(paths["offline"], "w") as f:
    f.write(to_csv(ent.header, ent.rows))
  return parts, paths


def write_tables(
  results: list[dict],
  out_dir: str,
  num_demos: int = 5,
  figure: bool = True,
  missing: Sequence[dict] = (),
) -> dict:
  """Writes every table and the figure.

  Metric (the paper's): per cell the best success over its evaluation points; a seed's score for a
  suite is the mean over that suite's tasks and cameras; an entry is the mean over the seeds
  present, in percent. ``[low, high]`` is the 95 % Wilson interval over the evaluation episodes of
  each cell's best point, pooled over the entry's cells (``[n/a]`` for a file without counts); the
  per-seed values are in increasing seed order. Output depends only on the set of results, so a
  resumed sweep gives the same files as an uninterrupted one.

  Args:
    results: per-cell result dicts.
    out_dir: output directory.
    num_demos: the demonstration-set size of BC cells in Tables I-VI.
    figure: also write ``fig5.png`` (success vs demonstrations, matplotlib Agg).
    missing: planned cells without a result (dicts with the cell's fields and ``cell_id``, e.g.
      `vipro_jax.evaluation.sweep.lacking_cells`): each table ends with a line naming those it
      would show (`lacking_note`).

  Returns:
    ``{name: path}`` of ``tables.md``, one CSV per table (``table_I.csv`` ... ``table_VI.csv``,
    ``all_encoders.csv``, ``per_task.csv``), ``entries.csv`` (one line per entry) and ``fig5.png``.
    CSV footnotes are lines starting with ``#``. Offline results (``method == "offline"``) go to
    their own section (`write_offline_tables`: ``offline.csv``, ``offline_<k>.csv``); with only
    offline results the simulator tables and figure are not written.
  """
  os.makedirs(out_dir, exist_ok=True)
  results = sorted(results, key=lambda r: r["cell_id"])
  offline = [r for r in results if r["cell"]["method"] == OFFLINE]
  results = [r for r in results if r["cell"]["method"] != OFFLINE]
  n = len(missing)
  lacking = f"; {n} planned cell{'s have' if n > 1 else ' has'} no result" if n else ""
  parts = [f"# Results ({len(results) + len(offline)} cells{lacking})\n"]
  paths = {}
  off_missing = [c for c in missing if c["method"] == OFFLINE]
  if offline or off_missing:
    off_parts, off_paths = write_offline_tables(offline, out_dir, off_missing)
    parts += off_parts
    paths.update(off_paths)
  if not results:
    md = os.path.join(out_dir, "tables.md")
    with open(md, "w") as f:
      f.write("\n".join(parts))
    paths["markdown"] = md
    return paths
  parts.append(LEGEND + "\n")
  built = [(f"table_{n}", build_table(n, results, num_demos)) for n in TABLES]
  built += [
    ("all_encoders", build_all_encoders(results, num_demos)),
    ("per_task", build_per_task(results, num_demos)),
  ]
  sim_missing = [c for c in missing if c["method"] != OFFLINE]
  feeds = {f"table_{n}": _paper_table_feeds(n, num_demos) for n in TABLES}
  for name, t in built:
    t = t._replace(notes=[*t.notes, *lacking_note(sim_missing, feeds.get(name, lambda c: True))])
    parts.append(to_markdown(t.title, t.header, t.rows, t.notes))
    p = os.path.join(out_dir, f"{name}.csv")
    with open(p, "w") as f:
      f.write(to_csv(t.header, t.rows, t.notes))
    paths[name] = p
  ent = build_entries(results, num_demos)
  paths["entries"] = os.path.join(out_dir, "entries.csv")
  with open(paths["entries"], "w") as f:
    f.write(to_csv(ent.header, ent.rows))
  md = os.path.join(out_dir, "tables.md")
  with open(md, "w") as f:
    f.write("\n".join(parts))
  paths["markdown"] = md
  if figure:
    fig = os.path.join(out_dir, "fig5.png")
    plot_fig5(results, fig)
    paths["fig5"] = fig
  return paths
