"""Per-stride gait metrics as pure JAX functions, and their host-side summaries.

Everything in the first part is a function of **one walker**: time-major arrays of a fixed-length
recording sampled every ``dt`` seconds, and a :class:`StrideWindows` of fixed length ``S`` that
selects the strides by sample index (padded strides carry ``valid = False``). Batch over walkers
with ``jax.vmap``; nothing recompiles as values change.

A stride ``k`` spans the closed sample interval ``[start_k, stop_k]`` (heel strike to the next heel
strike of the same foot), ``t_k = (stop_k - start_k) dt`` seconds. Integrals are trapezoidal::

    I_k[f] = dt * (sum_{t=start_k}^{stop_k} f_t - (f_{start_k} + f_{stop_k}) / 2)

which is exact for profiles that are linear between samples. Durations count the half-open
``[start_k, stop_k)`` samples. Entries of invalid strides are 0 (use ``valid``).

Metrics (SI units; sides ``r`` / ``l``; the prosthesis is on one side, ``prosthesis_side``):

* vertical knee impulse (N·s): ``I[max(F_knee_z, 0)]`` of the knee force's vertical component,
  **compression positive** (``sensors.knee_reaction_vertical_*``, or the bone-on-bone
  ``knee_contact_vertical_*``); tensile samples (``F < 0``) contribute 0 (the clip is applied to
  the samples, then the trapezoid).
* medial knee impulse (N·m·s): ``I[max(M_add, 0)]`` of the external knee adduction moment. Only a
  3D model has it: for a planar model it is *not available*, never a number
  (:func:`medial_knee_impulse` raises :class:`MetricUnavailable`, :class:`StrideMetrics` holds
  ``None``, :func:`format_cell` prints ``n/a``).
* muscle impulse (N·s): ``I[sum_g F_g]`` of the summed tensions of the paper's six groups
  (hamstrings, biceps femoris short head, vasti, rectus femoris, iliopsoas, gluteus maximus), per
  leg; the paper sums the right leg, the amputated side of its model (all six groups are thigh and
  hip muscles a transtibial amputee keeps), i.e. ``muscle_impulse_<prosthesis_side>``.
* prosthetic impulse: ``I[|tau|]`` of the prosthesis ankle torque (N·m·s), and ``I[max(F_z, 0)]``
  of the prosthetic foot's vertical ground reaction force (N·s).
* peak heel / toe / knee force (body weights): ``max_{[start, stop]} F / (m g)``.
* impact ankle angle (deg): the prosthesis ankle angle at the stride's opening heel strike
  (dorsiflexion positive, as the input).
* walking speed (m/s): ``(x_pelvis[stop] - x_pelvis[start]) / t_k``.
* stance time (s): the time the foot is in contact (by default vertical GRF ``> 20 N``) within the
  stride window (one gait cycle holds one stance of each foot; in steady gait this equals the
  stance duration, and it is defined for the contralateral foot whose stance straddles the
  window's heel strikes).
* step length (m): the forward distance between successive contralateral footfalls; the footfall
  position of a foot is its centre of pressure at its heel strike (first loaded sample).
  ``step_ref = x_ref(stop) - x_other(hs_other)``, ``step_other = x_other(hs_other) - x_ref(start)``
  with ``hs_other`` the first contralateral heel strike in ``(start, stop]``.
* symmetry index (dimensionless; x100 for percent): ``SI = 2 (R - L) / (R + L)``: 0 for a
  symmetric gait, positive when the right value is larger.
* falls per 1000 strides: ``1000 * falls / strides``.

Host side (NumPy): :func:`summarize` gives mean ± sd over valid strides with the stride count and,
against a baseline, paired differences with a Student-t confidence interval
(:func:`mpipjax.biomech.stats.mean_ci`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax.biomech import stats as stats_lib

__all__ = [
  "SIDES",
  "StrideWindows",
  "windows_from_heel_strikes",
  "windows_from_events",
  "MetricUnavailable",
  "PLANAR_MEDIAL_REASON",
  "stride_integral",
  "stride_peak",
  "stride_duration",
  "vertical_knee_impulse",
  "medial_knee_impulse",
  "muscle_impulse",
  "prosthetic_torque_impulse",
  "prosthetic_grf_impulse",
  "peak_body_weights",
  "impact_ankle_angle",
  "walking_speed",
  "stance_time",
  "step_lengths",
  "symmetry_index",
  "first_fall_index",
  "falls_per_1000_strides",
  "GaitSignals",
  "gait_signals",
  "StrideMetrics",
  "UNITS",
  "stride_metrics",
  "PairedDifference",
  "Summary",
  "summarize",
  "summarize_metrics",
  "format_cell",
  "format_difference",
  "format_row",
]

SIDES = ("r", "l")
GRAVITY = 9.81  # m/s^2
PLANAR_MEDIAL_REASON = (
  "medial (adduction) knee impulse needs a 3D model: a planar model has no frontal-plane knee "
  "moment, so it is not reported (n/a)"
)


class MetricUnavailable(ValueError):
  """A metric the model cannot produce (e.g. the medial knee impulse of a planar model)."""


class StrideWindows(NamedTuple):
  """Fixed-length stride windows of one recording (sample indices; JAX, traced; the closed loop
  builds them as NumPy arrays on the host).

  Unlike :class:`mpipjax.biomech.strides.Strides` (host-side, resampled cycles of the strides
  that exist), these are ``S`` fixed slots of a padded recording, so metrics vmap over walkers.

  Attributes:
    start: Int[Array, "S"], sample of the heel strike opening each stride.
    stop: Int[Array, "S"], sample of the next heel strike of the same foot (closes the stride).
    valid: Bool[Array, "S"], False for padding (and strides the caller excludes, e.g. a fall).
  """

  start: jnp.ndarray | np.ndarray
  stop: jnp.ndarray | np.ndarray
  valid: jnp.ndarray | np.ndarray


def windows_from_heel_strikes(heel_strikes, n_heel_strikes) -> StrideWindows:
  """Stride windows between consecutive heel strikes of one foot.

  Args:
    heel_strikes: Int[Array, "K"], heel-strike sample indices in time order; entries at and after
      ``n_heel_strikes`` are padding (any value).
    n_heel_strikes: number of real heel strikes (may be traced).

  Returns:
    ``K - 1`` windows; window ``k`` is ``[hs_k, hs_{k+1}]``, valid iff ``k + 1 < n_heel_strikes``.
  """
  hs = jnp.asarray(heel_strikes)
  if hs.ndim != 1 or hs.shape[0] < 2:
    raise ValueError(f"heel_strikes: expected a (K,) index array with K >= 2, got {hs.shape}")
  valid = jnp.arange(hs.shape[0] - 1) + 1 < n_heel_strikes
  start = jnp.where(valid, hs[:-1], 0)
  stop = jnp.where(valid, hs[1:], 0)
  return StrideWindows(start.astype(jnp.int32), stop.astype(jnp.int32), valid)


def windows_from_events(heel_strike, max_strides: int, alive=None) -> StrideWindows:
  """Stride windows from a heel-strike mask (e.g. ``events.detect(...).heel_strike``), jittable.

  Args:
    heel_strike: Bool[Array, "T"], True at the heel strikes of the reference (prosthetic) foot.
    max_strides: ``S``, the number of slots (static); later strides are dropped.
    alive: optional Bool[Array, "T"] (``Recording.alive``): a stride is valid only if the walker
      is alive at its closing heel strike (strides during or after a fall are excluded).

  Returns:
    :class:`StrideWindows` with ``S = max_strides`` slots.
  """
  hs_mask = jnp.asarray(heel_strike, bool)
  if hs_mask.ndim != 1:
    raise ValueError(f"heel_strike: expected a (T,) mask, got shape {hs_mask.shape}")
  (idx,) = jnp.nonzero(hs_mask, size=max_strides + 1, fill_value=0)
  w = windows_from_heel_strikes(idx, jnp.sum(hs_mask))
  if alive is not None:
    w = w._replace(valid=w.valid & jnp.asarray(alive, bool)[w.stop])
  return w


# ------------------------------------------------------------------------------------------
# per-stride reductions


def _as_columns(name: str, x, n_time: int | None = None) -> jnp.ndarray:
  x = jnp.asarray(x)
  if x.ndim not in (1, 2):
    raise ValueError(f"{name}: expected a (T,) or (T, n) array, got shape {x.shape}")
  if n_time is not None and x.shape[0] != n_time:
    raise ValueError(f"{name}: expected {n_time} samples along axis 0, got shape {x.shape}")
  return x.reshape(x.shape[0], -1)


def _check_strides(strides: StrideWindows) -> StrideWindows:
  start, stop, valid = (jnp.asarray(a) for a in strides)
  if start.ndim != 1 or start.shape != stop.shape or start.shape != valid.shape:
    raise ValueError(
      f"strides: start, stop and valid must be (S,) arrays of one shape, got "
      f"{start.shape}, {stop.shape}, {valid.shape}"
    )
  return StrideWindows(start, stop, valid.astype(bool))


@jax.jit  # compiled once per shape even when called eagerly; inlined under an outer jit
def _reduce(strides: StrideWindows, dt, integrands=None, peaks=None, indicators=None):
  """One pass over the strides: trapezoid integrals (S, Q), maxima (S, P), durations (S, R).

  Strides are processed one after another (``lax.map``) so memory stays O(T) per walker.
  """
  strides = _check_strides(strides)
  arrays = [a for a in (integrands, peaks, indicators) if a is not None]
  n_time = arrays[0].shape[0]
  t = jnp.arange(n_time)
  dtype = jnp.result_type(*arrays, 1.0)  # float; float64 inputs stay float64 under x64
  dt = jnp.asarray(dt, dtype)

  def one(window):
    s, e = window
    inside = (t >= s) & (t <= e)
    out = []
    if integrands is not None:
      w = dt * (inside.astype(dtype) - 0.5 * (t == s) - 0.5 * (t == e))
      out.append(w @ integrands.astype(dtype))
    if peaks is not None:
      out.append(jnp.max(jnp.where(inside[:, None], peaks.astype(dtype), -jnp.inf), axis=0))
    if indicators is not None:
      half_open = (inside & (t < e)).astype(dtype)
      out.append(dt * (half_open @ indicators.astype(dtype)))
    return tuple(out)

  res = jax.lax.map(one, (strides.start, strides.stop))
  return tuple(jnp.where(strides.valid[:, None], r, 0.0) for r in res)


def stride_integral(signal, strides: StrideWindows, dt) -> jnp.ndarray:
  """Trapezoidal integral of ``signal`` over each stride (units: signal unit × s).

  Args:
    signal: Float[Array, "T"] or Float[Array, "T n"].
    strides: the stride windows.
    dt: sample period (s).

  Returns:
    ``(S,)`` or ``(S, n)``; 0 for invalid strides.
  """
  x = jnp.asarray(signal)
  (out,) = _reduce(strides, dt, integrands=_as_columns("signal", x))
  return out[:, 0] if x.ndim == 1 else out


def stride_peak(signal, strides: StrideWindows) -> jnp.ndarray:
  """Maximum of ``signal`` over each closed stride window ``[start, stop]``; 0 for invalid
  strides."""
  x = jnp.asarray(signal)
  (out,) = _reduce(strides, 1.0, peaks=_as_columns("signal", x))
  return out[:, 0] if x.ndim == 1 else out


def stride_duration(indicator, strides: StrideWindows, dt) -> jnp.ndarray:
  """Time (s) within each stride's ``[start, stop)`` samples where ``indicator`` is true."""
  x = jnp.asarray(indicator)
  (out,) = _reduce(strides, dt, indicators=_as_columns("indicator", x))
  return out[:, 0] if x.ndim == 1 else out


