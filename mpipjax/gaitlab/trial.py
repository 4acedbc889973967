"""A gait-lab trial: named signals on one time base, their units, and gait events.

Every reader (:mod:`~mpipjax.gaitlab.c3d`, :mod:`~mpipjax.gaitlab.opensim`,
:mod:`~mpipjax.gaitlab.csvfile`) returns a :class:`Trial`; the channel mapping
(:mod:`~mpipjax.gaitlab.mapping`) and the stride segmentation
(:mod:`~mpipjax.gaitlab.segmentation`) read it. A signal is one ``(T,)`` float64 array: a C3D
point is three signals ``<label>_x``, ``_y``, ``_z``. Values are kept as the file has them
(NaN included: the mapping reports them); units are converted only when a signal becomes a
channel.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["Trial", "join", "EVENT_NAMES"]

# Gait events a trial may carry, as sample indices: heel strikes of each side.
EVENT_NAMES = ("heel_strike_r", "heel_strike_l")


def _listing(names: Sequence[str], limit: int = 24) -> str:
  names = list(names)
  head = ", ".join(names[:limit])
  return head + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


@dataclasses.dataclass(frozen=True)
class Trial:
  """One recording.

  Attributes:
    source: the file (or files joined with ``+``) it was read from, for messages.
    rate: samples per second (Hz).
    signals: name -> ``(T,)`` float64 samples, all of one length ``T >= 2``.
    units: name -> the signal's unit as the file states it ("" where it states none).
    events: ``heel_strike_r`` / ``heel_strike_l`` -> increasing sample indices (the file's own
      gait events; empty where it has none).
  """

  source: str
  rate: float
  signals: Mapping[str, np.ndarray]
  units: Mapping[str, str]
  events: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    if not (np.isfinite(self.rate) and self.rate > 0):
      raise ValueError(f"{self.source}: expected a positive sample rate, got {self.rate!r} Hz")
    if not self.signals:
      raise ValueError(f"{self.source}: no signals")
    lengths = {np.shape(v)[0] if np.ndim(v) == 1 else -1 for v in self.signals.values()}
    if len(lengths) != 1 or min(lengths) < 2:
      raise ValueError(
        f"{self.source}: every signal must be 1-D of one length >= 2, got lengths {lengths}"
      )
    missing = [n for n in self.signals if n not in self.units]
    if missing:
      raise ValueError(f"{self.source}: signals without a unit entry: {missing}")
    for k, v in self.events.items():
      if k not in EVENT_NAMES:
        raise ValueError(f"{self.source}: unknown event {k!r}; expected one of {EVENT_NAMES}")
      idx = np.asarray(v)
      if idx.size and (np.any(np.diff(idx) <= 0) or idx[0] < 0 or idx[-1] >= self.length):
        raise ValueError(
          f"{self.source}: {k} events must be increasing sample indices in [0, {self.length}), "
          f"got {idx.tolist()}"
        )

  @property
  def length(self) -> int:
    return int(np.shape(next(iter(self.signals.values())))[0])

  @property
  def names(self) -> list[str]:
    return list(self.signals)

  def signal(self, name: str, what: str) -> np.ndarray:
    """The signal `name`, or a ValueError naming `what` (the config key) and the signals."""
    if name not in self.signals:
      raise ValueError(
        f"{what}: no signal {name!r} in {self.source}; its signals: {_listing(self.names)}"
      )
    return np.asarray(self.signals[name], np.float64)

  def unit(self, name: str) -> str:
    return self.units[name]

  def resampled(self, rate: float) -> Trial:
    """The trial at `rate` Hz over the same time span, signals linearly interpolated, events
    moved to the nearest new sample."""
    if rate == self.rate:
      return self
    t_old = np.arange(self.length) / self.rate
    n = int(np.floor(t_old[-1] * rate + 1e-9)) + 1
    t_new = np.arange(n) / rate
    signals = {k: np.interp(t_new, t_old, np.asarray(v, float)) for k, v in self.signals.items()}
    events = {
      k: np.unique(np.clip(np.round(np.asarray(v) * rate / self.rate), 0, n - 1).astype(np.int64))
      for k, v in self.events.items()
    }
    return Trial(self.source, float(rate), signals, dict(self.units), events)


def join(trials: Sequence[Trial]) -> Trial:
  """One trial from several files of one recording (e.g. OpenSim's coordinates and GRF files):
  the signals of the others interpolated onto the first one's time base; events of all.

  Raises:
    ValueError: a signal name in two files, or a file shorter than the first.
  """
  first = trials[0]
  if len(trials) == 1:
    return first
  signals = dict(first.signals)
  units = dict(first.units)
  events = {k: np.asarray(v) for k, v in first.events.items()}
  t = np.arange(first.length) / first.rate
  for other in trials[1:]:
    t_other = np.arange(other.length) / other.rate
    if t_other[-1] < t[-1] - 0.5 / first.rate:
      raise ValueError(
        f"{other.source}: ends at {t_other[-1]:.3f} s, before {first.source} "
        f"({t[-1]:.3f} s); files joined with '+' must cover the first file's time"
      )
    for k, v in other.signals.items():
      if k in signals:
        raise ValueError(
          f"{other.source}: signal {k!r} is also in {first.source}; joined files need "
          "distinct signal names"
        )
      signals[k] = np.interp(t, t_other, np.asarray(v, float))
      units[k] = other.units[k]
    for k, v in other.events.items():
      moved = np.round(np.asarray(v) * first.rate / other.rate).astype(np.int64)
      if moved.size and moved[-1] >= first.length:
        raise ValueError(
          f"{other.source}: a {k} event at {moved[-1] / first.rate:.3f} s lies after the end of "
          f"{first.source} ({t[-1]:.3f} s)"
        )
      events[k] = np.unique(np.concatenate([events.get(k, np.zeros(0, np.int64)), moved]))
  source = "+".join(tr.source for tr in trials)
  return Trial(source, first.rate, signals, units, events)
