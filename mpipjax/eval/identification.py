"""Does the IP identify the control? Its predicted gains against causal gains measured in
closed loop, along directions of the control weights.

For a direction ``d`` of the control channel's basis weights (a principal direction of their
demonstrated covariance, or the direction of the best fixed curve from the quasi-passive one),
scaled so that its offset curve ``Phi(phi)^T d`` has an RMS of 1 rad over the stride:

* predicted gain on a latent channel ``l`` (what the MPC acts on): the change of the per-stride
  impulse that the IP's conditional mean predicts per rad along ``d``,

      g_pred = T  ∫_0^1 Phi_l(phi)^T  Sigma_lu Sigma_uu^+ d  dphi      (N·s per rad),

  with ``T`` the mean stride time (the impulse of a stride is ``T ∫ f dphi``) and ``Sigma`` the
  IP's prior covariance of the weights (``Sigma_uu`` ridge-regularised);
* measured (causal) gain: the training walkers walk the base curve (quasi-passive) plus and
  minus ``step`` rad (RMS) along ``d`` as fixed curves (paired walkers, common starts); per
  walker ``(J(+) - J(-)) / (2 step)`` of its mean per-stride impulse, then a t interval over
  walkers. Walkers that fell under either curve are left out (their count is reported).

Where the two disagree the MPC is steering by a model the data did not identify; the demonstrated
sd along each direction says how much the training prosthesis excited it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from mpipjax.biomech import stats
from mpipjax.primitives import IPModel

# IP channel -> the walker measure (``best_curve.walker_measures``) of the same load.
MEASURES = {
  "knee_contact_vertical_r": "knee",
  "knee_contact_vertical_l": "intact_knee",
  "muscle_groups_r": "muscle",
}
CURVE_POINTS = 101
_QUAD = 2001  # phase points of the predicted gain's integral (trapezoid)


class Direction(NamedTuple):
  """A direction of the control weights: its name, weights ``(B,)`` (offset curve RMS 1 rad),
  the offset curve per rad ``(CURVE_POINTS,)``, the demonstrated sd along it (rad RMS) and,
  for a principal direction, its fraction of the control weights' variance (else NaN)."""

  name: str
  weights: np.ndarray
  curve: np.ndarray
  demonstrated_sd: float
  variance_fraction: float


def _control(model: IPModel, control: str):
  iu = model.layout.weight_indices([model.layout.index(control)])
  cov = np.asarray(model.weight_cov, np.float64)
  return np.asarray(iu), cov


def _phi_matrix(model: IPModel, points: int) -> np.ndarray:
  return np.asarray(model.basis(np.linspace(0.0, 1.0, points)), np.float64)  # (P, B)


def _direction(model, name, w, cov_uu, fraction) -> Direction:
  phi = _phi_matrix(model, CURVE_POINTS)
  rms = float(np.sqrt(np.mean((phi @ w) ** 2)))
  if not rms > 0:
    raise ValueError(f"direction {name!r}: its offset curve is zero")
  w = w / rms
  return Direction(name, w, phi @ w, float(np.sqrt(max(w @ cov_uu @ w, 0.0))), float(fraction))


def control_directions(model: IPModel, k: int = 3, control: str = "prosthesis_offset"):
  """The top ``k`` principal directions of the control weights' demonstrated covariance, and
  every eigenvalue's fraction of the total variance ``(B,)`` (descending)."""
  iu, cov = _control(model, control)
  cuu = cov[np.ix_(iu, iu)]
  vals, vecs = np.linalg.eigh(0.5 * (cuu + cuu.T))
  vals, vecs = vals[::-1], vecs[:, ::-1]
  frac = np.maximum(vals, 0.0) / max(float(np.maximum(vals, 0.0).sum()), 1e-300)
  if not (isinstance(k, (int, np.integer)) and 1 <= k <= len(vals)):
    raise ValueError(f"k: expected 1..{len(vals)} directions, got {k!r}")
  out = [_direction(model, f"pc{i + 1}", vecs[:, i], cuu, frac[i]) for i in range(k)]
  return out, frac


