"""t quantiles, paired and walker-level (cluster) confidence intervals against SciPy."""

import math
import re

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


# ---- walker-level values (unpaired strides) and the Fieller ratio ---------------------------------


def _strided(rng, n_walkers, slots, walker_effect, drop=()):
  """(W, S) per-stride values and stride times with unequal counted strides per walker; the
  walkers in `drop` have none."""
  counts = rng.integers(1, slots + 1, n_walkers)
  counts[list(drop)] = 0
  valid = np.arange(slots)[None, :] < counts[:, None]
  valid = np.take_along_axis(
    valid, rng.permuted(np.tile(np.arange(slots), (n_walkers, 1)), axis=1), 1
  )
  values = walker_effect[:, None] + rng.normal(0.0, 30.0, (n_walkers, slots))
  values[~valid] = np.where(rng.random((~valid).sum()) < 0.5, np.nan, 1e9)  # never read
  time = rng.uniform(0.9, 1.3, (n_walkers, slots))
  return values, valid, time


def test_walker_values_are_the_hand_computed_means_and_rates():
  rng = np.random.default_rng(3)
  values, valid, time = _strided(rng, 5, 7, rng.normal(1000.0, 80.0, 5), drop=(2,))
  mean = st.walker_values(values, valid)
  rate = st.walker_values(values, valid, time)
  for w in range(5):
    if w == 2:
      assert math.isnan(mean[w]) and math.isnan(rate[w])
      continue
    v = [values[w, k] for k in range(7) if valid[w, k]]
    t = [time[w, k] for k in range(7) if valid[w, k]]
    assert mean[w] == pytest.approx(sum(v) / len(v), rel=1e-12)
    assert rate[w] == pytest.approx(sum(v) / sum(t), rel=1e-12)
    assert rate[w] != pytest.approx(mean[w] / np.mean(time[w]), rel=1e-6)  # not mean / mean time
  with pytest.raises(ValueError, match="time"):
    st.walker_values(values, valid, np.zeros_like(time))
  with pytest.raises(ValueError, match="non-finite"):
    st.walker_values(np.where(valid, np.nan, 0.0), valid)


@pytest.mark.parametrize("level", [0.95, 0.9])
def test_walker_paired_ci_equals_scipy_on_walker_means(level):
  rng = np.random.default_rng(5)
  n = 9
  effect = rng.normal(1000.0, 120.0, n)
  x, xv, xt = _strided(rng, n, 12, effect - 40.0 + rng.normal(0.0, 25.0, n), drop=(1,))
  b, bv, bt = _strided(rng, n, 10, effect, drop=(4, 1))
  for time in (None, (xt, bt)):
    xm = st.walker_values(x, xv, None if time is None else time[0])
    bm = st.walker_values(b, bv, None if time is None else time[1])
    ci = st.walker_paired_ci(xm, bm, level)
    keep = [w for w in range(n) if w not in (1, 4)]
    ref_x = np.array(
      [np.sum(x[w][xv[w]]) / (xv[w].sum() if time is None else np.sum(xt[w][xv[w]])) for w in keep]
    )
    ref_b = np.array(
      [np.sum(b[w][bv[w]]) / (bv[w].sum() if time is None else np.sum(bt[w][bv[w]])) for w in keep]
    )
    ref = scipy_stats.ttest_rel(ref_x, ref_b).confidence_interval(level)
    d = ref_x - ref_b
    lo, hi = scipy_stats.t.interval(level, d.size - 1, loc=d.mean(), scale=scipy_stats.sem(d))
    assert ci.n == n - 2 and ci.dropped == 2 and ci.level == level
    assert ci.mean == pytest.approx(d.mean(), rel=1e-12)
    for a, r in ((ci.ci_low, ref.low), (ci.ci_high, ref.high), (ci.ci_low, lo), (ci.ci_high, hi)):
      assert a == pytest.approx(r, rel=1e-12, abs=1e-9)
    assert ci.baseline_mean == pytest.approx(ref_b.mean(), rel=1e-12)
    assert ci.percent == pytest.approx(100 * d.mean() / ref_b.mean(), rel=1e-12)
  with pytest.raises(ValueError, match="baseline"):
    st.walker_paired_ci(np.zeros(3), np.zeros(4))