def vertical_knee_impulse(knee_force_vertical, strides: StrideWindows, dt) -> jnp.ndarray:
  """Vertical knee impulse (N·s) per stride: ``∫ max(F, 0) dt``.

  Args:
    knee_force_vertical: Float[Array, "T"] (or ``"T 2"`` for both knees), the vertical component
      of the knee reaction force in N, **compression positive** (the thigh pressing down on the
      shank). Tensile (negative) samples contribute 0.
    strides: the stride windows.
    dt: sample period (s).
  """
  return stride_integral(jnp.maximum(jnp.asarray(knee_force_vertical), 0.0), strides, dt)


def medial_knee_impulse(knee_adduction_moment, strides: StrideWindows, dt, *, planar: bool):
  """Medial (adduction) knee impulse (N·m·s) per stride: ``∫ max(M_add, 0) dt``.

  Args:
    knee_adduction_moment: Float[Array, "T"] (or ``"T 2"``), the external knee adduction moment
      (N·m, adduction positive) of a 3D model.
    strides: the stride windows.
    dt: sample period (s).
    planar: True for a planar (sagittal) model.

  Raises:
    MetricUnavailable: if ``planar`` or no moment is given: a planar model has no frontal-plane
      moment, so the metric is n/a, never a number.
  """
  if planar or knee_adduction_moment is None:
    raise MetricUnavailable(PLANAR_MEDIAL_REASON)
  return stride_integral(jnp.maximum(jnp.asarray(knee_adduction_moment), 0.0), strides, dt)


