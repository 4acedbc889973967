"""Strides of a trial: heel strikes from the file's gait events or a foot's vertical force, and
the strides between consecutive ones (``[gaitlab.strides]``,
:class:`mpipjax.config.StrideSegmentation`).

From the force, a heel strike is found by the project's one segmenter
(:func:`mpipjax.biomech.strides.heel_strikes`, its hysteresis detector): the first sample whose
force exceeds ``threshold`` after a swing of at least ``min_swing`` s below ``off_threshold``
(none at sample 0). A stride ``k`` is the samples ``h_k .. h_{k+1}`` (both included, as
:func:`mpipjax.biomech.strides.segment` cuts), kept when it lasts ``min_stride`` to
``max_stride`` seconds.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mpipjax.config import StrideSegmentation
from mpipjax.gaitlab import units
from mpipjax.gaitlab.trial import Trial

__all__ = ["HeelStrikes", "heel_strikes", "stride_bounds"]


class HeelStrikes(NamedTuple):
  """Heel-strike sample indices (`samples`) of one side and where they came from ("events" or the force
  signal's name)."""

  samples: np.ndarray
  source: str


def foot_force(trial: Trial, name: str) -> np.ndarray:
  """The signal `name` in N (its stated unit converted), finite everywhere."""
  what = "gaitlab.strides.force"
  x = trial.signal(name, what)
  unit = trial.unit(name)
  if not unit:
    raise ValueError(
      f"{what}: signal {name!r} of {trial.source} states no unit; state it in the file "
      "(CSV: 'name [N]') so that the threshold in N applies"
    )
  x = x * units.factor(unit, "N", f"{what} ({name!r} of {trial.source})")
  bad = ~np.isfinite(x)
  if bad.any():
    i = int(np.argmax(bad))
    raise ValueError(
      f"{what}: signal {name!r} of {trial.source} has {int(bad.sum())} NaN/inf sample(s), "
      f"first at {i / trial.rate:.3f} s (sample {i}); fill the gaps before import"
    )
  return x


def heel_strikes(trial: Trial, cfg: StrideSegmentation) -> HeelStrikes:
  """Heel strikes of ``cfg.side`` in `trial`: its events (``cfg.events`` "file", or "auto"
  where it has them), else found in the ``cfg.force`` signal.

  Raises:
    ValueError: events asked for and absent, no force signal named, a bad force signal.
  """
  key = f"heel_strike_{cfg.side}"
  events = np.asarray(trial.events.get(key, np.zeros(0, np.int64)), np.int64)
  if cfg.events == "file" or (cfg.events == "auto" and events.size):
    if not events.size:
      raise ValueError(
        f"gaitlab.strides.events: 'file', but {trial.source} has no {key} events; set "
        "events = 'force' and gaitlab.strides.force"
      )
    return HeelStrikes(events, "events")
  if not cfg.force:
    raise ValueError(
      f"gaitlab.strides.force: {trial.source} has no {key} events; name the signal of that "
      "foot's vertical force (or insole load) to find its heel strikes"
    )
  from mpipjax.biomech import strides as strides_lib

  cut = strides_lib.StrideCut(
    detector="hysteresis",
    on=cfg.threshold,
    off=cfg.off_threshold,
    min_stance=cfg.min_stance,
    min_swing=cfg.min_swing,
  )
  load = foot_force(trial, cfg.force)
  return HeelStrikes(strides_lib.heel_strikes(load, 1.0 / trial.rate, cut), cfg.force)


def stride_bounds(
  strikes: np.ndarray, rate: float, cfg: StrideSegmentation
) -> tuple[np.ndarray, np.ndarray, int]:
  """``(start, stop, left_out)``: the kept strides' first and last samples (consecutive heel
  strikes) and how many strides fell outside ``[min_stride, max_stride]``."""
  h = np.asarray(strikes, np.int64)
  a, b = h[:-1], h[1:]
  seconds = (b - a) / rate
  keep = (seconds >= cfg.min_stride) & (seconds <= cfg.max_stride)
  return a[keep], b[keep], int((~keep).sum())
