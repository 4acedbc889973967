"""The prosthesis' side of a rollout: what sets the ankle spring's offset at each control step.

An engine (:mod:`mpipjax.sim.engines`) takes as ``prosthesis``:

* ``None``: offset 0 (the passive prosthesis);
* an array ``(n,)``: a constant offset per walker;
* a :class:`StrideOffsetPolicy`: the paper's training prosthesis (a quasi-passive curve over the
  gait cycle plus a random offset per stride), for demonstrations and the walker's tuning;
* a :class:`ControlledProsthesis`: a JAX controller of the observed sensor channels (the
  evaluation's MPIP, impedance or passive controllers), vmapped over walkers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ControlledProsthesis", "StrideOffsetPolicy", "stride_offset_curve"]

# The quasi-passive curve's push-off bump: centre and width in gait phase.
BUMP_CENTRE, BUMP_WIDTH = 0.5, 0.07
# A stride whose duration lies outside this range (s) keeps the previous period estimate.
PERIOD_RANGE = (0.6, 2.0)


def stride_offset_curve(phi, xp=np):
  """The quasi-passive shape ``c(phi) = -exp(-((phi - 0.5) / 0.07)^2)`` over the gait phase."""
  return -xp.exp(-(((phi - BUMP_CENTRE) / BUMP_WIDTH) ** 2))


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
  ):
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
    self.r = self.rng.uniform(-self.amp, self.amp, n)
    if self.knots:
      self.k = self.rng.uniform(-self.amp, self.amp, (n, self.knots + 1))
    self.t = 0.0

  def phase(self, t: float) -> np.ndarray:
    return np.clip((t - self.t_strike) / self.period, 0.0, 1.0)

  def __call__(self, t: float, strike: np.ndarray) -> np.ndarray:
    strike = np.asarray(strike, bool)
    if strike.any():
      dur = t - self.t_strike[strike]
      ok = (dur > PERIOD_RANGE[0]) & (dur < PERIOD_RANGE[1])
      self.period[strike] = np.where(ok, dur, self.period[strike])
      self.t_strike[strike] = t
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
    )

  def jax_start(self, n: int) -> dict:
    """The in-program policy's state for ``n`` walkers (random offsets from ``jax.random``)."""
    if self.knots:
      raise ValueError(
        f"prosthesis: the in-program policy (MJX) runs knots = 0 only, got knots = {self.knots}"
      )
    mask = np.ones(n, bool) if self.mask is None else self.mask
    if mask.shape != (n,):
      raise ValueError(f"prosthesis.mask: expected shape ({n},), got {mask.shape}")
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
    the random offset of walker ``i``'s ``c``-th stride is drawn from ``fold_in(fold_in(key, i),
    c)``, so the draws differ from the NumPy policy's but not in distribution."""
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