def muscle_impulse(muscle_forces, strides: StrideWindows, dt) -> jnp.ndarray:
  """Muscle impulse (N·s) per stride: ``∫ sum_g F_g dt``.

  Args:
    muscle_forces: Float[Array, "T n_groups"] tensions (N, pulling positive) of the paper's six
      groups (hamstrings, biceps femoris short head, vasti, rectus femoris, iliopsoas, gluteus
      maximus) of one leg, or Float[Array, "T"] already summed.
    strides: the stride windows.
    dt: sample period (s).
  """
  f = _as_columns("muscle_forces", muscle_forces)
  return stride_integral(jnp.sum(f, axis=1), strides, dt)


def prosthetic_torque_impulse(ankle_torque, strides: StrideWindows, dt) -> jnp.ndarray:
  """Prosthetic torque impulse (N·m·s) per stride: ``∫ |tau| dt`` of the prosthesis ankle
  torque (N·m)."""
  return stride_integral(jnp.abs(jnp.asarray(ankle_torque)), strides, dt)


def prosthetic_grf_impulse(grf_vertical, strides: StrideWindows, dt) -> jnp.ndarray:
  """Prosthetic-foot vertical GRF impulse (N·s) per stride: ``∫ max(F_z, 0) dt`` (a contact
  force cannot pull; negative round-off contributes 0)."""
  return stride_integral(jnp.maximum(jnp.asarray(grf_vertical), 0.0), strides, dt)


