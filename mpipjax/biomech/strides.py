"""Stride segmentation at one side's heel strikes and resampling to percent of the gait cycle.

**Cutting** (:func:`cut_strides`, settings in a :class:`StrideCut`): heel strikes of one foot are
found in its load (heel + toe normal force) by one of two detectors, and the strides between
consecutive strikes are kept by count and duration. This is the one segmenter of the project: the
demonstrations (``sim.demos``) and the closed-loop evaluation (``closed_loop``) both cut with it.

* ``"hold"``: a strike is a sample where the load rises above ``on`` (not at sample 0) and stays
  above it for the next ``hold`` seconds (the strike sample included), at least ``min_gap``
  seconds after the previous strike. A toe tap in swing shorter than ``hold`` is no strike, but
  chatter across ``on`` at touch-down delays the strike until the load stays up. The
  demonstrations use it (``sim.demos.stride_cut``), as does the walker's tuner
  (``tune.evaluate.STRIDE_CUT``).
* ``"hysteresis"``: :func:`mpipjax.biomech.events.detect`: contact from above ``on`` until below
  ``off``, contact and swing runs shorter than ``min_stance`` / ``min_swing`` seconds dropped;
  a strike is the first sample of a contact run (not sample 0). Load noise near one threshold
  does not chatter, and a strike is not delayed by a hold. The closed-loop evaluation uses it
  (``closed_loop.stride_cut``).

Then: the samples of the last ``fall_margin`` seconds before the walker's ``t_alive`` are left
out (always, or only for a walker that fell: ``margin_always``), the first ``skip`` strides are
dropped, strides of ``min_stride <= duration <= max_stride`` seconds are kept, and at most
``max_strides`` of them. Thresholds are in body weights of the ``body_weight`` argument;
durations are ``int(round(seconds / dt))`` samples, the margin ``int(fall_margin / dt)``.

**Resampling** (:func:`strides`): a stride of side ``s`` runs from one heel strike of ``s``
(sample ``h_k``) to the next (``h_{k+1}``), inclusive of both ends, so consecutive strides share their boundary sample. It is
resampled to ``n`` samples at gait-cycle fractions ``phi_j = j / (n - 1)`` (0 % to 100 %) by
linear interpolation in sample time ``h_k + phi_j (h_{k+1} - h_k)``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from mpipjax.biomech import events as events_lib

__all__ = [
  "DETECTORS",
  "StrideCut",
  "heel_strikes",
  "cut_strides",
  "stride_windows",
  "Strides",
  "segment",
  "resample",
  "strides",
]

DETECTORS = ("hold", "hysteresis")


@dataclasses.dataclass(frozen=True)
class StrideCut:
  """How heel strikes are found in one foot's load and which strides between them count.

  See the module docstring for the two detectors. The defaults are the closed-loop evaluation's
  hysteresis detector; ``hold`` and ``min_gap`` apply only to ``"hold"``, ``off``,
  ``min_stance`` and ``min_swing`` only to ``"hysteresis"``.

  Attributes:
    detector: ``"hold"`` or ``"hysteresis"``.
    on: load (body weights) above which a foot is loaded.
    off: hysteresis: load (body weights) below which contact ends, ``0 <= off <= on``.
    hold: hold: seconds the load stays above ``on`` from a strike on.
    min_gap: hold: seconds from one strike to the next at least.
    min_stance, min_swing: hysteresis: shortest contact and swing runs (s).
    skip: strides dropped at the start of each walker (start-up transient).
    min_stride, max_stride: strides outside ``[min_stride, max_stride]`` s are dropped.
    fall_margin: seconds before ``t_alive`` whose samples are not searched for strikes.
    margin_always: leave out ``fall_margin`` for every walker (True) or only for one that fell
      (``t_alive < duration``; False).
    max_strides: keep at most this many strides per walker (None: all).
  """

  detector: str = "hysteresis"
  on: float = 0.1
  off: float = 0.05
  hold: float = 0.1
  min_gap: float = 0.3
  min_stance: float = 0.1
  min_swing: float = 0.1
  skip: int = 0
  min_stride: float = 0.0
  max_stride: float = math.inf
  fall_margin: float = 0.5
  margin_always: bool = False
  max_strides: int | None = None

  def __post_init__(self):
    if self.detector not in DETECTORS:
      raise ValueError(f"detector: expected one of {DETECTORS}, got {self.detector!r}")
    if not (math.isfinite(self.on) and math.isfinite(self.off) and 0.0 <= self.off <= self.on):
      raise ValueError(
        f"on, off: need finite 0 <= off <= on (body weights), got {self.on!r}, {self.off!r}"
      )
    for name in ("hold", "min_gap", "min_stance", "min_swing", "fall_margin"):
      v = getattr(self, name)
      if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name}: expected a finite duration >= 0 s, got {v!r}")
    if not (isinstance(self.skip, (int, np.integer)) and self.skip >= 0):
      raise ValueError(f"skip: expected an int >= 0 (strides), got {self.skip!r}")
    if not (0.0 <= self.min_stride <= self.max_stride):
      raise ValueError(
        f"min_stride, max_stride: need 0 <= min_stride <= max_stride (s), got "
        f"{self.min_stride!r}, {self.max_stride!r}"
      )
    if self.max_strides is not None and not (
      isinstance(self.max_strides, (int, np.integer)) and self.max_strides >= 0
    ):
      raise ValueError(f"max_strides: expected None or an int >= 0, got {self.max_strides!r}")


def _samples(seconds: float, dt: float) -> int:
  return int(round(seconds / dt))


def _check_dt(dt):
  if not (np.isfinite(dt) and dt > 0):
    raise ValueError(f"dt: expected a positive sample period (s), got {dt!r}")


def heel_strikes(load, dt: float, cut: StrideCut, body_weight: float = 1.0) -> np.ndarray:
  """Heel-strike sample indices of one foot over the whole of ``load`` (no margin, no selection).

  Args:
    load: ``(T,)`` foot load (heel + toe normal force), in units of which ``body_weight`` is one
      body weight (1.0: the load is in body weights).
    dt: sample period (s).
    cut: the detector and its thresholds.
    body_weight: the load of one body weight.

  Returns:
    ``(K,)`` int64 increasing indices, none at sample 0.

  Raises:
    ValueError: on a non-1-D load or a bad ``dt``.
  """
  _check_dt(dt)
  f = np.asarray(load)
  if f.ndim != 1:
    raise ValueError(f"load: expected a 1-D array, got shape {f.shape}")
  if cut.detector == "hold":
    hold, min_gap = _samples(cut.hold, dt), _samples(cut.min_gap, dt)
    on = f > cut.on * body_weight
    out: list[int] = []
    for i in np.nonzero(on[1:] & ~on[:-1])[0] + 1:
      if i + hold <= len(on) and on[i : i + hold].all() and (not out or i - out[-1] >= min_gap):
        out.append(int(i))
    return np.array(out, np.int64)
  if f.shape[0] < 2:  # no transition in fewer than 2 samples
    return np.zeros(0, np.int64)
  ev = events_lib.detect(
    f,
    cut.on * body_weight,
    cut.off * body_weight,
    max(_samples(cut.min_stance, dt), 1),  # under one sample: no minimum
    max(_samples(cut.min_swing, dt), 1),
  )
  hs = events_lib.event_indices(ev.heel_strike).astype(np.int64)
  return hs[hs > 0]  # a stance at t = 0 is no heel strike


def cut_strides(
  load,
  dt: float,
  cut: StrideCut,
  t_alive: float | None = None,
  duration: float | None = None,
  body_weight: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
  """Strides of one walker: ``(start, stop)`` sample indices of consecutive kept heel strikes.

  Args:
    load: ``(T,)`` foot load of the reference side (see :func:`heel_strikes`).
    dt: sample period (s).
    cut: detector and selection settings.
    t_alive: seconds the walker walked (None: the whole record, ``T * dt``).
    duration: seconds the walker was to walk; it fell if ``t_alive < duration`` (None: it did
      not fall). Only read when ``cut.margin_always`` is False.
    body_weight: the load of one body weight.

  Returns:
    ``(start, stop)``, ``(S,)`` int64 each: stride ``k`` runs from heel strike ``start[k]`` to
    the next heel strike ``stop[k]``.

  Raises:
    ValueError: on a bad load or ``dt``.
  """
  _check_dt(dt)
  f = np.asarray(load)
  if f.ndim != 1:
    raise ValueError(f"load: expected a 1-D array, got shape {f.shape}")
  n = f.shape[0] if t_alive is None else int(t_alive / dt)
  fell = t_alive is not None and duration is not None and t_alive < duration
  if cut.margin_always or fell:
    n -= int(cut.fall_margin / dt)
  hs = heel_strikes(f[: max(n, 0)], dt, cut, body_weight)
  a, b = hs[cut.skip : -1], hs[cut.skip + 1 :]  # consecutive strikes after the first `skip`
  keep = np.array([cut.min_stride <= (j - i) * dt <= cut.max_stride for i, j in zip(a, b)], bool)
  a, b = a[keep], b[keep]
  if cut.max_strides is not None:
    a, b = a[: cut.max_strides], b[: cut.max_strides]
  return a, b


def stride_windows(start, stop, max_strides: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Fixed-size stride slots: ``(start, stop, valid)`` of length ``max_strides`` (int32, int32,
  bool), the strides first, zeros and ``valid = False`` after them.

  Raises:
    ValueError: if there are more strides than slots or ``start`` and ``stop`` differ in size.
  """
  a, b = np.asarray(start).reshape(-1), np.asarray(stop).reshape(-1)
  if a.shape != b.shape:
    raise ValueError(f"stop: expected the shape of start {a.shape}, got {b.shape}")
  if not (isinstance(max_strides, (int, np.integer)) and max_strides >= a.size):
    raise ValueError(f"max_strides: expected an int >= {a.size} (the strides), got {max_strides!r}")
  s = int(max_strides)
  out_a, out_b, valid = np.zeros(s, np.int32), np.zeros(s, np.int32), np.zeros(s, bool)
  out_a[: a.size], out_b[: a.size], valid[: a.size] = a, b, True
  return out_a, out_b, valid


