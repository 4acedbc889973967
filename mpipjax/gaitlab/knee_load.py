"""The knee load of a gait-lab trial by Newton–Euler inverse dynamics of foot and shank
(``[gaitlab.inverse_dynamics]``, :class:`mpipjax.config.KneeInverseDynamics`), as the paper
augments recorded data where no simulator reports the knee force.

From one foot's GRF and COP (force plate) and the knee, ankle, heel and toe markers:

* lab frame: the points as given when ``up = "z"``; OpenSim's (x forward, y up, z right) is
  turned to x forward, y left, z up;
* segments: the shank from the knee to the ankle centre, the foot from the heel to the toe
  marker; mass a fraction of the body mass, the COM at a fraction of the segment, principal
  inertia ``m (k L)^2`` about both transverse axes (``k``: radius of gyration as a fraction of
  the mean segment length ``L``; the long axis' inertia neglected); each segment's frame has
  its long axis and the lab's lateral (y) axis made orthogonal to it;
* loads: :func:`mpipjax.biomech.inverse_dynamics.foot_shank` with finite-difference
  kinematics (:func:`~mpipjax.biomech.inverse_dynamics.kinematics`) of the points, low-pass
  filtered first where ``marker_cutoff`` > 0; where the vertical GRF is below
  ``cop_threshold`` the COP is undefined and the ankle centre stands in for it.

Signals added for side ``s`` (:data:`SIGNALS`): ``knee_force_id_vertical_<s>`` (the vertical
compressive force, ``-F_knee[z]``, N), ``knee_force_id_{x,y,z}_<s>`` (the force the thigh
exerts on the shank, N) and ``knee_moment_id_sagittal_<s>`` (``M_knee . (0, -1, 0)``, N·m).
For a foot and shank at rest on a plate, ``knee_force_id_vertical = GRF_z - (m_foot +
m_shank) g``.
"""

from __future__ import annotations

import numpy as np

from mpipjax.config import KneeInverseDynamics
from mpipjax.gaitlab import units
from mpipjax.gaitlab.trial import Trial

__all__ = ["SIGNALS", "knee_loads", "with_knee_loads"]

SIGNALS = (
  "knee_force_id_vertical",
  "knee_force_id_x",
  "knee_force_id_y",
  "knee_force_id_z",
  "knee_moment_id_sagittal",
)
_GRAVITY = np.array([0.0, 0.0, -9.81])


def _z_up(v: np.ndarray, up: str) -> np.ndarray:
  return v if up == "z" else np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)


def _point(trial: Trial, cfg: KneeInverseDynamics, key: str, unit: str) -> np.ndarray:
  what = f"gaitlab.inverse_dynamics.{key}"
  cols = []
  for name in getattr(cfg, key):
    x = trial.signal(name, what)
    stated = trial.unit(name)
    if not stated:
      raise ValueError(
        f"{what}: signal {name!r} of {trial.source} states no unit (expected {unit})"
      )
    cols.append(x * units.factor(stated, unit, f"{what} ({name!r} of {trial.source})"))
  return _z_up(np.stack(cols, axis=1), cfg.up)


def _finite(x: np.ndarray, what: str, trial: Trial) -> None:
  bad = ~np.all(np.isfinite(x), axis=1)
  if bad.any():
    i = int(np.argmax(bad))
    raise ValueError(
      f"{what}: {int(bad.sum())} sample(s) of {trial.source} are NaN/inf, first at "
      f"{i / trial.rate:.3f} s (sample {i}); fill the gaps before import"
    )


def _low_pass(x: np.ndarray, cutoff: float, trial: Trial) -> np.ndarray:
  """Zero-lag 4th-order Butterworth low-pass of `x` ``(T, 3)`` along time."""
  from scipy import signal

  if not cutoff < trial.rate / 2:
    raise ValueError(
      f"gaitlab.inverse_dynamics.marker_cutoff: expected below half the rate of "
      f"{trial.source} ({trial.rate / 2:g} Hz), got {cutoff!r}"
    )
  b, a = signal.butter(2, cutoff / (trial.rate / 2))  # order 2, run forwards and backwards: 4
  if x.shape[0] <= 3 * max(len(a), len(b)):
    raise ValueError(
      f"gaitlab.inverse_dynamics.marker_cutoff: {trial.source} is too short to filter"
    )
  return signal.filtfilt(b, a, x, axis=0)


