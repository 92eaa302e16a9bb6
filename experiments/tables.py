r"""Merge per-cell results into the paper's Tables I-VI (Markdown + CSV) and Fig. 5 (PNG).

  python -m experiments.tables --results=runs/eval [--results=runs/eval2 ...] [--out=runs/tables] [--num_demos=5] [--csv=cells.csv]

Reads every finished cell JSON under each --results directory (WORKDIR/results/... of
experiments.evaluate; several sweeps/shards may be merged), writes OUT/tables.md, OUT/table_*.csv,
OUT/all_encoders.csv, OUT/per_task.csv, OUT/entries.csv and OUT/fig5.png (default OUT = first
results dir / tables). Entries read ``mean [95 % Wilson interval] (per-seed values)``; rows are
filled by encoder label, and a row filled from an official stand-in checkpoint is marked on its
label with a footnote under the table (see vipro_jax.evaluation.tables).
Offline results (experiments/configs/eval_offline.py) add an "Offline evaluation" section (rows
encoders, columns N demos: held-out MSE with a t-interval over seeds, mean R^2) and offline*.csv.
A result file that does not read (not JSON, another schema version) is an error naming it; each
table ends with a line naming the planned cells it lacks (the sweep's plan in
WORKDIR/config.<method>.json and the grid the results span). ``--csv=PATH`` also writes every
cell as one row of a long-format CSV (method, encoder, suite, task, camera, num_demos, seed,
best_success, num_eval_episodes, heldout_mse, heldout_r2_mean, ...) for pandas or seaborn.
"""

from __future__ import annotations

import os

from absl import app, flags

_RESULTS = flags.DEFINE_multi_string(
  "results", None, "Results directories (experiments.evaluate --workdir)."
)
_OUT = flags.DEFINE_string("out", None, "Output directory (default: RESULTS/tables).")
_NUM_DEMOS = flags.DEFINE_integer(
  "num_demos", 5, "Demo-set size of Tables I-VI (the paper: 5).", lower_bound=1
)
_NO_FIG = flags.DEFINE_bool("no_figure", False, "Skip Fig. 5.")
_CSV = flags.DEFINE_string(
  "csv",
  None,
  "Also write one row per cell (encoder x suite x task x camera x demos x seed, numeric columns) "
  "to this CSV file.",
)
flags.mark_flags_as_required(["results"])


def main(argv):
  from vipro_jax import verbosity

  verbosity.quiet()
  del argv
  from vipro_jax import protocol
  from vipro_jax.evaluation import sweep, tables

  results, seen = [], set()
  for d in _RESULTS.value:
    if not os.path.isdir(d):
      raise app.UsageError(f"--results={d!r} is not a directory")
    for r in protocol.load_results(d):
      if r["cell_id"] in seen:
        raise ValueError(f"cell {r['cell_id']} appears in more than one --results directory")
      seen.add(r["cell_id"])
      results.append(r)
  if not results:
    raise app.UsageError(f"no finished cell results under {_RESULTS.value}")
  if _CSV.value and os.path.isdir(_CSV.value):
    raise app.UsageError(f"--csv={_CSV.value!r} is a directory; give a file name")
  missing = sweep.lacking_cells(_RESULTS.value, results)
  out = _OUT.value or os.path.join(_RESULTS.value[0], "tables")
  paths = tables.write_tables(
    results, out, num_demos=_NUM_DEMOS.value, figure=not _NO_FIG.value, missing=missing
  )
  if _CSV.value:
    paths["csv"] = tables.write_tidy_csv(results, _CSV.value)
  print(open(paths["markdown"]).read())
  print("wrote:", ", ".join(sorted(paths.values())))


if __name__ == "__main__":
  from vipro_jax import cli

  cli.run(main)