def curve_direction(model: IPModel, delta, name: str, control: str = "prosthesis_offset"):
  """The direction of the offset change ``delta`` ``(G,)`` over ``linspace(0, 1, G)`` (e.g. the
  best fixed curve minus the quasi-passive one): its least-squares basis weights."""
  delta = np.asarray(delta, np.float64)
  if delta.ndim != 1 or len(delta) < 2 or not np.isfinite(delta).all():
    raise ValueError(f"delta: expected a finite 1-D curve, got shape {delta.shape}")
  iu, cov = _control(model, control)
  phi = _phi_matrix(model, len(delta))
  w = np.linalg.lstsq(phi, delta, rcond=None)[0]
  return _direction(model, name, w, cov[np.ix_(iu, iu)], math.nan)


def predicted_gains(
  model: IPModel,
  direction: Direction,
  channels: Sequence[str],
  stride_time: float,
  control: str = "prosthesis_offset",
  ridge: float = 1e-9,
) -> dict[str, float]:
  """The IP's predicted per-stride impulse gain (channel units x s per rad) along
  ``direction`` for each of ``channels`` (see the module docstring)."""
  if not (np.isfinite(stride_time) and stride_time > 0):
    raise ValueError(f"stride_time: expected a positive time (s), got {stride_time!r}")
  iu, cov = _control(model, control)
  cuu = cov[np.ix_(iu, iu)]
  cuu = cuu + ridge * max(float(np.trace(cuu)) / len(iu), 1e-300) * np.eye(len(iu))
  solved = np.linalg.solve(cuu, direction.weights)
  phi = _phi_matrix(model, _QUAD)
  out = {}
  for ch in channels:
    il = np.asarray(model.layout.weight_indices([model.layout.index(ch)]))
    dw = cov[np.ix_(il, iu)] @ solved
    out[ch] = float(stride_time * np.trapezoid(phi @ dw, dx=1.0 / (_QUAD - 1)))
  return out


class Gain(NamedTuple):
  """A measured gain: mean over walkers with its t interval, and how many walkers it uses
  (``dropped``: walkers that fell or had no counted stride under either curve)."""

  mean: float
  ci_low: float
  ci_high: float
  walkers: int
  dropped: int


def measured_gains(
  measure: Callable[[np.ndarray], dict],
  base: np.ndarray,
  directions: Sequence[Direction],
  step: float,
  costs: Sequence[str],
  bounds: tuple[float, float] = (-np.inf, np.inf),
  level: float = 0.95,
) -> dict[str, dict[str, Gain]]:
  """Causal gains per rad along each direction, measured by ``measure``.

  Args:
    measure: ``curves (P, G) -> {cost: {"stride": (P, n)}, "fell": (P, n), "strides": (P, n)}``
      (``best_curve.TrainingWalkers.measure``: every curve on the same walkers).
    base: the base curve ``(G,)``.
    directions: each walked at ``base +- step * direction.curve`` (clipped to ``bounds``).
    step: the step (rad RMS).
    costs: the measures to report (keys of ``measure``'s result).
  """
  if not (np.isfinite(step) and step > 0):
    raise ValueError(f"step: expected a positive step (rad), got {step!r}")
  base = np.asarray(base, np.float64)
  curves = []
  for d in directions:
    if d.curve.shape != base.shape:
      raise ValueError(
        f"directions: {d.name!r} has a curve of shape {d.curve.shape}, the base {base.shape}"
      )
    curves += [np.clip(base + step * d.curve, *bounds), np.clip(base - step * d.curve, *bounds)]
  m = measure(np.stack(curves))
  out: dict[str, dict[str, Gain]] = {}
  for i, d in enumerate(directions):
    plus, minus = 2 * i, 2 * i + 1
    ok = ~m["fell"][plus] & ~m["fell"][minus] & (m["strides"][plus] > 0) & (m["strides"][minus] > 0)
    out[d.name] = {}
    for c in costs:
      g = (m[c]["stride"][plus] - m[c]["stride"][minus])[ok] / (2 * step)
      ci = stats.mean_ci(g, level) if len(g) else None
      out[d.name][c] = Gain(
        ci.mean if ci else math.nan,
        ci.ci_low if ci else math.nan,
        ci.ci_high if ci else math.nan,
        int(ok.sum()),
        int((~ok).sum()),
      )
  return out