def peak_body_weights(force, strides: StrideWindows, body_mass, gravity=GRAVITY) -> jnp.ndarray:
  """Peak force per stride in body weights: ``max F / (m g)`` (``force`` in N, mass in kg)."""
  return stride_peak(force, strides) / (jnp.asarray(body_mass) * gravity)


def impact_ankle_angle(ankle_angle, strides: StrideWindows) -> jnp.ndarray:
  """Ankle angle (degrees) at each stride's opening heel strike; ``ankle_angle`` in rad
  (dorsiflexion positive). 0 for invalid strides."""
  strides = _check_strides(strides)
  a = jnp.asarray(ankle_angle)
  return jnp.where(strides.valid, jnp.rad2deg(a[strides.start]), 0.0)


def walking_speed(pelvis_x, strides: StrideWindows, dt) -> jnp.ndarray:
  """Mean forward speed (m/s) per stride from the pelvis's world ``x`` (m)."""
  strides = _check_strides(strides)
  x = jnp.asarray(pelvis_x)
  duration = jnp.maximum(strides.stop - strides.start, 1) * jnp.asarray(dt, x.dtype)
  return jnp.where(strides.valid, (x[strides.stop] - x[strides.start]) / duration, 0.0)


def stance_time(contact, strides: StrideWindows, dt) -> jnp.ndarray:
  """Time (s) each foot is in contact within each stride's ``[start, stop)`` samples.

  Args:
    contact: Bool[Array, "T"] or Bool[Array, "T 2"] (one column per foot), e.g.
      ``grf_vertical > 20.0`` or ``events.detect(...).contact``.
    strides: the stride windows.
    dt: sample period (s).
  """
  return stride_duration(jnp.asarray(contact, bool), strides, dt)


def step_lengths(foot_x_ref, foot_x_other, contact_other, strides: StrideWindows):
  """Step lengths (m) of the reference foot (whose heel strikes bound the strides) and the other.

  The footfall position of a foot is ``foot_x`` at its heel strike (its centre of pressure at the
  first contact sample). ``hs_other`` is the first sample in ``(start, stop]`` where the other foot
  comes into contact (``contact_other`` rises).

  Args:
    foot_x_ref, foot_x_other: Float[Array, "T"], world ``x`` (m) of each foot's centre of pressure.
    contact_other: Bool[Array, "T"], the other foot is in contact (e.g. ``grf > 20.0``).
    strides: the stride windows (reference-foot heel strikes).

  Returns:
    ``(step_ref, step_other, found)``: ``(S,)`` each;
    ``step_ref = x_ref(stop) - x_other(hs_other)``, ``step_other = x_other(hs_other) - x_ref(start)``;
    ``found`` is False (and the steps 0) where the stride is invalid or has no contralateral heel
    strike.
  """
  strides = _check_strides(strides)
  xr, xo = jnp.asarray(foot_x_ref), jnp.asarray(foot_x_other)
  loaded = jnp.asarray(contact_other, bool)
  rising = loaded & ~jnp.concatenate([loaded[:1], loaded[:-1]])
  n_time = loaded.shape[0]
  # next_rise[t]: first rising edge at or after t (n_time if none); O(T), no (S, T) mask
  next_rise = jax.lax.cummin(jnp.where(rising, jnp.arange(n_time), n_time), reverse=True)
  hs_other = next_rise[jnp.minimum(strides.start + 1, n_time - 1)]
  found = strides.valid & (strides.start + 1 < n_time) & (hs_other <= strides.stop)
  hs_other = jnp.minimum(hs_other, n_time - 1)
  step_ref = xr[strides.stop] - xo[hs_other]
  step_other = xo[hs_other] - xr[strides.start]
  return jnp.where(found, step_ref, 0.0), jnp.where(found, step_other, 0.0), found


def symmetry_index(right, left):
  """Symmetry index ``SI = 2 (R - L) / (R + L)`` (dimensionless; x100 for percent).

  0 for a symmetric gait; positive when the right-side value is larger. 0 where ``R + L = 0``.
  """
  r, l = jnp.asarray(right), jnp.asarray(left)
  total = r + l
  return jnp.where(total != 0, 2.0 * (r - l) / jnp.where(total != 0, total, 1.0), 0.0)


def first_fall_index(pelvis_z, fall_height) -> jnp.ndarray:
  """First sample where the pelvis height (m) is below ``fall_height`` (m); -1 if none."""
  below = jnp.asarray(pelvis_z) < fall_height
  return jnp.where(jnp.any(below), jnp.argmax(below), -1)


