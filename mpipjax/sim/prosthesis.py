"""The prosthesis' side of a rollout: what sets the ankle spring's offset at each control step.

An engine (:mod:`mpipjax.sim.engines`) takes as ``prosthesis``:

* ``None``: offset 0 (the passive prosthesis);
* an array ``(n,)``: a constant offset per walker;
* a :class:`StrideOffsetPolicy`: the paper's training prosthesis (a quasi-passive curve over the
  gait cycle plus a random offset per stride, or with ``excitation = "shape"`` a random shape of
  that curve per stride), for demonstrations and the walker's tuning;
* a :class:`ControlledProsthesis`: a JAX controller of the observed sensor channels (the
  evaluation's MPIP, impedance or passive controllers), vmapped over walkers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax.config import EXCITATIONS, ShapeExcitation

__all__ = [
  "ControlledProsthesis",
  "StrideOffsetPolicy",
  "shape_curve",
  "shape_mean_curve",
  "shape_params",
  "shape_values",
  "stride_offset_curve",
]

# The quasi-passive curve's push-off bump: centre and width in gait phase.
BUMP_CENTRE, BUMP_WIDTH = 0.5, 0.07
# A stride whose duration lies outside this range (s) keeps the previous period estimate.
PERIOD_RANGE = (0.6, 2.0)


def stride_offset_curve(phi, xp=np):
  """The quasi-passive shape ``c(phi) = -exp(-((phi - 0.5) / 0.07)^2)`` over the gait phase."""
  return -xp.exp(-(((phi - BUMP_CENTRE) / BUMP_WIDTH) ** 2))


# ---- the "shape" excitation: one random curve per stride (config.ShapeExcitation) -----------
# Columns of a stride's curve parameters: bump amplitude, centre, width, stance and swing level,
# then the within-stride noise's K + 1 knots (K = shape.knots; none when K = 0).
AMPLITUDE, CENTRE, WIDTH, STANCE, SWING, KNOT0 = range(6)


def shape_values(quasi_passive: float, shape: ShapeExcitation) -> np.ndarray:
  """The shape excitation's numbers as one float64 vector (what :func:`shape_params` and
  :func:`shape_curve` read; the in-program policy carries it as a traced array):
  ``[A_qp, amplitude, timing, log_width, stance, swing, knot_amplitude, toe_off, transition]``."""
  return np.array(
    [
      quasi_passive,
      shape.amplitude,
      shape.timing,
      shape.log_width,
      shape.stance,
      shape.swing,
      shape.knot_amplitude,
      shape.toe_off,
      shape.transition,
    ],
    np.float64,
  )


def n_shape_params(knots: int) -> int:
  """Parameters of one stride's curve: 5, plus ``knots + 1`` noise knots when ``knots`` >= 1."""
  return KNOT0 + (knots + 1 if knots else 0)


def shape_params(u, values, xp=np):
  """One stride's curve parameters ``(..., P)`` from uniform draws ``u`` ``(..., P)`` in [-1, 1]:
  amplitude ``A_qp + a u``, centre ``0.5 + dc u``, width ``0.07 exp(lw u)``, levels ``s u``,
  knots ``knot_amplitude u`` (``values``: :func:`shape_values`)."""
  v = values
  cols = [
    v[0] + v[1] * u[..., AMPLITUDE],
    BUMP_CENTRE + v[2] * u[..., CENTRE],
    BUMP_WIDTH * xp.exp(v[3] * u[..., WIDTH]),
    v[4] * u[..., STANCE],
    v[5] * u[..., SWING],
  ]
  return xp.concatenate([xp.stack(cols, -1), v[6] * u[..., KNOT0:]], -1)