class Strides(NamedTuple):
  """Resampled strides.

  Attributes:
    cycles: ``(S, n, C)`` values at ``n`` gait-cycle fractions for ``S`` strides.
    start: ``(S,)`` first sample of each stride (a heel strike).
    stop: ``(S,)`` last sample (the next heel strike).
    duration: ``(S,)`` stride durations in seconds (``(stop - start) * dt``; NaN-free).
  """

  cycles: np.ndarray
  start: np.ndarray
  stop: np.ndarray
  duration: np.ndarray


def segment(values, strike_idx, min_len: int = 2, max_len: int | None = None) -> list[np.ndarray]:
  """Cut ``values`` (``(T, C)`` or ``(T,)``) into strides between consecutive heel strikes.

  Args:
    values: samples along axis 0.
    strike_idx: increasing heel-strike sample indices.
    min_len, max_len: keep strides with ``min_len <= stop - start <= max_len`` samples.

  Returns:
    A list of arrays ``values[start : stop + 1]``.
  """
  starts, stops = _bounds(np.asarray(values).shape[0], strike_idx, min_len, max_len)
  v = np.asarray(values)
  return [v[a : b + 1] for a, b in zip(starts, stops)]


def _bounds(T, strike_idx, min_len, max_len):
  h = np.asarray(strike_idx, dtype=np.int64).reshape(-1)
  if h.size and (np.any(np.diff(h) <= 0) or h[0] < 0 or h[-1] >= T):
    raise ValueError(f"strike_idx: expected increasing indices in [0, {T}), got {h}")
  if not (isinstance(min_len, (int, np.integer)) and min_len >= 1):
    raise ValueError(f"min_len: expected an int >= 1, got {min_len!r}")
  a, b = h[:-1], h[1:]
  keep = (b - a) >= min_len
  if max_len is not None:
    keep &= (b - a) <= max_len
  return a[keep], b[keep]