def falls_per_1000_strides(fell, n_strides) -> jnp.ndarray:
  """Falls per 1000 strides over walkers: ``1000 * sum(fell) / sum(n_strides)``.

  Args:
    fell: Bool[Array, "B"], whether each walker fell.
    n_strides: Int[Array, "B"], strides each walker completed (before any fall). 0 strides
      overall gives ``inf`` if someone fell, else 0.
  """
  falls = jnp.sum(jnp.asarray(fell).astype(jnp.float32))
  strides = jnp.sum(jnp.asarray(n_strides)).astype(falls.dtype)
  return jnp.where(
    strides > 0, 1000.0 * falls / jnp.maximum(strides, 1.0), jnp.where(falls > 0, jnp.inf, 0.0)
  )


# ------------------------------------------------------------------------------------------
# all metrics of one recording


class GaitSignals(NamedTuple):
  """The signals the metrics need, of one walker (time-major, SI units; side axis ``(r, l)``).

  Attributes:
    knee_force_vertical: Float[Array, "T 2"], knee force, vertical, compression positive (N).
    muscle_forces: Float[Array, "T 2 G"], tensions of the paper's six groups per side (N).
    prosthesis_torque: Float[Array, "T"], prosthesis ankle torque (N·m).
    grf_vertical: Float[Array, "T 2"], vertical ground reaction force per foot (N).
    heel_force, toe_force: Float[Array, "T 2"], heel / toe normal contact force (N).
    ankle_angle: Float[Array, "T"], prosthesis ankle angle (rad, dorsiflexion positive).
    pelvis_x: Float[Array, "T"], pelvis forward position (m).
    foot_x: Float[Array, "T 2"], world x of each foot's centre of pressure (m).
    knee_adduction_moment: Float[Array, "T 2"] external knee adduction moment (N·m) of a 3D
      model, or ``None`` for a planar model (the medial impulse is then n/a).
  """

  knee_force_vertical: jnp.ndarray
  muscle_forces: jnp.ndarray
  prosthesis_torque: jnp.ndarray
  grf_vertical: jnp.ndarray
  heel_force: jnp.ndarray
  toe_force: jnp.ndarray
  ankle_angle: jnp.ndarray
  pelvis_x: jnp.ndarray
  foot_x: jnp.ndarray
  knee_adduction_moment: jnp.ndarray | None = None


def gait_signals(
  values,
  channel_names: Sequence[str],
  muscle_groups: Sequence[str] | None = None,
  knee_adduction_channels: Sequence[str] | None = None,
  knee_force_channel: str = "knee_reaction_vertical",
) -> GaitSignals:
  """Pick :class:`GaitSignals` out of a recording with :mod:`mpipjax.sim.sensors` channel names.

  Args:
    values: Float[Array, "... C"] (e.g. ``(T, C)``, or ``(T, B, C)`` from a batched rollout: then
      vmap :func:`stride_metrics` with ``in_axes=1`` for the signals).
    channel_names: the ``C`` names (``knee_reaction_vertical_{s}``, ``group_<g>_{s}``,
      ``prosthesis_torque``, ``grf_z_{s}``, ``heel_force_{s}``, ``toe_force_{s}``,
      ``prosthesis_ankle_angle``, ``pelvis_x``, ``cop_x_{s}``).
    muscle_groups: group names (default: every ``group_<g>_r`` channel present, in order).
    knee_adduction_channels: ``(r, l)`` channel names of a 3D model's knee adduction moment;
      ``None`` for a planar model.
    knee_force_channel: stem of the vertical knee force channels (``<stem>_r``, ``<stem>_l``):
      ``"knee_reaction_vertical"`` (intersegmental, what inverse dynamics estimates) or
      ``"knee_contact_vertical"`` (bone-on-bone, muscle pull included, as OpenSim's joint
      reaction that the paper integrates).

  Raises:
    ValueError: naming any missing channel.
  """
  names = list(channel_names)
  pos = {n: i for i, n in enumerate(names)}
  if muscle_groups is None:
    muscle_groups = [
      n[len("group_") : -2] for n in names if n.startswith("group_") and n.endswith("_r")
    ]
    if not muscle_groups:
      raise ValueError(f"channel_names: no group_<g>_r muscle-group channels in {names}")
  wanted = {
    "knee_force_vertical": [f"{knee_force_channel}_{s}" for s in SIDES],
    "prosthesis_torque": ["prosthesis_torque"],
    "grf_vertical": [f"grf_z_{s}" for s in SIDES],
    "heel_force": [f"heel_force_{s}" for s in SIDES],
    "toe_force": [f"toe_force_{s}" for s in SIDES],
    "ankle_angle": ["prosthesis_ankle_angle"],
    "pelvis_x": ["pelvis_x"],
    "foot_x": [f"cop_x_{s}" for s in SIDES],
  }
  muscles = [f"group_{g}_{s}" for s in SIDES for g in muscle_groups]
  extra = list(knee_adduction_channels) if knee_adduction_channels is not None else []
  missing = [n for n in sum(wanted.values(), []) + muscles + extra if n not in pos]
  if missing:
    raise ValueError(f"channel_names: missing channels {missing}; have {names}")
  v = jnp.asarray(values)
  if v.shape[-1] != len(names):
    raise ValueError(f"values: last axis {v.shape[-1]} != {len(names)} channel names")
  take = lambda cols: v[..., np.array([pos[c] for c in cols])]
  out: dict[str, Any] = {k: take(c) for k, c in wanted.items()}  # GaitSignals' fields
  for k in ("prosthesis_torque", "ankle_angle", "pelvis_x"):
    out[k] = out[k][..., 0]
  m = take(muscles)
  out["muscle_forces"] = m.reshape(m.shape[:-1] + (2, len(muscle_groups)))
  out["knee_adduction_moment"] = take(extra) if extra else None
  return GaitSignals(**out)