def shape_curve(phi, p, values, xp=np):
  """The shape excitation's offset before the bounds: phase ``phi`` ``(n,)``, curve parameters
  ``p`` ``(n, P)`` (:func:`shape_params`) -> ``(n,)``.

      A b(phi; m, w) + (1 - ramp(phi)) s_st + ramp(phi) s_sw + noise(phi),

  ``b(phi; m, w) = -exp(-((phi - m) / w)^2)``, ``ramp`` the raised cosine
  ``(1 - cos(pi x)) / 2``, ``x = clip((phi - toe_off) / transition + 1 / 2, 0, 1)``, and the
  noise piecewise linear through the knots at phases ``0, 1/K, ..., 1``.
  """
  bump = -p[:, AMPLITUDE] * xp.exp(-(((phi - p[:, CENTRE]) / p[:, WIDTH]) ** 2))
  x = xp.clip((phi - values[7]) / values[8] + 0.5, 0.0, 1.0)
  ramp = 0.5 - 0.5 * xp.cos(np.pi * x)
  out = bump + (1.0 - ramp) * p[:, STANCE] + ramp * p[:, SWING]
  knots = p.shape[-1] - KNOT0 - 1
  if knots > 0:
    k = p[:, KNOT0:]
    y = phi * knots
    i = xp.minimum(xp.floor(y).astype(np.int32), knots - 1)
    f = y - i
    at = lambda j: xp.take_along_axis(k, j[:, None], axis=1)[:, 0]
    out = out + (1 - f) * at(i) + f * at(i + 1)
  return out


def shape_mean_curve(phi, quasi_passive: float, shape: ShapeExcitation, order: int = 24):
  """The mean over draws of the shape excitation's curve before the bounds, at phases ``phi``.

  The amplitude is independent of the timing and width, the levels and knots are zero-mean, so
  the mean is ``A_qp E[b(phi; 0.5 + dc u1, 0.07 exp(lw u2))]`` (``u1, u2 ~ U(-1, 1)``): the
  quasi-passive ``A_qp c(phi)`` exactly when ``timing = log_width = 0``, else that bump smoothed
  by the jitter (Gauss–Legendre quadrature of ``order`` points per axis). Where the bounds clip
  a draw the commanded mean differs from this.
  """
  x, wq = np.polynomial.legendre.leggauss(order)
  phi = np.asarray(phi, np.float64)[..., None, None]
  m = BUMP_CENTRE + shape.timing * x[:, None]
  w = BUMP_WIDTH * np.exp(shape.log_width * x[None, :])
  b = -np.exp(-(((phi - m) / w) ** 2))
  return quasi_passive * np.einsum("...ij,i,j->...", b, wq, wq) / 4.0


def shape_reach(quasi_passive: float, shape: ShapeExcitation) -> tuple[float, float]:
  """``(min, max)`` bounds (conservative: each term at its extreme) of the shape excitation's
  curve over every draw and phase, before the offset bounds: inside the world's offset bounds,
  clipping never acts and the commanded mean is :func:`shape_mean_curve`."""
  level = max(shape.stance, shape.swing) + shape.knot_amplitude
  a_hi, a_lo = quasi_passive + shape.amplitude, quasi_passive - shape.amplitude
  return -max(a_hi, 0.0) - level, max(-a_lo, 0.0) + level


class ControlledProsthesis(NamedTuple):
  """A prosthesis controller of the observed channels, run by either engine.

  Attributes:
    init: the controllers' initial states, a pytree with a leading walker axis.
    step: ``(state, observed) -> (state, offset)`` for one walker: ``observed`` are the observed
      + control channels of :mod:`mpipjax.sim.sensors` (``sensors.OBSERVED`` order) of the state
      after the last control step; ``offset`` a scalar (rad; the spring actuator's ctrl range,
      the world's offset bounds, limits it).
    every: the controller ticks every ``every`` control steps; the last offset holds between.
    record: optional ``state -> (P,)`` for one walker, recorded at every control step
      (``RolloutResult.records``), e.g. what the controller forecasts.
  """

  init: Any
  step: Callable[[Any, Any], tuple[Any, Any]]
  every: int = 1
  record: Callable[[Any], Any] | None = None

  def check(self, n: int) -> None:
    """Raise ``ValueError`` unless ``init`` holds ``n`` walkers and ``every`` is an int >= 1."""
    if not (isinstance(self.every, (int, np.integer)) and self.every >= 1):
      raise ValueError(f"prosthesis.every: must be an int >= 1, got {self.every!r}")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree_util.tree_leaves(self.init)}
    if sizes != {n}:
      raise ValueError(
        f"prosthesis.init: every leaf needs a leading walker axis of {n}, got {sorted(map(str, sizes))}"
      )