def table(model, directions, fractions, predicted, measured, stride_time, step) -> dict:
  """The identification table as a JSON-able dict."""
  rows = []
  for d in directions:
    row = dict(
      direction=d.name,
      variance_fraction=d.variance_fraction,
      demonstrated_sd=d.demonstrated_sd,
      channels={},
    )
    for ch, cost in MEASURES.items():
      if ch not in predicted[d.name]:
        continue
      g = measured[d.name][cost]
      row["channels"][ch] = dict(predicted=predicted[d.name][ch], measured=g._asdict())
    rows.append(row)
  return dict(
    rows=rows,
    variance_fractions=[float(f) for f in fractions],
    stride_time=stride_time,
    step=step,
    note="gains: change of the per-stride impulse (N·s) per rad RMS of the offset curve along "
    "the direction; predicted by the IP's conditional mean, measured in closed loop on the "
    "training walkers (paired, +- step)",
  )


def markdown(result: dict) -> str:
  """The identification table as Markdown."""
  chans = [c for c in MEASURES if any(c in r["channels"] for r in result["rows"])]
  fr = ", ".join(f"{100 * f:.1f}" for f in result["variance_fractions"])
  md = [
    "# Identification: the IP's predicted gains against causal gains in closed loop",
    "",
    f"Per-stride impulse change (N·s) per rad RMS of the offset curve along each direction; "
    f"measured on the training walkers at ±{result['step']:g} rad (paired walkers, mean [95% "
    f"CI]). Mean stride {result['stride_time']:.3f} s. Control-weight variance by principal "
    f"direction (%): {fr}.",
    "",
    "| direction | variance % | demonstrated sd (rad) | "
    + " | ".join(f"{c}: predicted | measured" for c in chans)
    + " |",
    "|" + "---|" * (3 + 2 * len(chans)),
  ]
  for r in result["rows"]:
    cells = []
    for c in chans:
      e = r["channels"].get(c)
      if e is None:
        cells += ["", ""]
        continue
      g = e["measured"]
      cells += [
        f"{e['predicted']:.4g}",
        f"{g['mean']:.4g} [{g['ci_low']:.4g}, {g['ci_high']:.4g}] (n {g['walkers']})",
      ]
    vf = r["variance_fraction"]
    md.append(
      f"| {r['direction']} | {'' if not math.isfinite(vf) else f'{100 * vf:.1f}'} | "
      f"{r['demonstrated_sd']:.4f} | " + " | ".join(cells) + " |"
    )
  return "\n".join(md) + "\n"


def identify(
  model: IPModel,
  training,
  base: np.ndarray,
  stride_time: float,
  k: int = 3,
  step: float = 0.03,
  extra: Sequence[tuple[str, np.ndarray]] = (),
) -> dict:
  """The identification table of ``model``: its top ``k`` principal control directions and the
  ``extra`` (name, delta curve) directions, predicted against measured on ``training``
  (``best_curve.TrainingWalkers``) about the ``base`` curve."""
  dirs, fractions = control_directions(model, k)
  dirs += [curve_direction(model, delta, name) for name, delta in extra]
  # the walkers' "knee" measure is the config's knee channel (``training.knee``)
  measures = {c: m for c, m in MEASURES.items() if m != "knee" or c == training.knee}
  chans = [c for c in measures if c in model.layout.names]
  predicted = {d.name: predicted_gains(model, d, chans, stride_time) for d in dirs}
  measured = measured_gains(
    training.measure, base, dirs, step, [measures[c] for c in chans], training.bounds
  )
  return table(model, dirs, fractions, predicted, measured, stride_time, step)


def save(run_dir: str, result: dict) -> None:
  """``identification.json`` and ``identification.md`` under ``run_dir``."""
  os.makedirs(run_dir, exist_ok=True)
  with open(os.path.join(run_dir, "identification.json"), "w") as f:
    json.dump(result, f, indent=1, default=float)
  with open(os.path.join(run_dir, "identification.md"), "w") as f:
    f.write(markdown(result))


__all__ = [
  "Direction",
  "Gain",
  "control_directions",
  "curve_direction",
  "identify",
  "markdown",
  "measured_gains",
  "predicted_gains",
  "save",
  "table",
]