class StrideMetrics(NamedTuple):
  """Per-stride metrics of one walker, each ``(S,)`` (0 at invalid strides); see the module
  docstring for definitions. Suffix ``_r`` / ``_l``: side. ``medial_knee_impulse_*`` is ``None``
  for a planar model (n/a). ``valid`` marks real strides; ``steps_found`` marks strides with a
  contralateral heel strike (the step-length fields are meaningful only there). JAX arrays from
  :func:`stride_metrics`, NumPy arrays when loaded from a Table 1 result file."""

  vertical_knee_impulse_r: jnp.ndarray | np.ndarray  # N·s
  vertical_knee_impulse_l: jnp.ndarray | np.ndarray  # N·s
  medial_knee_impulse_r: jnp.ndarray | np.ndarray | None  # N·m·s, None: planar model
  medial_knee_impulse_l: jnp.ndarray | np.ndarray | None  # N·m·s, None: planar model
  muscle_impulse_r: jnp.ndarray | np.ndarray  # N·s
  muscle_impulse_l: jnp.ndarray | np.ndarray  # N·s
  prosthetic_torque_impulse: jnp.ndarray | np.ndarray  # N·m·s
  prosthetic_grf_impulse: jnp.ndarray | np.ndarray  # N·s
  peak_heel_force_r: jnp.ndarray | np.ndarray  # body weights
  peak_heel_force_l: jnp.ndarray | np.ndarray
  peak_toe_force_r: jnp.ndarray | np.ndarray
  peak_toe_force_l: jnp.ndarray | np.ndarray
  peak_knee_force_r: jnp.ndarray | np.ndarray
  peak_knee_force_l: jnp.ndarray | np.ndarray
  impact_ankle_angle: jnp.ndarray | np.ndarray  # deg
  stride_time: jnp.ndarray | np.ndarray  # s
  walking_speed: jnp.ndarray | np.ndarray  # m/s
  stance_time_r: jnp.ndarray | np.ndarray  # s
  stance_time_l: jnp.ndarray | np.ndarray  # s
  stance_time_symmetry: jnp.ndarray | np.ndarray  # SI
  step_length_r: jnp.ndarray | np.ndarray  # m
  step_length_l: jnp.ndarray | np.ndarray  # m
  step_length_symmetry: jnp.ndarray | np.ndarray  # SI
  valid: jnp.ndarray | np.ndarray  # bool
  steps_found: jnp.ndarray | np.ndarray  # bool


UNITS = {
  "vertical_knee_impulse": "N·s",
  "medial_knee_impulse": "N·m·s",
  "muscle_impulse": "N·s",
  "prosthetic_torque_impulse": "N·m·s",
  "prosthetic_grf_impulse": "N·s",
  "peak_heel_force": "BW",
  "peak_toe_force": "BW",
  "peak_knee_force": "BW",
  "impact_ankle_angle": "deg",
  "stride_time": "s",
  "walking_speed": "m/s",
  "stance_time": "s",
  "stance_time_symmetry": "SI",
  "step_length": "m",
  "step_length_symmetry": "SI",
}


