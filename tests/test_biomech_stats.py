"""t quantiles, paired and walker-level (cluster) confidence intervals against SciPy."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from mpipjax.biomech import stats as st


def test_t_quantile_is_scipys_and_checks_its_arguments():
  for df in (1, 2, 3, 7, 30, 59, 999, 10000):
    for p in (0.025, 0.2, 0.6, 0.975, 0.9995):
      assert st.t_quantile(p, df) == scipy_stats.t.ppf(p, df)
  assert st.t_quantile(0.5, 7) == 0.0
  assert st.t_quantile(0.975, 4.0) == st.t_quantile(0.975, 4)  # an integral float is an int
  with pytest.raises(ValueError, match="df"):
    st.t_quantile(0.975, 2.5)
  with pytest.raises(ValueError, match="df"):
    st.t_quantile(0.975, 0)
  with pytest.raises(ValueError, match="p"):
    st.t_quantile(1.0, 3)


@pytest.mark.parametrize("n, level", [(2, 0.95), (5, 0.9), (40, 0.95), (300, 0.99)])
def test_paired_ci_equals_scipy_ttest_rel(n, level):
  rng = np.random.default_rng(n)
  base = rng.normal(1100.0, 200.0, n)
  x = 0.9 * base + rng.normal(0.0, 60.0, n)
  ci = st.paired_ci(x, base, level)
  ref = scipy_stats.ttest_rel(x, base).confidence_interval(level)
  lo, hi = scipy_stats.t.interval(
    level, n - 1, loc=np.mean(x - base), scale=scipy_stats.sem(x - base)
  )
  assert ci.n == n and ci.level == level
  assert ci.mean == pytest.approx(np.mean(x - base), rel=1e-12)
  assert ci.sd == pytest.approx(np.std(x - base, ddof=1), rel=1e-12)
  for a, b in ((ci.ci_low, ref.low), (ci.ci_high, ref.high), (ci.ci_low, lo), (ci.ci_high, hi)):
    assert a == pytest.approx(b, rel=1e-12, abs=1e-9)
  assert ci.ci_low < ci.mean < ci.ci_high


def test_mean_ci_degenerate_samples():
  one = st.mean_ci([3.0])
  assert one.mean == 3.0 and one.n == 1
  assert math.isnan(one.sd) and math.isnan(one.ci_low) and math.isnan(one.ci_high)
  none = st.mean_ci([])
  assert none.n == 0 and math.isnan(none.mean) and math.isnan(none.ci_high)
  flat = st.mean_ci([2.0, 2.0, 2.0])
  assert flat.ci_low == flat.ci_high == 2.0


def _walker_data(rng, n_walkers, walker_sd):
  """Per-stride paired values of walkers with unequal stride counts and a walker effect."""
  counts = rng.integers(1, 12, n_walkers)
  walker = np.repeat(np.arange(n_walkers) * 3 + 7, counts)  # ids need not be 0..W-1
  rng.shuffle(walker)  # strides of one walker need not be adjacent
  effect = rng.normal(-50.0, walker_sd, n_walkers)[(walker - 7) // 3]
  base = rng.normal(1100.0, 150.0, walker.size)
  x = base + effect + rng.normal(0.0, 20.0, walker.size)
  return x, base, walker


@pytest.mark.parametrize("n_walkers, level", [(2, 0.95), (6, 0.95), (25, 0.9)])
def test_cluster_paired_ci_is_the_t_interval_of_walker_means(n_walkers, level):
  rng = np.random.default_rng(10 + n_walkers)
  x, base, walker = _walker_data(rng, n_walkers, 40.0)
  ids = np.unique(walker)
  means = np.array([np.mean((x - base)[walker == w]) for w in ids])
  ci = st.cluster_paired_ci(x, base, walker, level)
  ref = scipy_stats.ttest_1samp(means, 0.0).confidence_interval(level)
  lo, hi = scipy_stats.t.interval(
    level, ids.size - 1, loc=means.mean(), scale=scipy_stats.sem(means)
  )
  assert ci.n == n_walkers and ci.n_pairs == x.size and ci.level == level
  assert ci.mean == pytest.approx(means.mean(), rel=1e-12)
  assert ci.sd == pytest.approx(means.std(ddof=1), rel=1e-12)
  for a, b in ((ci.ci_low, ref.low), (ci.ci_high, ref.high), (ci.ci_low, lo), (ci.ci_high, hi)):
    assert a == pytest.approx(b, rel=1e-12, abs=1e-9)
  got_ids, got_means = st.cluster_means(x - base, walker)
  np.testing.assert_array_equal(got_ids, ids)
  np.testing.assert_allclose(got_means, means, rtol=1e-12)


def test_cluster_interval_is_wider_than_the_stride_interval_with_walker_effects():
  rng = np.random.default_rng(4)
  x, base, walker = _walker_data(rng, 8, 60.0)
  per_stride = st.paired_ci(x, base)
  per_walker = st.cluster_paired_ci(x, base, walker)
  assert per_walker.ci_high - per_walker.ci_low > 1.5 * (per_stride.ci_high - per_stride.ci_low)
  # one stride per walker: the two intervals coincide
  one = np.arange(x.size)
  same = st.cluster_paired_ci(x, base, one)
  assert same.n == x.size
  assert same.ci_low == pytest.approx(per_stride.ci_low, rel=1e-12)
  assert same.ci_high == pytest.approx(per_stride.ci_high, rel=1e-12)


def test_bad_arguments():
  with pytest.raises(ValueError, match="level"):
    st.paired_ci([1.0, 2.0], [0.0, 1.0], level=1.0)
  with pytest.raises(ValueError, match="baseline"):
    st.paired_ci([1.0, 2.0], [0.0, 1.0, 2.0])
  with pytest.raises(ValueError, match="non-finite"):
    st.paired_ci([1.0, np.nan], [0.0, 1.0])
  with pytest.raises(ValueError, match="1-D"):
    st.mean_ci(np.zeros((2, 2)))
  with pytest.raises(ValueError, match="cluster"):
    st.cluster_paired_ci([1.0, 2.0], [0.0, 1.0], [0])
