"""Wilson intervals: hand-computed cases, scipy's implementation (when installed), coverage."""

import math

import numpy as np
import pytest

from vipro_jax.evaluation import intervals
from vipro_jax.evaluation.intervals import pooled_wilson, wilson_interval


def test_wilson_hand_computed():
  # 27/50, z = 1.96: p = .54, z^2/n = .076832, centre = .578416 / 1.076832,
  # half = 1.96 / 1.076832 * sqrt(.54 * .46 / 50 + 3.8416 / 10000) = 1.820154 * .0731585.
  lo, hi = wilson_interval(27, 50, z=1.96)
  assert lo == pytest.approx(0.537146 - 0.133160, abs=2e-6)
  assert hi == pytest.approx(0.537146 + 0.133160, abs=2e-6)
  # 0/50: centre = half = (z^2 / 2n) / (1 + z^2 / n) = .038416 / 1.076832 (the "rule of 3.7").
  lo, hi = wilson_interval(0, 50, z=1.96)
  assert lo == 0.0 and hi == pytest.approx(2 * 0.038416 / 1.076832, abs=1e-9)
  lo, hi = wilson_interval(50, 50, z=1.96)
  assert hi == 1.0 and lo == pytest.approx(1 - 2 * 0.038416 / 1.076832, abs=1e-9)


@pytest.mark.parametrize("k,n", [(0, 50), (1, 50), (27, 50), (49, 50), (7, 16), (120, 150)])
def test_wilson_matches_scipy(k, n):
  stats = pytest.importorskip("scipy.stats")
  ref = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
  np.testing.assert_allclose(wilson_interval(k, n), (ref.low, ref.high), atol=1e-12)


def test_pooled_equal_cells_is_wilson_on_the_pooled_counts():
  mean, lo, hi, n_eff = pooled_wilson([(1, 10, 50), (1, 30, 50), (1, 44, 50)])
  assert mean == pytest.approx(84 / 150) and n_eff == pytest.approx(150)
  np.testing.assert_allclose((lo, hi), wilson_interval(84, 150), atol=1e-12)


def test_pooled_unequal_weights_and_episodes():
  # weights .5/.5, 25/50 and 80/100: mean .65, n_eff = 1 / (.25/50 + .25/100) = 133.33...
  mean, lo, hi, n_eff = pooled_wilson([(2, 25, 50), (2, 80, 100)])
  assert mean == pytest.approx(0.65) and n_eff == pytest.approx(400 / 3)
  np.testing.assert_allclose((lo, hi), wilson_interval(0.65 * 400 / 3, 400 / 3), atol=1e-12)
  # A heavier weight on one cell moves the mean toward it and shrinks n_eff.
  m2, _, _, n2 = pooled_wilson([(3, 25, 50), (1, 80, 100)])
  assert m2 == pytest.approx(0.75 * 0.5 + 0.25 * 0.8) and n2 < n_eff


def test_coverage_by_simulation():
  # 95 % nominal: the Wilson interval's coverage at n = 50 stays near 0.95 (it oscillates with p).
  rng = np.random.default_rng(0)
  for p in (0.1, 0.3, 0.5, 0.8):
    ks = rng.binomial(50, p, size=4000)
    cover = np.mean([lo <= p <= hi for lo, hi in (wilson_interval(k, 50) for k in ks)])
    assert 0.92 <= cover <= 0.99, (p, cover)
  # Pooled over 5 heterogeneous cells: conservative (coverage of the true mean >= nominal - MC).
  ps = np.array([0.1, 0.4, 0.5, 0.7, 0.95])
  ks = rng.binomial(50, ps, size=(4000, 5))
  cover = np.mean(
    [(lambda r: r[1] <= ps.mean() <= r[2])(pooled_wilson([(1, k, 50) for k in row])) for row in ks]
  )
  assert cover >= 0.94, cover


def test_bad_input_is_refused():
  with pytest.raises(ValueError, match="episodes must be > 0"):
    wilson_interval(0, 0)
  with pytest.raises(ValueError, match="not in"):
    wilson_interval(51, 50)
  with pytest.raises(ValueError, match="no cells"):
    pooled_wilson([])
  with pytest.raises(ValueError, match="bad cell"):
    pooled_wilson([(1, 3, 0)])
  assert math.isclose(sum(wilson_interval(25, 50)), 1.0)  # symmetric around 1/2


def test_an_error_interval_never_goes_below_zero():
  from vipro_jax.evaluation import tables

  cells = [
    {"cell": {"seed": s}, "heldout": {"mse": v, "r2_mean": None}}
    for s, v in ((100, 0.0015), (125, 0.0644))
  ]
  e = tables.summarize_offline(cells)
  assert e.ci[0] == 0.0 and e.ci[1] > e.mse  # the plain t-interval: about -0.37
  assert intervals.t_interval([0.0015, 0.0644])[1] < 0  # unbounded, as before