def stride_metrics(
  signals: GaitSignals,
  strides: StrideWindows,
  dt,
  body_mass,
  *,
  prosthesis_side: str = "r",
  contact=None,
  contact_threshold=20.0,
  gravity=GRAVITY,
) -> StrideMetrics:
  """All per-stride metrics of one walker's recording.

  Args:
    signals: :class:`GaitSignals` of one walker (``T`` samples).
    strides: stride windows bounded by heel strikes of the **prosthetic** foot.
    dt: sample period (s).
    body_mass: kg (for body weights).
    prosthesis_side: ``"r"`` or ``"l"`` (static).
    contact: optional Bool[Array, "T 2"] contact state per foot (e.g. from
      :func:`mpipjax.biomech.events.detect`, ideally the same detector that gave the strides);
      default ``grf_vertical > contact_threshold``.
    contact_threshold: vertical GRF (N) above which a foot is in contact (if ``contact`` is None).
    gravity: m/s^2.

  Returns:
    :class:`StrideMetrics`. Pure and shape-stable: ``jax.jit(jax.vmap(...))`` over walkers.
  """
  if prosthesis_side not in SIDES:
    raise ValueError(f"prosthesis_side: expected one of {SIDES}, got {prosthesis_side!r}")
  p = SIDES.index(prosthesis_side)
  o = 1 - p
  s = signals
  n_time = jnp.asarray(s.pelvis_x).shape[0]
  strides = _check_strides(strides)
  knee = _as_columns("knee_force_vertical", s.knee_force_vertical, n_time)
  muscles = jnp.asarray(s.muscle_forces)
  if muscles.ndim != 3 or muscles.shape[:2] != (n_time, 2):
    raise ValueError(f"muscle_forces: expected (T={n_time}, 2, G), got {muscles.shape}")
  grf = _as_columns("grf_vertical", s.grf_vertical, n_time)
  heel = _as_columns("heel_force", s.heel_force, n_time)
  toe = _as_columns("toe_force", s.toe_force, n_time)
  foot_x = _as_columns("foot_x", s.foot_x, n_time)
  planar = s.knee_adduction_moment is None
  if contact is None:
    in_contact = grf > contact_threshold
  else:
    in_contact = jnp.asarray(contact, bool)
    if in_contact.shape != (n_time, 2):
      raise ValueError(f"contact: expected a (T={n_time}, 2) mask, got {in_contact.shape}")

  integrands = [
    jnp.maximum(knee, 0.0),
    jnp.sum(muscles, axis=2),
    jnp.abs(jnp.asarray(s.prosthesis_torque))[:, None],
    jnp.maximum(grf[:, p : p + 1], 0.0),
  ]
  if not planar:
    integrands.append(
      jnp.maximum(_as_columns("knee_adduction_moment", s.knee_adduction_moment, n_time), 0.0)
    )
  integ, peak, dur = _reduce(
    strides,
    dt,
    integrands=jnp.concatenate(integrands, axis=1),
    peaks=jnp.concatenate([heel, toe, knee], axis=1),
    indicators=in_contact,
  )
  bw = jnp.asarray(body_mass) * gravity
  peak = peak / bw

  step_p, step_o, found = step_lengths(foot_x[:, p], foot_x[:, o], in_contact[:, o], strides)
  step: list[Any] = [None, None]  # (r, l), both filled here
  step[p], step[o] = step_p, step_o
  stride_time = jnp.where(
    strides.valid, (strides.stop - strides.start) * jnp.asarray(dt, integ.dtype), 0.0
  )
  return StrideMetrics(
    vertical_knee_impulse_r=integ[:, 0],
    vertical_knee_impulse_l=integ[:, 1],
    medial_knee_impulse_r=None if planar else integ[:, 6],
    medial_knee_impulse_l=None if planar else integ[:, 7],
    muscle_impulse_r=integ[:, 2],
    muscle_impulse_l=integ[:, 3],
    prosthetic_torque_impulse=integ[:, 4],
    prosthetic_grf_impulse=integ[:, 5],
    peak_heel_force_r=peak[:, 0],
    peak_heel_force_l=peak[:, 1],
    peak_toe_force_r=peak[:, 2],
    peak_toe_force_l=peak[:, 3],
    peak_knee_force_r=peak[:, 4],
    peak_knee_force_l=peak[:, 5],
    impact_ankle_angle=impact_ankle_angle(s.ankle_angle, strides),
    stride_time=stride_time,
    walking_speed=walking_speed(s.pelvis_x, strides, dt),
    stance_time_r=dur[:, 0],
    stance_time_l=dur[:, 1],
    stance_time_symmetry=jnp.where(strides.valid, symmetry_index(dur[:, 0], dur[:, 1]), 0.0),
    step_length_r=step[0],
    step_length_l=step[1],
    step_length_symmetry=jnp.where(found, symmetry_index(step[0], step[1]), 0.0),
    valid=strides.valid,
    steps_found=found,
  )


# ------------------------------------------------------------------------------------------
# host side: summaries, table cells


class PairedDifference(NamedTuple):
  """Paired difference ``x - baseline`` over strides valid in both.

  Attributes: mean, sd (ddof 1), n (pairs), ci_low, ci_high (``mean ± t_{(1+level)/2, n-1} sd /
  sqrt(n)``, :func:`mpipjax.biomech.stats.paired_ci`), level, percent (``100 mean /
  mean(baseline)`` over the same pairs).
  """

  mean: float
  sd: float
  n: int
  ci_low: float
  ci_high: float
  level: float
  percent: float


