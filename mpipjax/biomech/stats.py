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