def _frames(long_axis: np.ndarray, what: str) -> np.ndarray:
  """``(T, 3, 3)`` rotations, columns (anterior, lateral, long axis)."""
  e3 = long_axis / np.linalg.norm(long_axis, axis=1, keepdims=True)
  e1 = np.cross(np.array([0.0, 1.0, 0.0]), e3)
  n = np.linalg.norm(e1, axis=1, keepdims=True)
  if np.any(n < 1e-6):
    raise ValueError(f"{what}: the segment lies along the lab's lateral axis; no sagittal frame")
  e1 = e1 / n
  e2 = np.cross(e3, e1)
  return np.stack([e1, e2, e3], axis=2)


def knee_loads(trial: Trial, cfg: KneeInverseDynamics) -> dict[str, tuple[np.ndarray, str]]:
  """Signal name -> ``(values (T,), unit)`` of the knee load (see the module docstring)."""
  from mpipjax.biomech import inverse_dynamics as ID

  grf = _point(trial, cfg, "grf", "N")
  cop = _point(trial, cfg, "cop", "m")
  knee, ankle, heel, toe = (_point(trial, cfg, k, "m") for k in ("knee", "ankle", "heel", "toe"))
  for key, x in (("grf", grf), ("knee", knee), ("ankle", ankle), ("heel", heel), ("toe", toe)):
    _finite(x, f"gaitlab.inverse_dynamics.{key}", trial)
  if cfg.marker_cutoff > 0:
    knee, ankle, heel, toe = (
      _low_pass(x, cfg.marker_cutoff, trial) for x in (knee, ankle, heel, toe)
    )
  unloaded = grf[:, 2] < cfg.cop_threshold
  cop = np.where(unloaded[:, None], ankle, cop)
  _finite(cop, "gaitlab.inverse_dynamics.cop (where the vertical GRF >= cop_threshold)", trial)
  dt = 1.0 / trial.rate

  def segment(proximal, distal, mass_fraction, com_fraction, gyration, what):
    axis = distal - proximal
    length = float(np.mean(np.linalg.norm(axis, axis=1)))
    m = cfg.body_mass * mass_fraction
    inertia = m * (gyration * length) ** 2
    seg = ID.Segment(np.array([0]), np.array([m]), np.array([[inertia, inertia, 0.0]]))
    com = proximal + com_fraction * axis
    kin = ID.kinematics(com[:, None, :], _frames(axis, what)[:, None], dt)
    return seg, kin

  foot, foot_kin = segment(
    heel, toe, cfg.foot_mass, cfg.foot_com, cfg.foot_gyration, "gaitlab.inverse_dynamics (foot)"
  )
  shank, shank_kin = segment(
    knee, ankle, cfg.shank_mass, cfg.shank_com, cfg.shank_gyration, "gaitlab.inverse_dynamics"
  )
  loads = ID.foot_shank(grf, cop, foot, foot_kin, shank, shank_kin, ankle, knee, _GRAVITY)
  s = cfg.side
  f, m = loads.knee_force, loads.knee_moment
  return {
    f"knee_force_id_vertical_{s}": (-f[:, 2], "N"),
    f"knee_force_id_x_{s}": (f[:, 0], "N"),
    f"knee_force_id_y_{s}": (f[:, 1], "N"),
    f"knee_force_id_z_{s}": (f[:, 2], "N"),
    f"knee_moment_id_sagittal_{s}": (-m[:, 1], "N·m"),
  }


def with_knee_loads(trial: Trial, cfg: KneeInverseDynamics) -> Trial:
  """`trial` with the knee-load signals added (unchanged when ``cfg.enabled`` is false).

  Raises:
    ValueError: a knee-load signal name the trial already has, or a bad input signal.
  """
  if not cfg.enabled:
    return trial
  signals, unit_of = dict(trial.signals), dict(trial.units)
  for name, (values, unit) in knee_loads(trial, cfg).items():
    if name in signals:
      raise ValueError(
        f"gaitlab.inverse_dynamics: {trial.source} already has a signal {name!r}; rename it"
      )
    signals[name], unit_of[name] = values, unit
  return Trial(trial.source, trial.rate, signals, unit_of, trial.events)
