"""Calibration of the MPC's predictions in closed loop: do its predicted improvements happen?

At every tick an ``mpip`` controller logs (``controllers.MPIPLog``, recorded into
``ClosedLoopRun.mpc_log``) the IP's predicted raw term values of its chosen control weights `v*`
and of the reference control weights `v_ref` (the posterior mean clipped into the box: the
un-optimised, reactive IP's control), the tick's phase `phi`, phase velocity `omega` (phase/s)
and signal horizon `H` (phase). For a cost term on a channel `y` (e.g. the knee term
`T(v) = ∫_phi^{phi + H} y(phi'; v)^2 dphi'` on ``knee_contact_vertical_r``), per tick:

    predicted      a = T(v*)       the MPC's prediction for its command,
    reference      b = T(v_ref)    the IP's prediction for the un-optimised command,
    realised       R = ∫ y^2 dphi over the same horizon, measured: the tick at step k starts at
                   time k dt; the horizon lasts H / omega seconds (phase converted to time with
                   the tick's phase velocity estimate), n = round(H / (omega dt)) >= 1 recorded
                   samples (``values[k : k + n]``, 100 Hz), and R = H mean_j y_j^2 (the integral
                   over exactly H of phase, at the constant phase velocity the filter assumes),
    predicted change    x = a - b,
    realised change     y = R - b  (the realised cost minus the model's prediction for the
                                    un-optimised command).

If the model were right about the un-optimised command and its predicted improvements happened,
`R = a` on average, so `y = x`: regressing `y` on `x` gives slope 1 (intercept 0). A slope below
1 means the improvements are over-promised (0: they do not happen at all; < 0: the command moves
the channel the wrong way); the intercept is the model's bias at the reference command. Caveats:
the realised window is walked under the receding-horizon commands of every later tick, not `v*`
held for the whole horizon; `omega` is the tick's estimate, not the realised phase velocity; and
windows overlap between consecutive ticks (and the ticks of one walker are correlated), so the
slope's confidence interval is cluster-robust over walkers (``regress``), not per tick.

    log = calibration.tick_log(run, "knee_contact_vertical_r")
    fit = calibration.regress(log)            # slope, intercept, correlation, n, walker CI
    calibration.plot(log, "calibration.png")
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from mpipjax import data as data_lib

# Terms whose integrand is (sign x) the sum of squares of their channels over the signal horizon.
SQUARE_TERMS = {
  "knee_force_reduction": 1.0,
  "muscle_force_reduction": 1.0,
  "knee_force_increase": -1.0,
}


class TickLog(NamedTuple):
  """One row per counted tick (flat arrays `(N,)`, walkers one after another).

  Attributes:
    walker: walker index.
    step: the tick's control step `k` (its window starts at `k dt`).
    time: `k dt` (s).
    phase: the tick's phase `phi`.
    phase_velocity: `omega`, phase per second.
    horizon: `H` (phase).
    window: `n`, recorded samples in the window.
    predicted: `a = T(v*)`, the MPC's predicted term value of its command.
    reference: `b = T(v_ref)`, the predicted term value of the reference command.
    realised: `R`, the measured integral over the window.
    predicted_change: `a - b`.
    realised_change: `R - b`.
    term: the term's name; channels: the channel(s) integrated.
  """

  walker: np.ndarray
  step: np.ndarray
  time: np.ndarray
  phase: np.ndarray
  phase_velocity: np.ndarray
  horizon: np.ndarray
  window: np.ndarray
  predicted: np.ndarray
  reference: np.ndarray
  realised: np.ndarray
  predicted_change: np.ndarray
  realised_change: np.ndarray
  term: str
  channels: tuple[str, ...]


def tick_log(
  run, channels: str | Sequence[str], term: str = "knee_force_reduction", skip: float = 1.0
) -> TickLog:
  """Per-tick predicted and realised costs of an ``mpip`` closed-loop run (module docstring).

  Args:
    run: a ``closed_loop.ClosedLoopRun`` with an ``mpc_log``.
    channels: the term's channel(s) in ``run.channels`` (e.g. ``"knee_contact_vertical_r"``;
      the MPC's ``[mpc.cost] knee_channels``); several are summed, as the term sums them.
    term: the cost term whose predictions are compared (one of ``SQUARE_TERMS``).
    skip: ticks in the first `skip` seconds are dropped (the filter's warm-up).

  Returns:
    ``TickLog`` of the ticks whose whole window lies before the walker fell (or the run ended)
    and whose phase velocity is positive and finite.

  Raises:
    ValueError: no ``mpc_log`` (not an mpip controller), an unknown channel or term.
  """
  log = run.mpc_log
  if log is None:
    raise ValueError(f"run: {run.name!r} has no mpc_log (only mpip controllers log predictions)")
  channels = (channels,) if isinstance(channels, str) else tuple(channels)
  names, values = data_lib.with_derived_channels(run.channels, run.values)  # + muscle_groups_*
  names = list(names)
  for c in channels:
    if c not in names:
      raise ValueError(f"channels: unknown channel {c!r}; recorded channels: {names}")
  if term not in SQUARE_TERMS:
    raise ValueError(f"term: expected one of {sorted(SQUARE_TERMS)}, got {term!r}")
  terms = list(log["term_names"])
  if term not in terms:
    raise ValueError(f"term: {term!r} is not in the log's terms {terms}")
  li = terms.index(term)
  y2 = SQUARE_TERMS[term] * np.sum(values[:, :, [names.index(c) for c in channels]] ** 2, -1)
  n_w, t_len = y2.shape
  dt = float(run.dt)
  tick = np.asarray(log["tick"])
  new = np.concatenate([tick[:, :1] > 0, np.diff(tick, axis=1) != 0], axis=1)
  alive = np.minimum(np.floor(np.asarray(run.time_alive) / dt + 1e-9).astype(int), t_len)
  rows: dict[str, list] = {k: [] for k in TickLog._fields[:12]}
  csum = np.concatenate([np.zeros((n_w, 1)), np.cumsum(y2, axis=1)], axis=1)
  for w in range(n_w):
    k = np.nonzero(new[w])[0]
    omega = log["phase_velocity"][w, k]
    horizon = log["signal_horizon"][w, k]
    ok = np.isfinite(omega) & (omega > 0) & (k * dt >= skip)
    n = np.where(ok, np.maximum(np.round(horizon / np.where(ok, omega, 1.0) / dt), 1), 1)
    n = n.astype(int)
    ok &= k + n <= alive[w]
    k, n, omega, horizon = k[ok], n[ok], omega[ok], horizon[ok]
    realised = horizon * (csum[w, k + n] - csum[w, k]) / n
    a = log["term_values"][w, k, li]
    b = log["reference_term_values"][w, k, li]
    for key, v in (
      ("walker", np.full(k.shape, w)),
      ("step", k),
      ("time", k * dt),
      ("phase", log["phase"][w, k]),
      ("phase_velocity", omega),
      ("horizon", horizon),
      ("window", n),
      ("predicted", a),
      ("reference", b),
      ("realised", realised),
      ("predicted_change", a - b),
      ("realised_change", realised - b),
    ):
      rows[key].append(np.asarray(v))
  out = {k: np.concatenate(v) for k, v in rows.items()}
  return TickLog(**out, term=term, channels=channels)


class Regression(NamedTuple):
  """Ordinary least squares `y = intercept + slope x`, with a walker-clustered CI on the slope.

  Attributes:
    slope, intercept: the OLS fit.
    correlation: Pearson's `r` of `x` and `y`.
    n: ticks.
    n_clusters: walkers (clusters) with at least one tick.
    slope_se: cluster-robust (CR1 sandwich) standard error of the slope; NaN with < 2 clusters.
    slope_ci: `(lo, hi)` `slope -+ t_{G-1} slope_se` at ``level``; NaN with < 2 clusters.
    level: the CI's coverage.
  """

  slope: float
  intercept: float
  correlation: float
  n: int
  n_clusters: int
  slope_se: float
  slope_ci: tuple[float, float]
  level: float


def regress(x, y=None, clusters=None, level: float = 0.95) -> Regression:
  """Regress realised change on predicted change (slope 1: the predicted improvements happen).

  Args:
    x: predicted changes `(N,)`, or a ``TickLog`` (then `y` and `clusters` default to its
      realised changes and walkers).
    y: realised changes `(N,)`.
    clusters: `(N,)` cluster labels (walkers) of the robust CI; None: every tick its own.
    level: coverage of the slope's confidence interval.

  The slope's standard error is the cluster-robust sandwich with the CR1 small-sample factor
  `G / (G - 1) (N - 1) / (N - 2)` over `G` clusters, and the CI uses Student's t with `G - 1`
  degrees of freedom: the ticks of one walker are correlated (overlapping windows, one gait),
  the walkers independent.

  Raises:
    ValueError: mismatched shapes, fewer than 3 finite pairs, or no variation in `x`.
  """
  from scipy import stats

  if isinstance(x, TickLog):
    log = x
    x = log.predicted_change
    y = log.realised_change if y is None else y
    clusters = log.walker if clusters is None else clusters
  if y is None:
    raise ValueError("y: the realised changes are needed unless x is a TickLog")
  x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
  g = np.arange(x.size) if clusters is None else np.asarray(clusters).ravel()
  if not (x.shape == y.shape == g.shape):
    raise ValueError(f"x, y, clusters: expected equal lengths, got {x.size}, {y.size}, {g.size}")
  if not 0 < level < 1:
    raise ValueError(f"level: expected a number in (0, 1), got {level!r}")
  ok = np.isfinite(x) & np.isfinite(y)
  x, y, g = x[ok], y[ok], g[ok]
  n = x.size
  if n < 3:
    raise ValueError(f"x, y: need at least 3 finite pairs, got {n}")
  xc = x - x.mean()
  sxx = float(xc @ xc)
  if not sxx > 0:
    raise ValueError("x: the predicted changes do not vary (no slope to fit)")
  slope = float(xc @ (y - y.mean()) / sxx)
  intercept = float(y.mean() - slope * x.mean())
  sy = float(np.sqrt(np.sum((y - y.mean()) ** 2)))
  r = float(xc @ (y - y.mean()) / (np.sqrt(sxx) * sy)) if sy > 0 else float("nan")
  groups = np.unique(g)
  n_g = groups.size
  se, ci = float("nan"), (float("nan"), float("nan"))
  if n_g >= 2:
    design = np.stack([np.ones(n), x], axis=1)
    bread = np.linalg.inv(design.T @ design)
    resid = y - intercept - slope * x
    meat = np.zeros((2, 2))
    for c in groups:
      s = design[g == c].T @ resid[g == c]
      meat += np.outer(s, s)
    factor = n_g / (n_g - 1) * (n - 1) / (n - 2)
    cov = factor * bread @ meat @ bread
    se = float(np.sqrt(max(cov[1, 1], 0.0)))
    t = float(stats.t.ppf(0.5 + level / 2, n_g - 1))
    ci = (slope - t * se, slope + t * se)
  return Regression(slope, intercept, r, int(n), int(n_g), se, ci, float(level))


def plot(log: TickLog, path: str | os.PathLike, bins: int = 20, title: str | None = None) -> str:
  """Predicted vs realised change: every tick (faint), binned means (quantile bins of the
  predicted change, with their standard errors), the identity line (perfect calibration) and
  the fit (``regress``). Writes a PNG (matplotlib, Agg) and returns its path."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  x, y = np.asarray(log.predicted_change), np.asarray(log.realised_change)
  ok = np.isfinite(x) & np.isfinite(y)
  x, y = x[ok], y[ok]
  fig, ax = plt.subplots(figsize=(5.5, 5.0), dpi=120)
  ax.scatter(x, y, s=4, alpha=0.15, color="0.4", linewidths=0, label="ticks")
  if x.size:
    edges = np.unique(np.quantile(x, np.linspace(0, 1, max(int(bins), 1) + 1)))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, max(edges.size - 2, 0))
    mx, my, ey = [], [], []
    for b in range(max(edges.size - 1, 1)):
      sel = which == b
      if sel.sum() >= 1:
        mx.append(x[sel].mean())
        my.append(y[sel].mean())
        ey.append(y[sel].std(ddof=1) / np.sqrt(sel.sum()) if sel.sum() > 1 else 0.0)
    ax.errorbar(mx, my, yerr=ey, fmt="o", color="C0", ms=4, capsize=2, label="binned means")
    lo, hi = float(min(x.min(), y.min())), float(max(x.max(), y.max()))
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="identity (calibrated)")
    try:
      fit = regress(log)
      xs = np.linspace(x.min(), x.max(), 2)
      lo_ci, hi_ci = fit.slope_ci
      ax.plot(
        xs,
        fit.intercept + fit.slope * xs,
        color="C3",
        lw=1.5,
        label=(
          f"fit: slope {fit.slope:.2f} [{lo_ci:.2f}, {hi_ci:.2f}], r {fit.correlation:.2f}, "
          f"n {fit.n}"
        ),
      )
    except ValueError:
      pass
  chans = " + ".join(log.channels)
  ax.set_xlabel(f"predicted change {log.term}: T(v*) - T(v_ref)")
  ax.set_ylabel(f"realised change: ∫ {chans}² - T(v_ref)")
  ax.set_title(title or f"MPC calibration ({log.term})")
  ax.ticklabel_format(style="sci", scilimits=(-3, 4))
  ax.legend(fontsize=7, loc="best")
  fig.tight_layout()
  path = os.fspath(path)
  fig.savefig(path)
  plt.close(fig)
  return path
