"""95 % intervals: Wilson score intervals for success rates over evaluation episodes, and
Student-t intervals for a mean over seeds.

``wilson_interval(k, n)`` for one binomial proportion; ``pooled_wilson(parts)`` for a weighted
mean of cell proportions (a table entry), via the effective number of episodes of that mean;
``t_interval(values)`` for the mean of per-seed values (offline action error).
"""

from __future__ import annotations

import math
from typing import Iterable

Z95 = 1.959963984540054  # the 0.975 quantile of the standard normal


def wilson_interval(successes: float, episodes: float, z: float = Z95) -> tuple[float, float]:
  """Wilson score interval of a success rate.

  Args:
    successes: number of successful episodes (a real number is accepted: effective counts).
    episodes: number of episodes, > 0.
    z: normal quantile (1.96 for 95 %).

  Returns:
    (low, high) in [0, 1].
  """
  n, k = float(episodes), float(successes)
  if not n > 0:
    raise ValueError(f"wilson_interval: episodes must be > 0, got {episodes!r}")
  if not -1e-9 <= k <= n + 1e-9:
    raise ValueError(f"wilson_interval: successes {successes!r} not in [0, episodes={episodes!r}]")
  p = min(max(k / n, 0.0), 1.0)
  z2 = z * z
  denom = 1.0 + z2 / n
  centre = (p + z2 / (2 * n)) / denom
  half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
  return max(0.0, centre - half), min(1.0, centre + half)


def pooled_wilson(
  parts: Iterable[tuple[float, float, float]], z: float = Z95
) -> tuple[float, float, float, float]:
  """Wilson interval of the weighted mean ``sum_i w_i k_i / n_i`` of cell success rates.

  The mean's binomial variance ``sum_i w_i^2 p_i (1 - p_i) / n_i`` is taken as
  ``p (1 - p) / n_eff`` with ``n_eff = 1 / sum_i (w_i^2 / n_i)``: with equal weights and equal
  episode counts this is exactly Wilson on the pooled counts (sum k_i of sum n_i); with unequal
  rates it is conservative (p (1 - p) >= the mean of p_i (1 - p_i)).

  Args:
    parts: (weight, successes, episodes) per cell; weights > 0 (normalised here).

  Returns:
    (mean, low, high, n_eff), rates in [0, 1].
  """
  parts = [(float(w), float(k), float(n)) for w, k, n in parts]
  if not parts:
    raise ValueError("pooled_wilson: no cells")
  for w, k, n in parts:
    if not (w > 0 and n > 0 and -1e-9 <= k <= n + 1e-9):
      raise ValueError(f"pooled_wilson: bad cell (weight {w}, successes {k}, episodes {n})")
  total = sum(w for w, _, _ in parts)
  mean = sum(w / total * k / n for w, k, n in parts)
  n_eff = 1.0 / sum((w / total) ** 2 / n for w, _, n in parts)
  lo, hi = wilson_interval(min(max(mean, 0.0), 1.0) * n_eff, n_eff, z)
  return mean, lo, hi, n_eff


def t_interval(
  values, level: float = 0.95, low: float | None = None
) -> tuple[float, float, float] | None:
  """Student-t interval of the mean of independent values (e.g. one per training seed).

  ``mean -+ t_{(1 + level) / 2, n - 1} * s / sqrt(n)`` with ``s`` the sample standard deviation.

  Args:
    values: the per-seed values (finite).
    level: the coverage.
    low: the least value the quantity can take (0 for an error): the interval is cut there, as
      the symmetric t-interval of a few seeds can reach below it.

  Returns:
    ``(mean, low, high)``; None for fewer than two values (no spread to estimate).
  """
  from scipy import stats

  v = [float(x) for x in values]
  if not all(math.isfinite(x) for x in v):
    raise ValueError(f"t_interval: non-finite values {v}")
  if len(v) < 2:
    return None
  n = len(v)
  mean = sum(v) / n
  sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (n - 1))
  half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
  lo = mean - half if low is None else max(float(low), mean - half)
  return mean, lo, mean + half
