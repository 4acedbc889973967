"""The walker tuner's rollout cost: named terms of a rollout summary times weights.

Each term is a function of a ``RolloutSummary`` (what `mpipjax.tune.evaluate` measures of a
batch of rollouts) and the cost's targets (``TuneCostConfig``), one value per rollout; the cost
is the weighted sum over the terms in ``TERM_NAMES`` order,

    J = sum_l w_l T_l,

with the weights ``TuneCostConfig.weights`` (``TuneCostWeights``, by term name). With the
default weights this is the tuner's cost

    J = 100 (1 - t_alive / T) + 20 (1 - clip(x / (v_lo T), 0, 1)) + 10 ((|v - v_c| - w)_+ / 0.2)^2
        + 10 effort + 5 (strides/s - 1.05)_+
        + w_k sum_legs (q(L) - L_t)_+ + w_g sum_legs (q(G) - G_t)_+ + w_a (|A| - A_t)_+
        + w_s sum_legs (S - S_t)_+

(v_c -+ w the band [v_lo, v_hi]; w_k, w_g, w_a, w_s 0 by default), term by term:

* ``alive``:      ``1 - t_alive / T``,
* ``distance``:   ``1 - clip(x / (v_lo T), 0, 1)``,
* ``speed_band``: ``((|v - v_c| - w)_+ / speed_scale)^2``,
* ``effort``:     the mean squared excitation,
* ``cadence``:    ``(strides/s - cadence_max)_+``,
* ``knee_load``:  ``sum_legs (q(L) - knee_target)_+``, L the knee-crossing muscle load (BW),
* ``grf``:        ``sum_legs (q(G) - grf_target)_+``, G the foot load (BW),
* ``asymmetry``:  ``(|A| - asym_target)_+``, A the step-length asymmetry,
* ``stride_sd``:  ``sum_legs (S - stride_sd_target)_+``, S the stride-time sd (s).

The sum runs left to right over the terms, so the default weights give the same floats as the
formula above evaluated in its written order.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from mpipjax.tune.config import TuneCostConfig, TuneCostWeights


class RolloutSummary(NamedTuple):
  """What the cost sees of ``n`` rollouts (arrays of shape (n,), or (n, 2) per leg r, l).

  Attributes:
    duration: the rollouts' duration T (s).
    time_alive: time before a fall, T for a walker that did not fall (s).
    distance: pelvis distance walked x (m).
    speed: v (m/s): the second half's mean for a walker alive at T, else the mean before the
      fall.
    effort: mean squared muscle excitation.
    strides_per_s: heel strikes (prosthesis side, or right) per second alive.
    knee_load: (n, 2) percentile q(L) of each leg's knee-crossing muscle load (BW).
    grf: (n, 2) percentile q(G) of each foot's load (BW).
    asymmetry: step-length asymmetry A = 2 (s_r - s_l) / (s_r + s_l).
    stride_sd: (n, 2) sd S of each leg's stride times (s).
  """

  duration: float
  time_alive: np.ndarray
  distance: np.ndarray
  speed: np.ndarray
  effort: np.ndarray
  strides_per_s: np.ndarray
  knee_load: np.ndarray
  grf: np.ndarray
  asymmetry: np.ndarray
  stride_sd: np.ndarray


Term = Callable[[RolloutSummary, TuneCostConfig], np.ndarray]


def alive(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """The fraction of the rollout lost to a fall, ``1 - t_alive / T``."""
  return 1 - s.time_alive / s.duration


def distance(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """The distance short of ``v_lo T``, as a fraction of it."""
  return 1 - np.clip(s.distance / (c.v_lo * s.duration), 0, 1)


def speed_band(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """The squared speed outside ``[v_lo, v_hi]``, in units of ``speed_scale``."""
  vc, w = 0.5 * (c.v_lo + c.v_hi), 0.5 * (c.v_hi - c.v_lo)
  return (np.maximum(np.abs(s.speed - vc) - w, 0) / c.speed_scale) ** 2


def effort(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """The mean squared muscle excitation."""
  return s.effort


def cadence(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """Strides per second above ``cadence_max``."""
  return np.maximum(s.strides_per_s - c.cadence_max, 0)


def knee_load(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """Knee-crossing muscle load above ``knee_target`` (BW), summed over the legs."""
  return np.sum(np.maximum(s.knee_load - c.knee_target, 0), 1)


def grf(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """Foot load above ``grf_target`` (BW), summed over the legs."""
  return np.sum(np.maximum(s.grf - c.grf_target, 0), 1)


def asymmetry(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """Step-length asymmetry above ``asym_target`` (either sign)."""
  return np.maximum(np.abs(s.asymmetry) - c.asym_target, 0)


def stride_sd(s: RolloutSummary, c: TuneCostConfig) -> np.ndarray:
  """Stride-time sd above ``stride_sd_target`` (s), summed over the legs."""
  return np.sum(np.maximum(s.stride_sd - c.stride_sd_target, 0), 1)


# The terms in summation order; the names are those of ``TuneCostWeights``' fields.
TERMS: dict[str, Term] = {
  "alive": alive,
  "distance": distance,
  "speed_band": speed_band,
  "effort": effort,
  "cadence": cadence,
  "knee_load": knee_load,
  "grf": grf,
  "asymmetry": asymmetry,
  "stride_sd": stride_sd,
}
TERM_NAMES = tuple(TERMS)


def terms(summary: RolloutSummary, config: TuneCostConfig) -> dict[str, np.ndarray]:
  """Every term's (n,) values, by name (unweighted)."""
  return {name: fn(summary, config) for name, fn in TERMS.items()}


def total(values: dict[str, np.ndarray], weights: TuneCostWeights) -> np.ndarray:
  """``sum_l w_l T_l`` over ``values`` (from `terms`), in ``TERM_NAMES`` order.

  Raises:
    ValueError: ``values`` lacks a term or has one ``TuneCostWeights`` does not name.
  """
  if set(values) != set(TERM_NAMES):
    raise ValueError(f"values: expected the terms {list(TERM_NAMES)}, got {sorted(values)}")
  out: np.ndarray | None = None
  for name in TERM_NAMES:
    t = getattr(weights, name) * values[name]
    out = t if out is None else out + t
  assert out is not None  # TERM_NAMES is not empty
  return out


def rollout_cost(summary: RolloutSummary, config: TuneCostConfig) -> np.ndarray:
  """The (n,) cost of each rollout: `total` of `terms` with ``config.weights``."""
  return total(terms(summary, config), config.weights)


def passes(summary: RolloutSummary, config: TuneCostConfig) -> np.ndarray:
  """(n,) whether each rollout reaches a stage's bar: alive at T at a speed >= v_lo - 0.1."""
  return (summary.time_alive >= summary.duration - 1e-6) & (summary.speed >= config.v_lo - 0.1)