class HostProsthesis(NamedTuple):
  """A prosthesis controller run on the host in NumPy, e.g. the exported device runtime
  (``mpipjax.export.runtime``), one call for every walker at its ticks. The MuJoCo engine
  runs it; the MJX engine (one jitted program) cannot.

  Attributes:
    step: ``observed (n, C) -> offsets (n,)``: ``observed`` are the observed + control channels
      of :mod:`mpipjax.sim.sensors` (``sensors.OBSERVED`` order, then ``prosthesis_offset``) of
      every walker after the last control step; fallen walkers' rows are included (their
      offsets are ignored).
    every: the controller ticks every ``every`` control steps; the last offsets hold between.
  """

  step: Callable[[np.ndarray], np.ndarray]
  every: int = 1

  def check(self) -> None:
    """Raise ``ValueError`` unless ``every`` is an int >= 1 and ``step`` is callable."""
    if not (isinstance(self.every, (int, np.integer)) and self.every >= 1):
      raise ValueError(f"prosthesis.every: must be an int >= 1, got {self.every!r}")
    if not callable(self.step):
      raise ValueError(f"prosthesis.step: expected a callable, got {type(self.step).__name__}")


class StrideOffsetPolicy:
  """The paper's training prosthesis: a quasi-passive offset curve over the gait cycle plus a
  low-frequency random offset resampled at every prosthetic heel strike, both bounded.

      theta_ref(t) = clip(A_qp c(phi) + r_k, lo, hi),   c(phi) = -exp(-((phi - 0.5) / 0.07)^2)

  phi is the fraction of the previous stride's duration elapsed since the last prosthetic heel
  strike (a push-off bump in late stance, intact-ankle-like); r_k ~ U(-A_r, A_r) per stride k.

  ``knots`` K >= 1 makes the random part vary within the stride as well: a continuous
  piecewise-linear offset through K + 1 knots at phases 0, 1/K, ..., 1, the first equal to the
  last knot of the previous stride and the others ~ U(-A_r, A_r) drawn at the heel strike. With
  K = 0 (default) it is the constant r_k, which excites only a uniform shift of the control: an
  IP fitted on such strides sees almost no variation of the offset's shape within a stride.

  ``excitation = "shape"`` varies the curve's shape instead (``random`` and ``knots`` unused):
  at every heel strike each walker draws the parameters of :func:`shape_curve` (the push-off
  bump's amplitude around A_qp, its timing and width, an early-stance and a swing level, and
  optionally slow noise within the stride; ranges ``shape``, a ``config.ShapeExcitation``), so
  that an IP fitted on the strides sees the push-off's shape vary, not only a uniform shift:

      theta_ref(t) = clip(shape_curve(phi, p_k), lo, hi),   p_k = shape_params(u_k), u_k ~ U(-1, 1)

  ``mask`` (n,) bool, if given, applies the policy to those walkers only; the others get offset
  0 (the passive prosthesis), e.g. to score one candidate with and without offsets.
  """

  def __init__(
    self,
    quasi_passive: float = 0.0,
    random: float = 0.0,
    bounds: tuple[float, float] = (-0.2, 0.2),
    control_dt: float = 0.01,
    seed: int = 0,
    first_stride: float = 1.1,
    mask=None,
    knots: int = 0,
    excitation: str = "offset",
    shape: ShapeExcitation = ShapeExcitation(),
  ):
    if excitation not in EXCITATIONS:
      raise ValueError(
        f"excitation: expected one of {', '.join(map(repr, EXCITATIONS))}, got {excitation!r}"
      )
    if not isinstance(shape, ShapeExcitation):
      raise ValueError(f"shape: expected a config.ShapeExcitation, got {type(shape).__name__}")
    if excitation == "shape" and knots:
      raise ValueError(
        f"knots: {knots!r} is for excitation 'offset'; the shape excitation's knots are shape.knots"
      )
    self.excitation, self.shape = excitation, shape
    if not (quasi_passive >= 0 and random >= 0):
      raise ValueError(
        f"quasi_passive, random: amplitudes must be >= 0, got {quasi_passive}, {random}"
      )
    if not (isinstance(knots, (int, np.integer)) and knots >= 0):
      raise ValueError(f"knots: must be an int >= 0, got {knots!r}")
    self.knots = int(knots)
    self.qp, self.amp, self.bounds, self.dt = quasi_passive, random, bounds, control_dt
    self.seed, self.first_stride = seed, first_stride
    self.mask = None if mask is None else np.asarray(mask, bool)

  def reset(self, n: int) -> None:
    if self.mask is not None and self.mask.shape != (n,):
      raise ValueError(f"mask: expected shape ({n},) for {n} walkers, got {self.mask.shape}")
    self.rng = np.random.default_rng(self.seed)
    self.n = n
    self.t_strike = np.zeros(n)
    self.period = np.full(n, self.first_stride)
    self.t = 0.0
    if self.excitation == "shape":
      self.values = shape_values(self.qp, self.shape)
      self.p = self._draw_shape(n)
      return
    self.r = self.rng.uniform(-self.amp, self.amp, n)
    if self.knots:
      self.k = self.rng.uniform(-self.amp, self.amp, (n, self.knots + 1))

  def _draw_shape(self, m: int) -> np.ndarray:
    """Curve parameters ``(m, P)`` of ``m`` new strides (shape excitation)."""
    u = self.rng.uniform(-1.0, 1.0, (m, n_shape_params(self.shape.knots)))
    return shape_params(u, self.values)

  def phase(self, t: float) -> np.ndarray:
    return np.clip((t - self.t_strike) / self.period, 0.0, 1.0)

  def __call__(self, t: float, strike: np.ndarray) -> np.ndarray:
    strike = np.asarray(strike, bool)
    if strike.any():
      dur = t - self.t_strike[strike]
      ok = (dur > PERIOD_RANGE[0]) & (dur < PERIOD_RANGE[1])
      self.period[strike] = np.where(ok, dur, self.period[strike])
      self.t_strike[strike] = t
    if self.excitation == "shape":
      return self._shape_call(t, strike)
    if strike.any():
      self.r[strike] = self.rng.uniform(-self.amp, self.amp, int(strike.sum()))
      if self.knots:
        new = self.rng.uniform(-self.amp, self.amp, (int(strike.sum()), self.knots + 1))
        new[:, 0] = self.k[strike, -1]  # continuous across the heel strike
        self.k[strike] = new
    phi = self.phase(t)
    curve = stride_offset_curve(phi)
    r = self.r
    if self.knots:
      x = phi * self.knots
      i = np.minimum(np.floor(x).astype(int), self.knots - 1)
      f = x - i
      rows = np.arange(self.n)
      r = (1 - f) * self.k[rows, i] + f * self.k[rows, i + 1]
    out = np.clip(self.qp * curve + r, *self.bounds)
    return out if self.mask is None else np.where(self.mask, out, 0.0)

  def _shape_call(self, t: float, strike: np.ndarray) -> np.ndarray:
    """:meth:`__call__` of the shape excitation, after the strikes' period bookkeeping."""
    if strike.any():
      new = self._draw_shape(int(strike.sum()))
      if self.shape.knots:
        new[:, KNOT0] = self.p[strike, -1]  # the noise is continuous across the heel strike
      self.p[strike] = new
    out = np.clip(shape_curve(self.phase(t), self.p, self.values), *self.bounds)
    return out if self.mask is None else np.where(self.mask, out, 0.0)

  def with_mask(self, mask) -> StrideOffsetPolicy:
    """The same policy applied to the walkers of ``mask`` only."""
    return StrideOffsetPolicy(
      quasi_passive=self.qp,
      random=self.amp,
      bounds=self.bounds,
      control_dt=self.dt,
      seed=self.seed,
      first_stride=self.first_stride,
      mask=mask,
      knots=self.knots,
      excitation=self.excitation,
      shape=self.shape,
    )

  def jax_start(self, n: int) -> dict:
    """The in-program policy's state for ``n`` walkers (random offsets from ``jax.random``).

    With the shape excitation the state also holds each walker's curve parameters ``p``
    ``(n, P)`` and the excitation's ``shape_values``; :meth:`jax_step` runs the shape excitation
    when the state has them (a static choice: the state's structure).
    """
    if self.knots:
      raise ValueError(
        f"prosthesis: the in-program policy (MJX) runs knots = 0 only, got knots = {self.knots}"
      )
    mask = np.ones(n, bool) if self.mask is None else self.mask
    if mask.shape != (n,):
      raise ValueError(f"prosthesis.mask: expected shape ({n},), got {mask.shape}")
    if self.excitation == "shape":
      values = shape_values(self.qp, self.shape)
      size = (n, n_shape_params(self.shape.knots))
      u0 = jax.random.uniform(jax.random.PRNGKey(self.seed + 1), size, jnp.float64, -1.0, 1.0)
      return dict(
        t_strike=jnp.zeros(n),
        period=jnp.full(n, float(self.first_stride)),
        count=jnp.zeros(n, jnp.int32),
        p=shape_params(u0, jnp.asarray(values), jnp),
        mask=jnp.asarray(mask),
        key=jax.random.PRNGKey(self.seed),
        values=jnp.asarray([self.qp, self.amp, self.bounds[0], self.bounds[1]], jnp.float64),
        shape_values=jnp.asarray(values),
      )
    r0 = jax.random.uniform(jax.random.PRNGKey(self.seed + 1), (n,), jnp.float64, -1.0, 1.0)
    return dict(
      t_strike=jnp.zeros(n),
      period=jnp.full(n, float(self.first_stride)),
      count=jnp.zeros(n, jnp.int32),
      r=r0 * self.amp,
      mask=jnp.asarray(mask),
      key=jax.random.PRNGKey(self.seed),
      values=jnp.asarray([self.qp, self.amp, self.bounds[0], self.bounds[1]], jnp.float64),
    )

  @staticmethod
  def jax_step(s: dict, t, strike):
    """:meth:`__call__` inside a jitted program, ``(state, t, strike (n,)) -> (offsets, state)``:
    the random offset (or, shape excitation, curve parameters) of walker ``i``'s ``c``-th stride
    is drawn from ``fold_in(fold_in(key, i), c)``, so the draws differ from the NumPy policy's
    but not in distribution."""
    if "p" in s:
      return StrideOffsetPolicy._jax_step_shape(s, t, strike)
    qp, amp, lo, hi = (s["values"][i] for i in range(4))
    dur = t - s["t_strike"]
    ok = strike & (dur > PERIOD_RANGE[0]) & (dur < PERIOD_RANGE[1])
    period = jnp.where(ok, dur, s["period"])
    t_strike = jnp.where(strike, t, s["t_strike"])
    count = s["count"] + strike
    n = strike.shape[0]
    keys = jax.vmap(lambda i, c: jax.random.fold_in(jax.random.fold_in(s["key"], i), c))(
      jnp.arange(n), count
    )
    draw = jax.vmap(lambda k: jax.random.uniform(k, (), jnp.float64, -1.0, 1.0))(keys) * amp
    r = jnp.where(strike, draw, s["r"])
    phi = jnp.clip((t - t_strike) / period, 0.0, 1.0)
    out = jnp.clip(qp * stride_offset_curve(phi, jnp) + r, lo, hi)
    s = dict(s, t_strike=t_strike, period=period, count=count, r=r)
    return jnp.where(s["mask"], out, 0.0), s

  @staticmethod
  def _jax_step_shape(s: dict, t, strike):
    """:meth:`jax_step` of the shape excitation (:meth:`_shape_call` in the program)."""
    lo, hi = s["values"][2], s["values"][3]
    dur = t - s["t_strike"]
    ok = strike & (dur > PERIOD_RANGE[0]) & (dur < PERIOD_RANGE[1])
    period = jnp.where(ok, dur, s["period"])
    t_strike = jnp.where(strike, t, s["t_strike"])
    count = s["count"] + strike
    n, size = s["p"].shape
    keys = jax.vmap(lambda i, c: jax.random.fold_in(jax.random.fold_in(s["key"], i), c))(
      jnp.arange(n), count
    )
    u = jax.vmap(lambda k: jax.random.uniform(k, (size,), jnp.float64, -1.0, 1.0))(keys)
    new = shape_params(u, s["shape_values"], jnp)
    if size > KNOT0:  # the noise is continuous across the heel strike
      new = new.at[:, KNOT0].set(s["p"][:, -1])
    p = jnp.where(strike[:, None], new, s["p"])
    phi = jnp.clip((t - t_strike) / period, 0.0, 1.0)
    out = jnp.clip(shape_curve(phi, p, s["shape_values"], jnp), lo, hi)
    s = dict(s, t_strike=t_strike, period=period, count=count, p=p)
    return jnp.where(s["mask"], out, 0.0), s