class Summary(NamedTuple):
  """Mean ± sd (ddof 1) over ``n`` valid strides; ``available=False`` with ``note`` for n/a."""

  mean: float
  sd: float
  n: int
  available: bool = True
  note: str = ""
  difference: PairedDifference | None = None


def _valid_values(name, values, valid):
  x = np.asarray(values, dtype=np.float64)
  m = np.ones(x.shape, bool) if valid is None else np.asarray(valid, bool)
  if m.shape != x.shape:
    raise ValueError(f"{name}: valid mask shape {m.shape} != values shape {x.shape}")
  bad = m & ~np.isfinite(x)
  if bad.any():
    raise ValueError(f"{name}: {int(bad.sum())} non-finite value(s) at valid strides")
  return x, m


def summarize(
  values, valid=None, baseline=None, baseline_valid=None, level: float = 0.95, note: str = ""
) -> Summary:
  """Mean ± sd over valid entries, and optionally the paired difference against a baseline.

  Args:
    values: per-stride values, any shape (e.g. ``(B, S)`` walkers × strides), or ``None`` for a
      metric that is not available (gives an n/a summary carrying ``note``).
    valid: bool mask of the same shape (default: all).
    baseline: values of the baseline controller on the **same walkers and strides** (same shape);
      pairs are entries valid in both. For walker-level inference pass per-walker means instead.
    baseline_valid: its mask (default: all).
    level: confidence level of the interval.
    note: reason shown for n/a.

  Returns:
    :class:`Summary`; ``sd`` is NaN for ``n < 2``, and the interval is NaN for fewer than 2 pairs.
  """
  if values is None:
    return Summary(math.nan, math.nan, 0, False, note or "not available")
  x, m = _valid_values("values", values, valid)
  n = int(m.sum())
  mean = float(x[m].mean()) if n else math.nan
  sd = float(x[m].std(ddof=1)) if n > 1 else math.nan
  diff = None
  if baseline is not None:
    b, bm = _valid_values("baseline", baseline, baseline_valid)
    if b.shape != x.shape:
      raise ValueError(f"baseline: shape {b.shape} != values shape {x.shape} (pairs need both)")
    pair = m & bm
    ci = stats_lib.paired_ci(x[pair], b[pair], level)
    k = ci.n
    bmean = float(b[pair].mean()) if k else math.nan
    percent = 100.0 * ci.mean / bmean if k and bmean != 0 else math.nan
    diff = PairedDifference(ci.mean, ci.sd, k, ci.ci_low, ci.ci_high, level, percent)
  return Summary(mean, sd, n, True, note, diff)


def summarize_metrics(
  metrics: StrideMetrics, baseline: StrideMetrics | None = None, level: float = 0.95
) -> dict[str, Summary]:
  """:func:`summarize` every field of (batched) :class:`StrideMetrics`; ``None`` fields give n/a."""
  out = {}
  for name, v in metrics._asdict().items():
    if name in ("valid", "steps_found"):
      continue
    mask_name = "steps_found" if name.startswith("step_length") else "valid"
    mask = getattr(metrics, mask_name)
    b = bm = None
    if baseline is not None:
      b, bm = getattr(baseline, name), getattr(baseline, mask_name)
    note = PLANAR_MEDIAL_REASON if name.startswith("medial") else ""
    out[name] = summarize(v, mask, b if v is not None else None, bm, level, note)
  return out


def _fmt(x: float, digits: int) -> str:
  """``x`` to ``digits`` significant figures, fixed notation (1114 -> "1114", 0.6172 -> "0.617")."""
  if not math.isfinite(x):
    return "nan"
  if x == 0:
    return "0"
  if abs(x) < 1e-3:
    return f"{x:.{digits}g}"
  decimals = max(digits - 1 - math.floor(math.log10(abs(x))), 0)
  return f"{x:.{decimals}f}"


def format_cell(summary: Summary | None, digits: int = 3) -> str:
  """``"mean ± sd"`` to ``digits`` significant figures, or ``"n/a"`` when not available."""
  if summary is None or not summary.available:
    return "n/a"
  return f"{_fmt(summary.mean, digits)} ± {_fmt(summary.sd, digits)}"


def format_difference(summary: Summary | None, digits: int = 3) -> str:
  """``"diff [lo, hi] (pct%)"`` of the paired difference, or ``"n/a"``."""
  if summary is None or not summary.available or summary.difference is None:
    return "n/a"
  d = summary.difference
  return (
    f"{_fmt(d.mean, digits)} [{_fmt(d.ci_low, digits)}, {_fmt(d.ci_high, digits)}] "
    f"({d.percent:+.1f}%)"
  )


def format_row(
  label: str, cells: Sequence[Summary | None], digits: int = 3, differences: bool = False
) -> str:
  """One Markdown table row: ``| label | cell | ... |`` (n/a for unavailable metrics)."""
  fmt = format_difference if differences else format_cell
  return "| " + " | ".join([label] + [fmt(c, digits) for c in cells]) + " |"