def _fieller_grid(a, b, level, grid):
  """The grid's rho for which the paired t test of a - rho b does not reject (brute force)."""
  d = a[None, :] - grid[:, None] * b[None, :]
  p = scipy_stats.ttest_1samp(d, 0.0, axis=1).pvalue
  return p >= 1 - level


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ratio_ci_bounded_matches_the_grid_of_non_rejected_ratios(seed):
  rng = np.random.default_rng(seed)
  n = 8 + 4 * seed
  b = rng.normal(-40.0, 15.0, n)  # the yardstick's reduction: clearly nonzero
  a = 0.6 * b + rng.normal(0.0, 10.0, n)
  r = st.ratio_ci(a, b)
  assert r.bounded and r.reason == "" and r.n == n
  assert r.estimate == pytest.approx(a.mean() / b.mean(), rel=1e-12)
  step = 1e-4
  grid = np.arange(-3.0, 3.0, step)
  ok = _fieller_grid(a, b, 0.95, grid)
  inside = grid[ok]
  assert r.ci_low < r.estimate < r.ci_high
  assert abs(inside.min() - r.ci_low) <= step and abs(inside.max() - r.ci_high) <= step
  assert ok[(grid >= inside.min()) & (grid <= inside.max())].all()  # one interval
  assert not ok[0] and not ok[-1]


def test_ratio_ci_unbounded_sets_are_reported_not_numbers():
  rng = np.random.default_rng(7)
  n = 10
  grid = np.arange(-200.0, 200.0, 1e-2)
  # b not significantly nonzero, a clearly nonzero: two rays (an exclusive set)
  b = rng.normal(0.0, 20.0, n)
  b -= b.mean() - 2.0
  a = rng.normal(-30.0, 5.0, n)
  r = st.ratio_ci(a, b)
  assert not r.bounded and math.isnan(r.ci_low) and math.isnan(r.ci_high)
  assert "not significantly nonzero" in r.reason and "not an interval" in r.reason
  ok = _fieller_grid(a, b, 0.95, grid)
  assert ok[0] and ok[-1] and not ok.all()  # both tails accepted, a gap between
  rays = re.search(r"\(-inf, (\S+)\] and \[(\S+), inf\)", r.reason)
  assert rays is not None, r.reason
  r1, r2 = float(rays[1]), float(rays[2])
  gap = grid[~ok]
  assert abs(gap.min() - r1) < 0.02 and abs(gap.max() - r2) < 0.02
  # neither significantly nonzero: every ratio is accepted
  a2 = rng.normal(0.0, 5.0, n)
  a2 -= a2.mean()
  r = st.ratio_ci(a2, b)
  assert not r.bounded and "every real number" in r.reason
  assert _fieller_grid(a2, b, 0.95, grid).all()
  zero = st.ratio_ci([1.0, 1.1, 1.2], [0.0, 0.0, 0.0])  # b all 0: no ratio at all
  assert (
    math.isnan(zero.estimate)
    and not zero.bounded
    and "|t| = 0 " in zero.reason
    and "empty" in zero.reason
  )
  assert not _fieller_grid(np.array([1.0, 1.1, 1.2]), np.zeros(3), 0.95, grid).any()
  one = st.ratio_ci([1.0], [2.0])
  assert one.estimate == 0.5 and not one.bounded and "at least 2" in one.reason
  with pytest.raises(ValueError, match="pairs"):
    st.ratio_ci([1.0, 2.0], [1.0])


@pytest.mark.parametrize(
  "count,exposure,level", [(0, 50.0, 0.95), (3, 200.0, 0.95), (17, 40.0, 0.9)]
)
def test_rate_ci_bounds_are_where_the_poisson_tails_equal_alpha_half(count, exposure, level):
  # independent of the chi-square form: the bounds solve the Poisson tail equations
  r = st.rate_ci(count, exposure, level)
  a = (1 - level) / 2
  assert r.rate == count / exposure and r.events == count and r.exposure == exposure
  np.testing.assert_allclose(scipy_stats.poisson.cdf(count, r.ci_high * exposure), a, rtol=1e-9)
  if count == 0:
    assert r.ci_low == 0.0
  else:
    np.testing.assert_allclose(scipy_stats.poisson.sf(count - 1, r.ci_low * exposure), a, rtol=1e-9)
  assert r.ci_low <= r.rate < r.ci_high


def test_rate_ci_checks_its_arguments():
  for count in (-1, 1.5, True):
    with pytest.raises(ValueError, match="count: expected a non-negative integer"):
      st.rate_ci(count, 10.0)
  for exposure in (0.0, -3.0, math.inf, math.nan):
    with pytest.raises(ValueError, match="exposure: expected a positive finite"):
      st.rate_ci(1, exposure)
  with pytest.raises(ValueError, match="level"):
    st.rate_ci(1, 10.0, level=1.0)
