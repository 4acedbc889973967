"""The channel mapping (``[[gaitlab.channels]]``, :class:`mpipjax.config.ImportChannel`): which
trial signals become which observed, latent and control channels, in which units.

``channel = scale * factor(source_unit -> unit) * signal``; every value must be finite (a
marker gap or an empty cell is an error naming the channel, the signal and the first bad
sample's time: nothing is dropped or filled silently).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mpipjax.config import ImportChannel
from mpipjax.data import Channel, Schema
from mpipjax.gaitlab import units
from mpipjax.gaitlab.trial import Trial

__all__ = ["schema", "channel_values", "channel_matrix"]


def schema(channels: Sequence[ImportChannel]) -> Schema:
  """The demonstrations' schema of the mapping (``ValueError`` if it has no channel)."""
  if not channels:
    raise ValueError(
      "gaitlab.channels: no channel mapping; add [[gaitlab.channels]] tables (name, group, "
      "source, unit) to the config, one per demonstrations channel"
    )
  return Schema(tuple(Channel(c.name, c.group, c.unit) for c in channels))


def channel_values(trial: Trial, ch: ImportChannel, index: int) -> np.ndarray:
  """Channel `ch` (the mapping's `index`-th) of `trial`: ``(T,)`` float64."""
  what = f"gaitlab.channels[{index}] ({ch.name!r})"
  x = trial.signal(ch.source, f"{what}.source")
  source_unit = ch.source_unit or trial.unit(ch.source)
  f = units.factor(source_unit, ch.unit, f"{what}.unit (signal {ch.source!r} of {trial.source})")
  v = ch.scale * f * x
  bad = ~np.isfinite(v)
  if bad.any():
    i = int(np.argmax(bad))
    raise ValueError(
      f"{what}: signal {ch.source!r} of {trial.source} has {int(bad.sum())} NaN/inf "
      f"sample(s), first at {i / trial.rate:.3f} s (sample {i}); fill the gaps (or trim the "
      "trial) before import"
    )
  return v


def channel_matrix(trial: Trial, channels: Sequence[ImportChannel]) -> np.ndarray:
  """``(T, D)`` float64: every channel of the mapping, in order."""
  return np.stack([channel_values(trial, c, i) for i, c in enumerate(channels)], axis=1)
