"""Gait events (heel strike, toe off) from foot forces, with hysteresis and minimum durations.

A foot is in **contact** once its total force (heel + toe) rises above ``on_threshold`` and until
it falls below ``off_threshold`` (``off <= on``: hysteresis, so noise near one threshold does not
chatter). Contact runs shorter than ``min_stance`` samples are dropped (set to swing), then swing
gaps shorter than ``min_swing`` samples are filled (set to contact). **Heel strike** is the first
sample of a contact run, **toe off** the first sample after it.

Everything is vectorised over time (cumulative maxima and run-length sums, no Python loop over
samples) and works on NumPy arrays (NumPy out) and on JAX arrays (JAX out, jittable with the
settings static, vmappable over signals).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["GaitEvents", "contact_state", "detect", "gait_events", "event_indices"]


class GaitEvents(NamedTuple):
  """Boolean masks over time, all of the input's length ``T``.

  Attributes:
    contact: the foot is in contact.
    heel_strike: a contact run starts at this sample.
    toe_off: a swing run starts at this sample (the first sample after contact).
  """

  contact: object
  heel_strike: object
  toe_off: object


def _xp(x):
  return jnp if isinstance(x, jax.Array) else np


def _cummax(xp, a):
  return jax.lax.cummax(a, axis=0) if xp is jnp else np.maximum.accumulate(a)


def _run_lengths(xp, mask):
  """Length of the run (of equal values) each sample belongs to."""
  T = mask.shape[0]
  change = xp.concatenate([xp.ones((1,), bool), mask[1:] != mask[:-1]])
  run_id = xp.cumsum(change.astype(xp.int32)) - 1
  ones = xp.ones((T,), xp.int32)
  if xp is jnp:
    counts = jax.ops.segment_sum(ones, run_id, num_segments=T)
  else:
    counts = np.bincount(run_id, minlength=T)
  first = run_id == 0
  last = run_id == run_id[-1]
  return counts[run_id], first, last


def _drop_short(xp, mask, value, min_len):
  """Set runs equal to ``value`` shorter than ``min_len`` to ``not value``; runs touching the
  ends of the record are kept (their true length is unknown)."""
  if min_len <= 1:
    return mask
  length, first, last = _run_lengths(xp, mask)
  short = (mask == value) & (length < min_len) & ~first & ~last
  return xp.where(short, not value, mask)


def contact_state(
  force, on_threshold: float, off_threshold: float, min_stance: int = 1, min_swing: int = 1
):
  """Boolean contact state of one foot from its total force (see the module docstring).

  Args:
    force: ``(T,)`` total foot force (N).
    on_threshold: force (N) above which contact starts.
    off_threshold: force (N) below which contact ends; ``0 <= off_threshold <= on_threshold``.
    min_stance: minimum contact duration (samples).
    min_swing: minimum swing duration (samples).

  Returns:
    ``(T,)`` bool.

  Raises:
    ValueError: on bad thresholds or durations or a non-1-D force.
  """
  _check(force, on_threshold, off_threshold, min_stance, min_swing)
  xp = _xp(force)
  f = xp.asarray(force)
  T = f.shape[0]
  t = xp.arange(T)
  last_on = _cummax(xp, xp.where(f > on_threshold, t, -1))
  last_off = _cummax(xp, xp.where(f < off_threshold, t, -1))
  # Before any crossing, the state is what the first sample says (above / below the midpoint).
  initial = f[0] >= 0.5 * (on_threshold + off_threshold)
  contact = xp.where((last_on < 0) & (last_off < 0), initial, last_on > last_off)
  contact = _drop_short(xp, contact, True, int(min_stance))
  contact = _drop_short(xp, contact, False, int(min_swing))
  return contact


def _check(force, on_threshold, off_threshold, min_stance, min_swing):
  if np.ndim(force) != 1 or np.shape(force)[0] < 2:
    raise ValueError(f"force: expected a 1-D array of >= 2 samples, got shape {np.shape(force)}")
  if not (
    np.isfinite(on_threshold)
    and np.isfinite(off_threshold)
    and 0.0 <= off_threshold <= on_threshold
  ):
    raise ValueError(
      f"on_threshold, off_threshold: need 0 <= off_threshold <= on_threshold (finite), got "
      f"{on_threshold!r}, {off_threshold!r}"
    )
  for name, v in (("min_stance", min_stance), ("min_swing", min_swing)):
    if not (isinstance(v, (int, np.integer)) and v >= 1):
      raise ValueError(f"{name}: expected an int >= 1 (samples), got {v!r}")


def detect(
  force,
  on_threshold: float = 10.0,
  off_threshold: float = 5.0,
  min_stance: int = 5,
  min_swing: int = 5,
) -> GaitEvents:
  """Contact state, heel strikes and toe offs of one foot (masks, see :class:`GaitEvents`).

  Args: as :func:`contact_state`. Defaults: 10 N on, 5 N off, 5 samples minimum (50 ms at the
  rollouts' 100 Hz recording rate). With these, on the tracked marching motion of
  ``sim.tracked_motion.tracked_motion_mujoco`` the detected events equal the simulator's contact
  transitions at 100 Hz and lie within 1 sample at 500 Hz; 20 N thresholds lagged gentle
  touch-downs by up to 4 samples.
  """
  c = contact_state(force, on_threshold, off_threshold, min_stance, min_swing)
  xp = _xp(c)
  prev = xp.concatenate([c[:1], c[:-1]])
  return GaitEvents(contact=c, heel_strike=c & ~prev, toe_off=~c & prev)


def gait_events(heel_r, toe_r, heel_l, toe_l, **kw) -> dict[str, GaitEvents]:
  """Events of both feet from the four pressure channels (heel and toe normal forces, N).

  Returns:
    ``{"r": GaitEvents, "l": GaitEvents}``; keyword arguments go to :func:`detect`.
  """
  return {"r": detect(heel_r + toe_r, **kw), "l": detect(heel_l + toe_l, **kw)}


def event_indices(mask) -> np.ndarray:
  """Sample indices where a boolean event mask is True (NumPy; not jittable)."""
  return np.flatnonzero(np.asarray(mask))
