"""Stride-to-stride variability and prosthesis work of closed-loop walks.

What the walker's motor and sensory noise (``walker.WalkerNoise``, ``[walker] motor_noise``...)
is calibrated by, and what a powered prosthesis world (``[world] torque_limit``) is judged by:

* :func:`stride_cv`: the coefficient of variation (sd / mean, ``ddof = 1``) of the stride time and
  of the per-stride vertical knee contact impulse ``∫ max(F, 0) dt`` (the metrics' definition),
  within each walker, then averaged over walkers (walker level: differences between walkers'
  starts do not count as variability); also pooled over every stride, for reference. Healthy
  walking: stride-time CV about 2-3 % (Hausdorff et al. 1995-1997); the paper's knee impulse
  varied by ~19 % of its mean.
* :func:`ankle_work`: per stride, the peak plantarflexion torque ``max(-tau)`` (N·m and N·m/kg)
  and the net and positive ankle work ``∫ tau thetadot dt`` (J) of the prosthesis.

Both take strides as :class:`~mpipjax.biomech.metrics.StrideWindows` (``(n, S)`` sample
indices, e.g. ``ClosedLoopRun.strides``) and every channel ``(n, T, C)`` with its names.
"""

from __future__ import annotations

import numpy as np

from mpipjax.biomech import metrics as metrics_lib

__all__ = ["ankle_work", "stride_cv"]


def _per_stride(values, names, strides, channel):
  names = list(names)
  if channel not in names:
    raise ValueError(f"channel: {channel!r} is not among the recorded channels {names}")
  return np.asarray(values)[:, :, names.index(channel)]


def _cv(x) -> float:
  x = np.asarray(x, np.float64)
  return float(np.std(x, ddof=1) / abs(np.mean(x))) if x.size >= 2 else float("nan")


def stride_cv(
  values,
  names,
  strides: metrics_lib.StrideWindows,
  dt: float,
  channel: str = "knee_contact_vertical_r",
  min_strides: int = 3,
) -> dict:
  """Stride-time and knee-impulse CV of ``n`` walkers (see the module docstring).

  Args:
    values: ``(n, T, C)`` channels at period ``dt``.
    names: the ``C`` channel names.
    strides: ``(n, S)`` stride windows (``valid`` marks the counted ones).
    dt: sample period (s).
    channel: the knee force whose impulse is measured (default: the prosthetic knee's
      bone-on-bone vertical force).
    min_strides: walkers with fewer counted strides are left out of the walker-level CVs.

  Returns:
    dict: ``stride_time_cv``, ``knee_impulse_cv`` (walker-level means), ``*_cv_walkers``
    (per walker, None if left out), ``*_cv_pooled``, ``stride_time_mean`` (s),
    ``knee_impulse_mean`` (N·s), ``strides`` (counted, per walker), ``walkers_counted``.
  """
  force = _per_stride(values, names, strides, channel)
  start, stop, valid = (np.asarray(a) for a in strides)
  per_time, per_imp = [], []
  for w in range(force.shape[0]):
    ks = np.nonzero(valid[w])[0]
    per_time.append((stop[w, ks] - start[w, ks]) * dt)
    imp = np.asarray(
      metrics_lib.vertical_knee_impulse(
        force[w], metrics_lib.StrideWindows(start[w], stop[w], valid[w]), dt
      )
    )
    per_imp.append(imp[ks])
  ok = [len(t) >= min_strides for t in per_time]

  def walker_level(per):
    cvs = [_cv(x) if k else None for x, k in zip(per, ok)]
    good = [c for c in cvs if c is not None]
    return (float(np.mean(good)) if good else float("nan")), cvs

  t_cv, t_walkers = walker_level(per_time)
  i_cv, i_walkers = walker_level(per_imp)
  all_t = np.concatenate(per_time) if per_time else np.zeros(0)
  all_i = np.concatenate(per_imp) if per_imp else np.zeros(0)
  return dict(
    stride_time_cv=t_cv,
    knee_impulse_cv=i_cv,
    stride_time_cv_walkers=t_walkers,
    knee_impulse_cv_walkers=i_walkers,
    stride_time_cv_pooled=_cv(all_t),
    knee_impulse_cv_pooled=_cv(all_i),
    stride_time_mean=float(np.mean(all_t)) if all_t.size else float("nan"),
    knee_impulse_mean=float(np.mean(all_i)) if all_i.size else float("nan"),
    strides=[int(len(t)) for t in per_time],
    walkers_counted=int(sum(ok)),
  )


def ankle_work(
  values,
  names,
  strides: metrics_lib.StrideWindows,
  dt: float,
  body_mass: float,
  torque: str = "prosthesis_torque",
  velocity: str = "prosthesis_ankle_velocity",
) -> dict:
  """Peak plantarflexion torque and ankle work of the prosthesis per counted stride.

  Plantarflexion torque is ``-tau`` (the channels are dorsiflexing positive); the power is
  ``tau thetadot``, integrated over the stride by the metrics' trapezoid rule.

  Returns:
    dict of means over every counted stride: ``peak_pf_torque`` (N·m), ``peak_pf_torque_per_kg``
    (N·m/kg), ``net_work``, ``positive_work``, ``negative_work`` (J per stride), and
    ``strides``.
  """
  tau = _per_stride(values, names, strides, torque)
  power = tau * _per_stride(values, names, strides, velocity)
  start, stop, valid = (np.asarray(a) for a in strides)
  cols: dict[str, list] = {k: [] for k in ("peak", "net", "pos", "neg")}
  for w in range(tau.shape[0]):
    win = metrics_lib.StrideWindows(start[w], stop[w], valid[w])
    ks = np.nonzero(valid[w])[0]
    cols["peak"].append(np.asarray(metrics_lib.stride_peak(-tau[w], win))[ks])
    p = np.stack([power[w], np.maximum(power[w], 0.0), np.minimum(power[w], 0.0)], 1)
    integ = np.asarray(metrics_lib.stride_integral(p, win, dt))[ks]
    for i, k in enumerate(("net", "pos", "neg")):
      cols[k].append(integ[:, i])
  got = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
  mean = lambda x: float(np.mean(x)) if x.size else float("nan")
  return dict(
    peak_pf_torque=mean(got["peak"]),
    peak_pf_torque_per_kg=mean(got["peak"]) / float(body_mass),
    net_work=mean(got["net"]),
    positive_work=mean(got["pos"]),
    negative_work=mean(got["neg"]),
    strides=int(got["peak"].size),
  )