def resample(stride, n: int = 101) -> np.ndarray:
  """Linear resampling of one stride ``(L, ...)`` to ``(n, ...)`` samples (0 %..100 %)."""
  s = np.asarray(stride, dtype=float)
  if s.shape[0] < 2:
    raise ValueError(f"stride: needs >= 2 samples, got {s.shape[0]}")
  if not (isinstance(n, (int, np.integer)) and n >= 2):
    raise ValueError(f"n: expected an int >= 2, got {n!r}")
  x = np.linspace(0.0, s.shape[0] - 1, n)
  i0 = np.clip(np.floor(x).astype(int), 0, s.shape[0] - 2)
  w = (x - i0).reshape((-1,) + (1,) * (s.ndim - 1))
  return (1.0 - w) * s[i0] + w * s[i0 + 1]


def strides(
  values, strike_idx, dt: float, n: int = 101, min_len: int = 2, max_len: int | None = None
) -> Strides:
  """Segment ``values`` ``(T, C)`` at heel strikes and resample every stride to ``n`` samples.

  Args:
    values: ``(T, C)`` samples (or ``(T,)``, treated as one channel).
    strike_idx: heel-strike sample indices of the reference side.
    dt: sample period (s), for the durations.
    n: samples per resampled stride.
    min_len, max_len: stride length bounds in samples.
  """
  v = np.asarray(values, dtype=float)
  if v.ndim == 1:
    v = v[:, None]
  if not (np.isfinite(dt) and dt > 0):
    raise ValueError(f"dt: expected a positive sample period, got {dt!r}")
  a, b = _bounds(v.shape[0], strike_idx, min_len, max_len)
  cycles = (
    np.stack([resample(v[i : j + 1], n) for i, j in zip(a, b)])
    if a.size
    else np.zeros((0, n, v.shape[1]))
  )
  return Strides(cycles, a, b, (b - a) * float(dt))
