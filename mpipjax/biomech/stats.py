"""Student-t quantiles and paired confidence intervals (host side, NumPy and SciPy).

* :func:`t_quantile`: ``scipy.stats.t.ppf`` for integer degrees of freedom.
* :func:`mean_ci`: mean, sd (ddof 1) and the t-interval ``mean ± t_{(1+level)/2, n-1} sd /
  sqrt(n)`` of one sample.
* :func:`paired_ci`: :func:`mean_ci` of the paired differences ``x - baseline``; the same interval
  as ``scipy.stats.ttest_rel(x, baseline).confidence_interval(level)``.
* :func:`cluster_paired_ci`: walker-level (cluster) inference: the paired differences are
  averaged per cluster (walker) first, and the t-interval is taken across the cluster means
  (``n - 1`` degrees of freedom for ``n`` clusters). Strides of one walker are correlated, so the
  per-stride interval of :func:`paired_ci` is too narrow for claims about walkers.
* :func:`walker_values` and :func:`walker_paired_ci`: walker-level inference when the strides of
  two controllers do not pair: each walker's mean over its own counted strides (or its rate,
  summed values over summed stride times) under each controller, then the paired t-interval
  across the walkers that have a value under both.
* :func:`rate_ci`: a Poisson rate (events per unit of exposure, e.g. falls per stride) with the
  exact (Garwood) interval from chi-square quantiles.
* :func:`ratio_ci`: the ratio ``mean(a) / mean(b)`` of two paired samples with Fieller's
  interval, the ``rho`` for which the paired t test of ``a - rho b`` does not reject (a bounded
  interval only when ``mean(b)`` is significantly nonzero).

Fewer than 2 values (or clusters) give a NaN sd and interval; no values give a NaN mean.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats as scipy_stats

__all__ = [
  "t_quantile",
  "MeanCI",
  "ClusterCI",
  "mean_ci",
  "paired_ci",
  "cluster_means",
  "cluster_paired_ci",
  "WalkerCI",
  "walker_values",
  "walker_paired_ci",
  "RatioCI",
  "ratio_ci",
  "RateCI",
  "rate_ci",
]


class MeanCI(NamedTuple):
  """Mean with a Student-t confidence interval.

  Attributes:
    mean: sample mean.
    sd: sample standard deviation (ddof 1).
    n: sample size.
    ci_low, ci_high: ``mean ∓ t_{(1+level)/2, n-1} sd / sqrt(n)``.
    level: confidence level.
  """

  mean: float
  sd: float
  n: int
  ci_low: float
  ci_high: float
  level: float


class ClusterCI(NamedTuple):
  """Walker-level (cluster) paired interval.

  Attributes:
    mean: mean over clusters of the per-cluster mean difference.
    sd: sd (ddof 1) of the per-cluster mean differences.
    n: clusters (walkers) with at least one pair; the interval has ``n - 1`` degrees of freedom.
    ci_low, ci_high: the t-interval across clusters.
    level: confidence level.
    n_pairs: pairs (strides) over all clusters.
  """

  mean: float
  sd: float
  n: int
  ci_low: float
  ci_high: float
  level: float
  n_pairs: int


def t_quantile(p: float, df: int) -> float:
  """Quantile ``t`` with ``P(T <= t) = p`` of Student's t with integer ``df >= 1``.

  Raises:
    ValueError: if ``p`` is not in (0, 1) or ``df`` is not a positive integer.
  """
  if not (0.0 < p < 1.0):
    raise ValueError(f"p: expected a probability in (0, 1), got {p!r}")
  if int(df) != df or df < 1:
    raise ValueError(f"df: expected a positive integer, got {df!r}")
  return float(scipy_stats.t.ppf(p, int(df)))


def _check_level(level):
  if not (0.0 < level < 1.0):
    raise ValueError(f"level: expected a confidence level in (0, 1), got {level!r}")


def _finite_1d(name, x):
  a = np.asarray(x, dtype=np.float64)
  if a.ndim != 1:
    raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
  if not np.all(np.isfinite(a)):
    raise ValueError(
      f"{name}: expected finite values, got {int((~np.isfinite(a)).sum())} non-finite"
    )
  return a


def mean_ci(values, level: float = 0.95) -> MeanCI:
  """Mean, sd and Student-t interval of a 1-D sample of finite values (see the module docstring).

  Raises:
    ValueError: on a non-1-D or non-finite sample or a level outside (0, 1).
  """
  _check_level(level)
  d = _finite_1d("values", values)
  k = d.size
  mean = float(d.mean()) if k else math.nan
  sd = float(d.std(ddof=1)) if k > 1 else math.nan
  half = t_quantile(0.5 + level / 2, k - 1) * sd / math.sqrt(k) if k > 1 else math.nan
  return MeanCI(mean, sd, k, mean - half, mean + half, level)


def _paired(x, baseline):
  a, b = _finite_1d("x", x), _finite_1d("baseline", baseline)
  if a.shape != b.shape:
    raise ValueError(f"baseline: expected the shape of x {a.shape} (pairs), got {b.shape}")
  return a - b


def paired_ci(x, baseline, level: float = 0.95) -> MeanCI:
  """Mean, sd and t-interval of the paired differences ``x - baseline`` (1-D, same length).

  Raises:
    ValueError: on shapes that do not pair, non-finite values or a level outside (0, 1).
  """
  return mean_ci(_paired(x, baseline), level)


def cluster_means(values, cluster) -> tuple[np.ndarray, np.ndarray]:
  """Mean of ``values`` per cluster id.

  Args:
    values: ``(N,)`` values.
    cluster: ``(N,)`` cluster (walker) id of each value (any hashable NumPy dtype).

  Returns:
    ``(ids, means)``: the sorted distinct ids and the mean of the values of each.

  Raises:
    ValueError: if ``cluster`` does not have the shape of ``values``.
  """
  v = np.asarray(values, dtype=np.float64)
  c = np.asarray(cluster)
  if c.shape != v.shape or v.ndim != 1:
    raise ValueError(f"cluster: expected one id per value, shape {v.shape}, got {c.shape}")
  ids, inverse = np.unique(c, return_inverse=True)
  sums = np.bincount(inverse, weights=v, minlength=ids.size)
  counts = np.bincount(inverse, minlength=ids.size)
  return ids, sums / counts


def cluster_paired_ci(x, baseline, cluster, level: float = 0.95) -> ClusterCI:
  """Walker-level paired interval: per-cluster mean of ``x - baseline``, then the t-interval
  across clusters.

  Args:
    x, baseline: ``(N,)`` paired per-stride values (stride ``i`` of ``x`` pairs with stride ``i``
      of ``baseline``).
    cluster: ``(N,)`` walker id of each pair.
    level: confidence level.

  Raises:
    ValueError: on shapes that do not pair, non-finite values or a level outside (0, 1).
  """
  _check_level(level)
  d = _paired(x, baseline)
  _, means = cluster_means(d, cluster)
  m = mean_ci(means, level)
  return ClusterCI(m.mean, m.sd, m.n, m.ci_low, m.ci_high, level, int(d.size))


class WalkerCI(NamedTuple):
  """Walker-level paired difference of per-walker values (:func:`walker_paired_ci`).

  Attributes:
    mean: mean over the walkers used of ``x - baseline``.
    sd: sd (ddof 1) of the per-walker differences.
    n: walkers used (a value under both); the interval has ``n - 1`` degrees of freedom.
    ci_low, ci_high: the t-interval across walkers.
    level: confidence level.
    percent: ``100 mean / baseline_mean`` (NaN when the baseline mean is 0 or no walker is used).
    baseline_mean: mean of the baseline's values over the walkers used.
    dropped: walkers left out (no value under ``x``, the baseline or both).
  """

  mean: float
  sd: float
  n: int
  ci_low: float
  ci_high: float
  level: float
  percent: float
  baseline_mean: float
  dropped: int


def walker_values(values, valid, time=None) -> np.ndarray:
  """Each walker's value over its counted strides.

  Args:
    values: ``(W, S)`` per-stride values, walkers along axis 0.
    valid: ``(W, S)`` bool, the counted strides (entries elsewhere may be anything).
    time: optional ``(W, S)`` stride durations (s, positive at counted strides): the value of a
      walker is then its rate ``sum(values) / sum(time)`` over its counted strides (e.g. an
      impulse per second) instead of its mean.

  Returns:
    ``(W,)`` float64: the mean (or rate) of each walker; NaN for a walker without a counted
    stride.

  Raises:
    ValueError: on shapes that differ or are not 2-D, non-finite values at counted strides, or
      non-positive durations there.
  """
  v = np.asarray(values, dtype=np.float64)
  m = np.asarray(valid, dtype=bool)
  if v.ndim != 2 or m.shape != v.shape:
    raise ValueError(
      f"valid: expected (W, S) values and mask of one shape, got {v.shape}, {m.shape}"
    )
  if not np.all(np.isfinite(v[m])):
    raise ValueError(f"values: {int((~np.isfinite(v[m])).sum())} non-finite at counted strides")
  walker = np.broadcast_to(np.arange(v.shape[0])[:, None], v.shape)
  out = np.full(v.shape[0], math.nan)
  if not m.any():
    return out
  ids, means = cluster_means(v[m], walker[m])
  if time is not None:
    t = np.asarray(time, dtype=np.float64)
    if t.shape != v.shape:
      raise ValueError(f"time: expected the shape of values {v.shape}, got {t.shape}")
    if not np.all(t[m] > 0):  # NaN fails too
      raise ValueError("time: expected positive stride durations at counted strides")
    _, mean_time = cluster_means(t[m], walker[m])
    means = means / mean_time  # the ratio of the means is the ratio of the sums
  out[ids] = means
  return out


def walker_paired_ci(x, baseline, level: float = 0.95) -> WalkerCI:
  """Paired t-interval of per-walker values across the walkers that have both.

  Args:
    x, baseline: ``(W,)`` per-walker values (e.g. :func:`walker_values`) of the same walkers
      under two controllers; NaN marks a walker without a value, dropped from the pairs.
    level: confidence level.

  Returns:
    :class:`WalkerCI`, the interval of :func:`paired_ci` on the walkers kept (the same as
    ``scipy.stats.ttest_rel(x, baseline).confidence_interval(level)`` on them).

  Raises:
    ValueError: on shapes that do not pair, infinite values or a level outside (0, 1).
  """
  _check_level(level)
  a, b = np.asarray(x, dtype=np.float64), np.asarray(baseline, dtype=np.float64)
  if a.ndim != 1 or a.shape != b.shape:
    raise ValueError(f"baseline: expected (W,) values of the shape of x {a.shape}, got {b.shape}")
  if np.isinf(a).any() or np.isinf(b).any():
    raise ValueError("x, baseline: expected finite values or NaN (no value)")
  both = ~np.isnan(a) & ~np.isnan(b)
  ci = paired_ci(a[both], b[both], level)
  bmean = float(b[both].mean()) if ci.n else math.nan
  percent = 100.0 * ci.mean / bmean if ci.n and bmean != 0 else math.nan
  return WalkerCI(
    ci.mean, ci.sd, ci.n, ci.ci_low, ci.ci_high, level, percent, bmean, int((~both).sum())
  )


class RatioCI(NamedTuple):
  """Ratio of two paired means with Fieller's interval (:func:`ratio_ci`).

  Attributes:
    estimate: ``mean(a) / mean(b)`` (NaN when ``mean(b)`` is 0 or there are no pairs).
    ci_low, ci_high: the bounded Fieller interval; NaN when the confidence set is not a bounded
      interval (see ``reason``).
    level: confidence level.
    n: pairs (walkers).
    bounded: whether the confidence set is a bounded interval.
    reason: why it is not (``""`` when bounded): fewer than 2 pairs, or ``mean(b)`` not
      significantly nonzero, with the set it is (two rays, or every real number).
  """

  estimate: float
  ci_low: float
  ci_high: float
  level: float
  n: int
  bounded: bool
  reason: str


def ratio_ci(a, b, level: float = 0.95) -> RatioCI:
  """``mean(a) / mean(b)`` of paired samples and Fieller's confidence set.

  For paired values (e.g. per walker, ``a`` = controller - baseline, ``b`` = yardstick -
  baseline) the set is every ``rho`` for which the paired t test of ``a - rho b`` (``n - 1``
  degrees of freedom) does not reject at ``1 - level``: with ``q = t^2 / n``, ``t =
  t_{(1+level)/2, n-1}`` and the sample (co)variances ``S`` (ddof 1), the ``rho`` with ::

      (mean(a) - rho mean(b))^2 <= q (S_aa - 2 rho S_ab + rho^2 S_bb).

  It is a bounded interval iff ``mean(b)^2 > q S_bb`` (``mean(b)`` significantly nonzero at
  ``level``); otherwise it is two rays (exclusive) or the whole line, reported as NaN bounds
  with ``bounded=False`` and the reason.

  Raises:
    ValueError: on shapes that do not pair, non-finite values or a level outside (0, 1).
  """
  _check_level(level)
  x, y = _finite_1d("a", a), _finite_1d("b", b)
  if x.shape != y.shape:
    raise ValueError(f"b: expected the shape of a {x.shape} (pairs), got {y.shape}")
  n = x.size
  mx = float(x.mean()) if n else math.nan
  my = float(y.mean()) if n else math.nan
  estimate = mx / my if n and my != 0 else math.nan
  if n < 2:
    return RatioCI(estimate, math.nan, math.nan, level, n, False, f"{n} pair(s): need at least 2")
  cov = np.cov(np.stack([x, y]), ddof=1)
  saa, sab, sbb = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
  t = t_quantile(0.5 + level / 2, n - 1)
  q = t * t / n
  # (A rho^2 - 2 B rho + C <= 0)
  qa = my * my - q * sbb
  qb = mx * my - q * sab
  qc = mx * mx - q * saa
  disc = qb * qb - qa * qc
  if qa > 0:  # then disc >= 0 (the set holds mean(a)/mean(b)); clip round-off
    root = math.sqrt(max(disc, 0.0))
    return RatioCI(estimate, (qb - root) / qa, (qb + root) / qa, level, n, True, "")
  t_b = abs(my) / math.sqrt(sbb / n) if sbb > 0 else (math.inf if my else 0.0)
  why = (
    f"mean(b) is not significantly nonzero at {level:g} (|t| = {t_b:.3g} <= {t:.3g}), so the "
    "confidence set of the ratio is "
  )
  if qa < 0 and disc > 0:
    r1, r2 = sorted(((qb - math.sqrt(disc)) / qa, (qb + math.sqrt(disc)) / qa))
    why += f"(-inf, {r1:.4g}] and [{r2:.4g}, inf), not an interval"
  elif qa < 0:
    why += "every real number"
  elif qb > 0:  # qa == 0: -2 B rho + C <= 0, a half-line
    why += f"[{qc / (2 * qb):.4g}, inf)"
  elif qb < 0:
    why += f"(-inf, {qc / (2 * qb):.4g}]"
  else:
    why += "every real number" if qc <= 0 else "empty (a - rho b does not depend on rho)"
  return RatioCI(estimate, math.nan, math.nan, level, n, False, why)


class RateCI(NamedTuple):
  """A Poisson rate with its exact confidence interval.

  Attributes:
    rate: ``events / exposure``.
    ci_low, ci_high: the exact (Garwood) interval of the rate.
    events: the event count.
    exposure: the exposure the events occurred in (e.g. strides walked).
    level: confidence level.
  """

  rate: float
  ci_low: float
  ci_high: float
  events: int
  exposure: float
  level: float


def rate_ci(count: int, exposure: float, level: float = 0.95) -> RateCI:
  """The rate of ``count`` Poisson events in ``exposure`` and its exact interval (Garwood 1936):
  ``chi2_{(1-level)/2}(2k) / 2`` to ``chi2_{(1+level)/2}(2k + 2) / 2`` events, over the
  exposure; the lower end is 0 for no events. The bounds are where the Poisson tail
  probabilities of ``k`` equal ``(1 - level) / 2`` (``P(X >= k | low) = P(X <= k | high)``).

  Raises:
    ValueError: a negative or non-integer count, a non-positive or non-finite exposure, or a
      level outside (0, 1).
  """
  _check_level(level)
  if isinstance(count, bool) or int(count) != count or count < 0:
    raise ValueError(f"count: expected a non-negative integer, got {count!r}")
  if not (math.isfinite(exposure) and exposure > 0):
    raise ValueError(f"exposure: expected a positive finite number, got {exposure!r}")
  k = int(count)
  alpha = 1.0 - level
  low = 0.0 if k == 0 else float(scipy_stats.chi2.ppf(alpha / 2, 2 * k)) / 2
  high = float(scipy_stats.chi2.ppf(1 - alpha / 2, 2 * k + 2)) / 2
  return RateCI(k / exposure, low / exposure, high / exposure, k, float(exposure), level)
