"""Stride segmentation at one side's heel strikes and resampling to percent of the gait cycle.

A stride of side ``s`` runs from one heel strike of ``s`` (sample ``h_k``) to the next
(``h_{k+1}``), inclusive of both ends, so consecutive strides share their boundary sample. It is
resampled to ``n`` samples at gait-cycle fractions ``phi_j = j / (n - 1)`` (0 % to 100 %) by
linear interpolation in sample time ``h_k + phi_j (h_{k+1} - h_k)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Strides", "segment", "resample", "strides"]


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
