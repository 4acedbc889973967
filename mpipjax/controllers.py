"""Prosthesis controllers behind one pure step signature.

Every controller is a pair of pure functions (the optax ``GradientTransformation`` pattern):

    state = controller.init(key)
    state, command, info = controller.step(state, obs, mask)

with `obs` a `(D,)` vector in the model's channel order (NaN where a channel is unavailable),
`mask` a `(D,)` bool (True where observed; NaN also counts as unobserved), `command` the `(C,)`
spring offset(s) of the control channel(s) and `info` a ``StepInfo`` of the same structure for
every controller. The PRNG key lives in the state, shapes never change, and ``step`` runs inside
``jax.lax.scan`` and ``jax.vmap``. One step is one control tick; the filter advances
`dt_steps = sample_rate / control_rate` demonstration samples per tick.

Controllers:

* ``passive``: a constant offset (a passive prosthesis).
* ``reactive_ip``: the filter's mean control at the current phase (the paper's IP baseline):
  `u = mean_j Phi(phi_j)^T w_{u, j}` (``enkf.forecast`` at zero look-ahead).
* ``mpip``: filter step, then an MPC solve (``mpc.solve``); `u = Phi_u(phi)^T v*`.
* ``quasi_passive``: the training prosthesis without its random offsets (the paper's "passive
  prosthesis", the controller the IP clones): a push-off curve over the stride,
  `u = -A exp(-((phi - 0.5) / 0.07)^2)`, with `phi` the time since the last prosthetic heel
  strike over the previous stride's duration (heel strikes from the foot-load channels).
* ``fixed_curve``: any fixed offset curve over the stride phase (tabulated, interpolated) on
  the quasi-passive controller's heel-strike clock: the best-fixed-curve yardstick.
* ``impedance``: the Open Source Leg ankle's four-state impedance FSM (early stance, late stance,
  swing flexion, swing extension). Our prosthesis is a fixed spring with an adjustable offset,
  so each state only sets the spring's equilibrium angle (the offset); transitions fire on foot
  load and ankle angle / velocity (an extra baseline the paper lacks).

All commands are clipped to the offset bounds: ``ControllerConfig.command_lo/hi`` or, by default,
the trained range of the control channel (min / max over the demonstrations' fitted
trajectories, ``command_bounds``). ``StepInfo.clipped`` says when clipping changed a command.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import enkf
from mpipjax import mpc as mpc_lib
from mpipjax.primitives import ChannelLayout, IPModel


class StepInfo(NamedTuple):
  """Per-tick diagnostics (the same structure for every controller).

  Attributes:
    phase: `()` the controller's phase estimate (filter's circular mean; the FSM reports
      `state / 4`; the passive controller 0).
    raw_command: `(C,)` the command before clipping to the offset bounds.
    clipped: `()` bool, clipping changed the command.
    cost: `()` the MPC's optimal cost (0 for the other controllers).
    status: `()` int32: MPC solver status (``mpc.STATUS_*``); the FSM's state index; else 0.
  """

  phase: jax.Array
  raw_command: jax.Array
  clipped: jax.Array
  cost: jax.Array
  status: jax.Array


class Controller(NamedTuple):
  """A prosthesis controller: ``init(key) -> state``; ``step(state, obs, mask) -> (state,
  command, info)``. Both pure and jittable; `state` is a pytree holding the PRNG key."""

  init: Callable[[jax.Array], Any]
  step: Callable[[Any, jax.Array, jax.Array], tuple[Any, jax.Array, StepInfo]]


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
  """Static controller settings.

  Attributes:
    control: control channel name(s) the controller commands; `None` = every channel of the
      control group (MPIP: the MPC config's control channels).
    control_rate: control ticks per second; `None` = the demonstrations' sample rate (one
      sample per tick). The filter advances `sample_rate / control_rate` samples per tick.
    command_lo: per control channel lower offset bound (channel units); `None` = trained min.
    command_hi: upper bound; `None` = trained max.
    observe_command: feed the previous command into the filter as the control channel's
      observation (the device knows what it commanded). Off by default: the IP infers the
      control like any other channel.
  """

  control: tuple[str, ...] | None = None
  control_rate: float | None = None
  command_lo: tuple[float, ...] | None = None
  command_hi: tuple[float, ...] | None = None
  observe_command: bool = False

  def __post_init__(self):
    if isinstance(self.control, str):
      object.__setattr__(self, "control", (self.control,))
    if self.control is not None:
      object.__setattr__(self, "control", tuple(self.control))
      if not self.control:
        raise ValueError("control: expected at least one channel name or None")
    if self.control_rate is not None and not (
      np.isfinite(self.control_rate) and self.control_rate > 0
    ):
      raise ValueError(
        f"control_rate: expected a positive rate in Hz or None, got {self.control_rate!r}"
      )
    for name in ("command_lo", "command_hi"):
      v = getattr(self, name)
      if v is not None:
        v = tuple(float(x) for x in np.atleast_1d(v))
        if not all(np.isfinite(v)):
          raise ValueError(f"{name}: expected finite numbers, got {v!r}")
        object.__setattr__(self, name, v)

  def dt_steps(self, sample_rate: float) -> float:
    """Demonstration samples per control tick."""
    return 1.0 if self.control_rate is None else float(sample_rate) / self.control_rate


def _control_indices(layout: ChannelLayout, names: Sequence[str] | None) -> tuple[int, ...]:
  valid = [layout.names[i] for i in layout.channels("control")]
  if not valid:
    raise ValueError(
      f"model: this IP has no control channel (channels {list(layout.names)}); it predicts "
      "(enkf.filter, enkf.forecast) but no controller can command with it"
    )
  if names is None:
    return layout.channels("control")
  out = []
  for n in names:
    if n not in layout.names:
      raise ValueError(f"control: unknown channel {n!r}; control channels of this model: {valid}")
    i = layout.names.index(n)
    if layout.groups[i] != "control":
      raise ValueError(
        f"control: channel {n!r} is in group {layout.groups[i]!r}; control "
        f"channels of this model: {valid}"
      )
    out.append(i)
  return tuple(out)


def command_bounds(model: IPModel, control: Sequence[int], grid: int = 200):
  """Trained range of each control channel: min / max over demonstrations and a phase grid of
  the fitted trajectories `Phi(phi)^T w_{n, c}`. Returns `(lo (C,), hi (C,))`."""
  phi = jnp.linspace(0.0, 1.0, grid)
  traj = jnp.einsum(
    "gb,ncb->ngc", model.basis(phi), model.channel_weights(model.demo_weights)[:, list(control)]
  )
  return traj.min(axis=(0, 1)), traj.max(axis=(0, 1))


def _bounds(config: ControllerConfig, control: tuple[int, ...], model: IPModel | None, dtype):
  c = len(control)
  lo = hi = None
  if model is not None:
    lo, hi = command_bounds(model, control)
  for name, given in (("command_lo", config.command_lo), ("command_hi", config.command_hi)):
    if given is not None and len(given) != c:
      raise ValueError(f"{name}: expected {c} value(s) (one per control channel), got {len(given)}")
  if config.command_lo is not None:
    lo = jnp.asarray(config.command_lo, dtype)
  if config.command_hi is not None:
    hi = jnp.asarray(config.command_hi, dtype)
  if lo is None or hi is None:
    raise ValueError(
      "command_lo/command_hi: needed when there is no model to take the trained command range from"
    )
  lo, hi = jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)
  if np.any(np.asarray(lo) > np.asarray(hi)):
    raise ValueError(f"command_lo/command_hi: lo > hi ({np.asarray(lo)} > {np.asarray(hi)})")
  return lo, hi


def _bounds_or_unbounded(config, control, model, dtype):
  """Offset bounds from the config / model; unbounded when neither gives any."""
  if model is None and config.command_lo is None and config.command_hi is None:
    inf = jnp.full((len(control),), jnp.inf, dtype)
    return -inf, inf
  return _bounds(config, control, model, dtype)


def _clip(raw, lo, hi):
  cmd = jnp.clip(raw, lo, hi)
  mid = jnp.where(jnp.isfinite(lo + hi), 0.5 * (lo + hi), 0.0)
  cmd = jnp.where(jnp.isfinite(cmd), cmd, mid)  # never emit NaN
  return cmd, jnp.any(cmd != raw)


def _check_obs(layout: ChannelLayout, obs, mask):
  d = layout.n_channels
  if jnp.shape(obs) != (d,):
    raise ValueError(
      f"obs: expected shape ({d},) in channel order {list(layout.names)}, got {jnp.shape(obs)}"
    )
  if jnp.shape(mask) != (d,):
    raise ValueError(f"mask: expected shape ({d},), got {jnp.shape(mask)}")


# ---- passive ----------------------------------------------------------------------------


class PassiveState(NamedTuple):
  key: jax.Array


def passive(
  layout: ChannelLayout,
  offset,
  config: ControllerConfig = ControllerConfig(),
  model: IPModel | None = None,
) -> Controller:
  """A constant spring offset `(C,)` (a scalar broadcasts), clipped to the offset bounds
  (config bounds, else the model's trained range if `model` is given, else unbounded)."""
  control = _control_indices(layout, config.control)
  dtype = jnp.asarray(0.0).dtype if model is None else model.weight_mean.dtype
  offset = jnp.broadcast_to(jnp.asarray(offset, dtype), (len(control),))
  lo, hi = _bounds_or_unbounded(config, control, model, dtype)
  zero = jnp.zeros((), dtype)

  def init(key):
    return PassiveState(key)

  def step(state, obs, mask):
    _check_obs(layout, obs, mask)
    cmd, clipped = _clip(offset, lo, hi)
    return state, cmd, StepInfo(zero, offset, clipped, zero, jnp.zeros((), jnp.int32))

  return Controller(init, step)


# ---- quasi-passive (the training prosthesis) ----------------------------------------------


def _set_load_channels(config) -> None:
  """A frozen config's ``load_channels`` as a non-empty tuple of names (a string is one name)."""
  names = config.load_channels
  names = (names,) if isinstance(names, str) else tuple(names)
  if not names:
    raise ValueError("load_channels: expected at least one channel name")
  object.__setattr__(config, "load_channels", names)


@dataclasses.dataclass(frozen=True)
class QuasiPassiveConfig:
  """The quasi-passive curve and its heel-strike detection (``continuation.StrideOffsetPolicy``
  with no random offsets, made causal from the sensors).

  Attributes:
    amplitude: A (rad), the depth of the push-off bump (the demonstrations' ``quasi_passive``).
    center, width: the bump's centre and width in stride phase.
    load_channels: channels summed into the prosthetic foot load (N).
    contact_load: a heel strike is the load rising above this x body weight ...
    min_stride: ... at least this many seconds after the previous strike.
    stride_range: a stride duration outside (lo, hi) s keeps the previous period.
    first_stride: the period assumed before the first full stride (s).
  """

  amplitude: float = 0.1
  center: float = 0.5
  width: float = 0.07
  load_channels: tuple[str, ...] = ("heel_force_r", "toe_force_r")
  contact_load: float = 0.1
  min_stride: float = 0.3
  stride_range: tuple[float, float] = (0.6, 2.0)
  first_stride: float = 1.1

  def __post_init__(self):
    _set_load_channels(self)
    for name in ("amplitude", "center", "width", "contact_load", "min_stride", "first_stride"):
      v = getattr(self, name)
      if not np.isfinite(v) or v < 0 or (name in ("width", "first_stride") and v == 0):
        raise ValueError(
          f"{name}: expected a finite number >= 0 (> 0 for width, first_stride), got {v!r}"
        )
    lo, hi = self.stride_range
    if not (0 < lo < hi and np.isfinite(hi)):
      raise ValueError(f"stride_range: expected 0 < lo < hi (s), got {self.stride_range!r}")


class QuasiPassiveState(NamedTuple):
  """Seconds since the last heel strike, the stride period (s), foot loaded at the last tick,
  whether a heel strike has been seen, the key."""

  since_strike: jax.Array
  period: jax.Array
  loaded: jax.Array
  struck: jax.Array
  key: jax.Array


def _clock_setup(layout, q, body_weight, config, model):
  """What ``quasi_passive`` and ``fixed_curve`` need of their heel-strike clock, checked: the
  load channels' indices, the control indices, the dtype, the offset bounds, the tick period
  and the contact threshold (N).

  Raises:
    ValueError: on an unknown load channel or a non-positive body weight.
  """
  for n in q.load_channels:
    if n not in layout.names:
      raise ValueError(
        f"load_channels: unknown channel {n!r}; valid channels: {list(layout.names)}"
      )
  if not (np.isfinite(body_weight) and body_weight > 0):
    raise ValueError(f"body_weight: expected a positive weight in N, got {body_weight!r}")
  load_idx = np.asarray([layout.names.index(n) for n in q.load_channels])
  control = _control_indices(layout, config.control)
  dtype = jnp.asarray(0.0).dtype if model is None else model.weight_mean.dtype
  lo, hi = _bounds_or_unbounded(config, control, model, dtype)
  dt = 1.0 / (config.control_rate or layout.sample_rate)
  return load_idx, control, dtype, lo, hi, dt, q.contact_load * body_weight


def _stride_clock(q, threshold, load_idx, dt, dtype, state, obs, mask):
  """One tick of the heel-strike clock of ``quasi_passive`` and ``fixed_curve``: the next
  :class:`QuasiPassiveState` and the stride phase ``phi`` of this tick."""
  obs = jnp.asarray(obs, dtype)
  ok = jnp.asarray(mask, bool) & jnp.isfinite(obs)
  load_ok = jnp.all(ok[load_idx])
  load = jnp.sum(jnp.where(ok, obs, 0.0)[load_idx])
  loaded = jnp.where(load_ok, load > threshold, state.loaded)
  strike = load_ok & loaded & ~state.loaded & ((state.since_strike >= q.min_stride) | ~state.struck)
  in_range = (state.since_strike > q.stride_range[0]) & (state.since_strike < q.stride_range[1])
  period = jnp.where(strike & in_range, state.since_strike, state.period)
  since = jnp.where(strike, 0.0, state.since_strike)
  phi = jnp.clip(since / period, 0.0, 1.0)
  return QuasiPassiveState(since + dt, period, loaded, state.struck | strike, state.key), phi


def quasi_passive(
  layout: ChannelLayout,
  qp_config: QuasiPassiveConfig = QuasiPassiveConfig(),
  body_weight: float = 700.0,
  config: ControllerConfig = ControllerConfig(),
  model: IPModel | None = None,
) -> Controller:
  """The paper's training prosthesis without its random offsets, from the foot-load sensors.

  Each tick: the load is the sum of ``load_channels``; a heel strike is the load crossing
  ``contact_load x body_weight`` upwards at least ``min_stride`` s after the last strike (an
  unavailable load never fires one); a strike resets the stride clock and, if the stride lasted
  within ``stride_range``, sets the period; `phi = clip(since_strike / period, 0, 1)`;
  `u = -A exp(-((phi - center) / width)^2)`, clipped to the offset bounds. The clock starts at
  0 (as the training policy's), so the first stride is timed from the start, and the first
  heel strike may come at any time.
  """
  q = qp_config
  load_idx, control, dtype, lo, hi, dt, threshold = _clock_setup(
    layout, q, body_weight, config, model
  )
  zero = jnp.zeros((), dtype)

  def init(key):
    return QuasiPassiveState(
      zero, jnp.asarray(q.first_stride, dtype), jnp.zeros((), bool), jnp.zeros((), bool), key
    )

  def step(state, obs, mask):
    _check_obs(layout, obs, mask)
    clock, phi = _stride_clock(q, threshold, load_idx, dt, dtype, state, obs, mask)
    raw = jnp.broadcast_to(
      -q.amplitude * jnp.exp(-(((phi - q.center) / q.width) ** 2)), (len(control),)
    ).astype(dtype)
    cmd, clipped = _clip(raw, lo, hi)
    info = StepInfo(phi, raw, clipped, zero, jnp.zeros((), jnp.int32))
    return clock, cmd, info

  return Controller(init, step)


class FixedCurveState(NamedTuple):
  """The heel-strike clock (:class:`QuasiPassiveState`) and the curve ``(G,)``: offsets at the
  stride phases ``linspace(0, 1, G)``. The curve is state, not a constant of the step, so that
  walkers walking different curves are one program (``with_curves``)."""

  clock: QuasiPassiveState
  curve: jax.Array


def fixed_curve(
  layout: ChannelLayout,
  curve,
  clock: QuasiPassiveConfig = QuasiPassiveConfig(),
  body_weight: float = 700.0,
  config: ControllerConfig = ControllerConfig(),
  model: IPModel | None = None,
) -> Controller:
  """A fixed offset curve over the stride phase (the best-fixed-curve yardstick, or any curve).

  The stride phase ``phi`` comes from the same heel-strike clock as ``quasi_passive`` (its
  ``clock`` settings: load channels, contact load, stride limits; the curve fields of ``clock``
  are not used); the command is the curve ``(G,)``, tabulated at ``linspace(0, 1, G)``,
  linearly interpolated at ``phi`` and clipped to the offset bounds. With the quasi-passive
  curve tabulated finely it is the quasi-passive controller up to the interpolation.

  Raises:
    ValueError: if ``curve`` is not a finite 1-D array of >= 2 offsets, or on unknown channels.
  """
  curve = np.asarray(curve, np.float64)
  if curve.ndim != 1 or len(curve) < 2 or not np.isfinite(curve).all():
    raise ValueError(
      f"curve: expected a finite 1-D array of >= 2 offsets (rad), got shape {curve.shape}"
    )
  load_idx, control, dtype, lo, hi, dt, threshold = _clock_setup(
    layout, clock, body_weight, config, model
  )
  zero = jnp.zeros((), dtype)
  grid = jnp.linspace(0.0, 1.0, len(curve), dtype=dtype)
  values = jnp.asarray(curve, dtype)

  def init(key):
    return FixedCurveState(
      QuasiPassiveState(
        zero, jnp.asarray(clock.first_stride, dtype), jnp.zeros((), bool), jnp.zeros((), bool), key
      ),
      values,
    )

  def step(state, obs, mask):
    _check_obs(layout, obs, mask)
    c, phi = _stride_clock(clock, threshold, load_idx, dt, dtype, state.clock, obs, mask)
    raw = jnp.broadcast_to(jnp.interp(phi, grid, state.curve), (len(control),)).astype(dtype)
    cmd, clipped = _clip(raw, lo, hi)
    info = StepInfo(phi, raw, clipped, zero, jnp.zeros((), jnp.int32))
    return FixedCurveState(c, state.curve), cmd, info

  return Controller(init, step)


def with_curves(state: FixedCurveState, curves) -> FixedCurveState:
  """A batch of ``fixed_curve`` states (leading walker axis) walking ``curves`` ``(n, G)``.

  Raises:
    ValueError: if ``state`` is not a fixed-curve state or ``curves`` has another shape.
  """
  if not isinstance(state, FixedCurveState):
    raise ValueError(
      f"curves: the controller is not a fixed_curve controller ({type(state).__name__})"
    )
  curves = np.asarray(curves)
  if curves.shape != tuple(np.shape(state.curve)) or not np.isfinite(curves).all():
    raise ValueError(
      f"curves: expected finite offsets of shape {tuple(np.shape(state.curve))} (walkers, "
      f"curve points), got {curves.shape}"
    )
  return state._replace(curve=jnp.asarray(curves, state.curve.dtype))


# ---- reactive IP and MPIP ---------------------------------------------------------------


class MPIPLog(NamedTuple):
  """What an MPIP controller's last tick predicted, for calibration (``eval.calibration``).

  Attributes:
    tick: `()` int32, ticks so far (0 before the first; a new value marks a new tick).
    cost: `()` the MPC's predicted cost `J(v*)` of its chosen control weights.
    reference_cost: `()` the predicted cost `J(v_ref)` of the reference control weights `v_ref`
      (the posterior mean clipped into the box: the un-optimised, reactive IP's control;
      ``mpc.Solution.reference_cost``). `cost - reference_cost` is the predicted change.
    term_values: `(L,)` raw term values `T_l(v*)` (e.g. the knee term `∫ y_knee^2 dphi` over
      the signal horizon, in channel units^2 x phase).
    reference_term_values: `(L,)` `T_l(v_ref)`.
    phase: `()` the phase `phi` the horizons start at (filter's circular mean).
    phase_velocity: `()` the filter's mean phase velocity, phase per second.
    signal_horizon: `()` `H_x` (phase) of the tick's solve.
    control_horizon: `()` `H_u` (phase).
  """

  tick: jax.Array
  cost: jax.Array
  reference_cost: jax.Array
  term_values: jax.Array
  reference_term_values: jax.Array
  phase: jax.Array
  phase_velocity: jax.Array
  signal_horizon: jax.Array
  control_horizon: jax.Array


# The scalars of ``MPIPLog`` in the order of ``mpip_log_vector``; the term values follow.
MPIP_LOG_SCALARS = (
  "tick",
  "cost",
  "reference_cost",
  "phase",
  "phase_velocity",
  "signal_horizon",
  "control_horizon",
)


def mpip_log_vector(log: MPIPLog) -> jax.Array:
  """`(7 + 2 L,)` one vector of a log: ``MPIP_LOG_SCALARS``, ``term_values``,
  ``reference_term_values`` (the tick as a number of the log's dtype)."""
  dtype = log.cost.dtype
  scalars = jnp.stack([jnp.asarray(getattr(log, n)).astype(dtype) for n in MPIP_LOG_SCALARS])
  return jnp.concatenate([scalars, log.term_values, log.reference_term_values])


def mpip_log_dict(vectors, term_names) -> dict:
  """The fields of ``mpip_log_vector`` outputs `(..., 7 + 2 L)` by name, as NumPy arrays
  (`(...)` scalars, `(..., L)` term values), with ``term_names`` (the `L` names)."""
  v = np.asarray(vectors)
  n, names = len(MPIP_LOG_SCALARS), tuple(term_names)
  if v.shape[-1] != n + 2 * len(names):
    raise ValueError(
      f"vectors: expected a last axis of {n + 2 * len(names)} ({n} scalars and 2 x "
      f"{len(names)} term values), got shape {v.shape}"
    )
  out: dict = {k: v[..., i] for i, k in enumerate(MPIP_LOG_SCALARS)}
  out["term_values"] = v[..., n : n + len(names)]
  out["reference_term_values"] = v[..., n + len(names) :]
  out["term_names"] = names
  return out


class FilterControllerState(NamedTuple):
  """State of the IP / MPIP controllers: the filter ensemble, the key, the last command and,
  for MPIP, the MPC's numbers and the last tick's log.

  `mpc` is state rather than a constant of the step so that MPIP controllers that differ only in
  their numbers (cost weights, horizons, learning rate) are one program, and a batch of walkers
  can walk a batch of cost weights in one call (``with_mpc_params``). None for the reactive IP;
  so is `log` (``MPIPLog``: the predicted costs of the last tick, for calibration).
  """

  filter: enkf.FilterState
  key: jax.Array
  command: jax.Array
  mpc: mpc_lib.MPCParams | None = None
  log: MPIPLog | None = None


def _filter_tick(model, filter_config, filter_params, config, control, state, obs, mask):
  _check_obs(model.layout, obs, mask)
  key, k_filter, k_solve = jax.random.split(state.key, 3)
  obs = jnp.asarray(obs, model.weight_mean.dtype)
  mask = jnp.asarray(mask, bool)
  if config.observe_command:
    idx = jnp.asarray(control)
    obs = obs.at[idx].set(state.command)
    mask = mask.at[idx].set(True)
  fstate, diag = enkf.step(
    model,
    filter_params,
    state.filter,
    obs,
    mask,
    k_filter,
    method=filter_config.update,
    dt_steps=config.dt_steps(model.layout.sample_rate),
  )
  return fstate, diag, key, k_solve


def _ip_command(model, fstate, control):
  mean, _ = enkf.forecast(model, fstate, jnp.zeros((1,), fstate.ensemble.dtype))
  return mean[0, jnp.asarray(control)]


def reactive_ip(
  model: IPModel,
  filter_config: enkf.FilterConfig = enkf.FilterConfig(),
  filter_params: enkf.FilterParams | None = None,
  config: ControllerConfig = ControllerConfig(),
) -> Controller:
  """The paper's reactive IP: command = the filter's mean control at the current phase.

  u = (1/E) sum_j Phi(phi_j)^T w_{u, j}
  """
  filter_params = enkf.default_params(model) if filter_params is None else filter_params
  control = _control_indices(model.layout, config.control)
  dtype = model.weight_mean.dtype
  lo, hi = _bounds(config, control, model, dtype)
  zero = jnp.zeros((), dtype)

  def init(key):
    k_init, key = jax.random.split(key)
    fstate = enkf.init(model, filter_config, filter_params, k_init)
    cmd, _ = _clip(_ip_command(model, fstate, control), lo, hi)
    return FilterControllerState(fstate, key, cmd)

  def step(state, obs, mask):
    fstate, diag, key, _ = _filter_tick(
      model, filter_config, filter_params, config, control, state, obs, mask
    )
    raw = _ip_command(model, fstate, control)
    cmd, clipped = _clip(raw, lo, hi)
    info = StepInfo(diag.phase_mean, raw, clipped, zero, jnp.zeros((), jnp.int32))
    return FilterControllerState(fstate, key, cmd), cmd, info

  return Controller(init, step)


def mpip(
  model: IPModel,
  mpc_config: mpc_lib.MPCConfig = mpc_lib.MPCConfig(),
  mpc_params: mpc_lib.MPCParams | None = None,
  filter_config: enkf.FilterConfig = enkf.FilterConfig(),
  filter_params: enkf.FilterParams | None = None,
  config: ControllerConfig = ControllerConfig(),
) -> Controller:
  """MPIP: filter step, then an MPC solve over the control weights; `u = Phi_u(phi)^T v*`.

  If the solver finds no finite candidate (``mpc.STATUS_FALLBACK``) it returns the posterior
  mean control weights, so the command falls back to the IP's. The state's ``log``
  (``MPIPLog``) holds the last tick's predicted costs of the chosen and the reference command,
  its phase, phase velocity and horizons.
  """
  mpc_lib.validate(model, mpc_config, mpc_params)
  if config.control is not None and tuple(config.control) != mpc_config.cost.control:
    raise ValueError(
      f"control: the controller commands {list(config.control)} but the MPC "
      f"optimises {list(mpc_config.cost.control)}; leave control=None"
    )
  control = _control_indices(model.layout, mpc_config.cost.control)
  filter_params = enkf.default_params(model) if filter_params is None else filter_params
  mpc_params = mpc_lib.default_params(model, mpc_config) if mpc_params is None else mpc_params
  dtype = model.weight_mean.dtype
  lo, hi = _bounds(config, control, model, dtype)

  # the model's dtype, strongly typed: states with other numbers are then the same program's input
  mpc_params = jax.tree.map(lambda x: jnp.asarray(x, dtype), mpc_params)
  n_terms = mpc_config.cost.n_terms
  sample_rate = float(model.layout.sample_rate)

  def init(key):
    k_init, key = jax.random.split(key)
    fstate = enkf.init(model, filter_config, filter_params, k_init)
    cmd, _ = _clip(_ip_command(model, fstate, control), lo, hi)
    z, zl = jnp.zeros((), dtype), jnp.zeros((n_terms,), dtype)
    log = MPIPLog(jnp.zeros((), jnp.int32), z, z, zl, zl, z, z, z, z)
    return FilterControllerState(fstate, key, cmd, mpc_params, log)

  def step(state, obs, mask):
    fstate, diag, key, k_solve = _filter_tick(
      model, filter_config, filter_params, config, control, state, obs, mask
    )
    result = mpc_lib.solve(model, fstate, mpc_config, state.mpc, k_solve)
    cmd, clipped = _clip(result.command, lo, hi)
    info = StepInfo(result.phase, result.command, clipped, result.cost, result.stats.status)
    as_dtype = lambda x: jnp.asarray(x).astype(dtype)
    log = MPIPLog(
      (state.log.tick + 1).astype(jnp.int32),
      as_dtype(result.cost),
      as_dtype(result.reference_cost),
      as_dtype(result.term_values),
      as_dtype(result.reference_term_values),
      as_dtype(result.phase),
      as_dtype(jnp.mean(fstate.phase_velocity) * sample_rate),
      as_dtype(state.mpc.signal_horizon),
      as_dtype(state.mpc.control_horizon),
    )
    return FilterControllerState(fstate, key, cmd, state.mpc, log), cmd, info

  return Controller(init, step)


def with_mpc_params(
  state: FilterControllerState, params: mpc_lib.MPCParams
) -> FilterControllerState:
  """An MPIP state (one walker's or a batch's) with its MPC numbers replaced by `params`.

  A batch of walkers then walks a batch of settings (cost weights, horizons, ...) in one call of
  one program: stack the settings' ``MPCParams`` along the batch axis of `state`.

  Args:
    state: from an ``mpip`` controller's ``init`` (vmapped for a batch).
    params: ``MPCParams`` whose every leaf has the shape of the same leaf of ``state.mpc`` (so
      a leading walker axis for a batched state); cast to the state's dtypes.

  Raises:
    ValueError: `state` is not an MPIP state, or a leaf of `params` has another shape, or a
      value is out of its range (``mpc.check_values``).
  """
  if not isinstance(state, FilterControllerState) or state.mpc is None:
    raise ValueError("state: expected the state of an mpip controller (it carries MPC params)")
  if not isinstance(params, mpc_lib.MPCParams):
    raise ValueError(f"params: expected mpc.MPCParams, got {type(params).__name__}")
  for name in mpc_lib.MPCParams._fields:
    new, old = np.shape(getattr(params, name)), np.shape(getattr(state.mpc, name))
    if new != old:
      raise ValueError(
        f"params.{name}: expected shape {old} (the state's; a batched state has "
        f"a leading walker axis), got {new}"
      )
  params = jax.tree.map(lambda x, like: jnp.asarray(x, like.dtype), params, state.mpc)
  mpc_lib.check_values(params)  # after the cast (a horizon may underflow in float32)
  return state._replace(mpc=params)


# ---- finite-state impedance (Open Source Leg ankle) -------------------------------------

EARLY_STANCE, LATE_STANCE, SWING_FLEXION, SWING_EXTENSION = 0, 1, 2, 3
FSM_STATES = ("early_stance", "late_stance", "swing_flexion", "swing_extension")


@dataclasses.dataclass(frozen=True)
class ImpedanceConfig:
  """Which channels the FSM reads.

  Attributes:
    load_channels: channels summed into the foot load (N), e.g. heel and toe force.
    ankle_channel: prosthesis ankle angle (rad, dorsiflexion positive).
    ankle_velocity_channel: ankle angular velocity (rad/s); `None` = finite difference of the
      angle between ticks.
  """

  load_channels: tuple[str, ...] = ("heel_force", "toe_force")
  ankle_channel: str = "ankle_angle"
  ankle_velocity_channel: str | None = None

  def __post_init__(self):
    _set_load_channels(self)


class ImpedanceParams(NamedTuple):
  """Traced FSM thresholds and per-state equilibrium angles (the spring offsets).

  Defaults (``default_impedance_params``) follow the Open Source Leg ankle walking FSM
  (opensourceleg examples), in radians and body-weight fractions.

  Attributes:
    body_weight: N.
    equilibrium: `(4,)` offset per state: early stance, late stance, swing flexion, swing
      extension (rad).
    load_late_stance: early -> late stance when load > this x body weight ...
    ankle_late_stance: ... and the ankle angle > this (rad).
    load_swing: late stance -> swing flexion when load < this x body weight (toe off).
    ankle_swing_extension: swing flexion -> extension when the angle > this (rad) ...
    velocity_swing_extension: ... and the angular velocity < this (rad/s) ...
    swing_flexion_timeout: ... or after this many seconds in swing flexion.
    load_heel_strike: swing extension -> early stance when load > this x body weight.
  """

  body_weight: jax.Array
  equilibrium: jax.Array
  load_late_stance: jax.Array
  ankle_late_stance: jax.Array
  load_swing: jax.Array
  ankle_swing_extension: jax.Array
  velocity_swing_extension: jax.Array
  swing_flexion_timeout: jax.Array
  load_heel_strike: jax.Array


def default_impedance_params(
  body_weight: float = 700.0, dtype=None, **overrides
) -> ImpedanceParams:
  """OSL ankle FSM defaults: equilibria -2, -20, 25, 15 deg; thresholds 0.25 BW and 6 deg
  (early -> late stance), 0.15 BW (toe off), 15 deg and 3 rad/s or 0.25 s (swing), 0.4 BW
  (heel strike)."""
  dtype = dtype or jnp.asarray(0.0).dtype
  base = dict(
    body_weight=body_weight,
    equilibrium=np.deg2rad([-2.0, -20.0, 25.0, 15.0]),
    load_late_stance=0.25,
    ankle_late_stance=np.deg2rad(6.0),
    load_swing=0.15,
    ankle_swing_extension=np.deg2rad(15.0),
    velocity_swing_extension=3.0,
    swing_flexion_timeout=0.25,
    load_heel_strike=0.4,
  )
  unknown = set(overrides) - set(base)
  if unknown:
    raise ValueError(f"unknown impedance param(s) {sorted(unknown)}; valid: {sorted(base)}")
  base.update(overrides)
  params = ImpedanceParams(**{k: jnp.asarray(v, dtype) for k, v in base.items()})
  if params.equilibrium.shape != (4,):
    raise ValueError(
      f"equilibrium: expected 4 angles {FSM_STATES}, got shape {params.equilibrium.shape}"
    )
  return params


class ImpedanceState(NamedTuple):
  """FSM state index, seconds in that state, the previous ankle angle, the key."""

  fsm: jax.Array
  time_in_state: jax.Array
  previous_angle: jax.Array
  key: jax.Array


def impedance(
  layout: ChannelLayout,
  fsm_config: ImpedanceConfig = ImpedanceConfig(),
  params: ImpedanceParams | None = None,
  config: ControllerConfig = ControllerConfig(),
  model: IPModel | None = None,
) -> Controller:
  """The OSL ankle's four-state FSM; each state commands its equilibrium angle as the offset.

  Transitions (checked once per tick; an unavailable (NaN / masked) input never fires one):
  early -> late stance: load > a BW and angle > theta_ls; late stance -> swing flexion:
  load < b BW; swing flexion -> extension: (angle > theta_se and velocity < omega_se) or time in
  state > t_max; swing extension -> early stance: load > c BW.
  """
  params = default_impedance_params() if params is None else params
  names = list(layout.names)

  def find(n, what):
    if n not in layout.names:
      raise ValueError(f"{what}: unknown channel {n!r}; valid channels: {names}")
    return layout.names.index(n)

  load_idx = np.asarray([find(n, "load_channels") for n in fsm_config.load_channels])
  ankle_idx = find(fsm_config.ankle_channel, "ankle_channel")
  vel_idx = (
    None
    if fsm_config.ankle_velocity_channel is None
    else find(fsm_config.ankle_velocity_channel, "ankle_velocity_channel")
  )
  control = _control_indices(layout, config.control)
  dtype = params.body_weight.dtype
  lo, hi = _bounds_or_unbounded(config, control, model, dtype)
  dt = 1.0 / (config.control_rate or layout.sample_rate)  # seconds per tick

  def init(key):
    return ImpedanceState(
      jnp.asarray(EARLY_STANCE, jnp.int32), jnp.zeros((), dtype), jnp.asarray(jnp.nan, dtype), key
    )

  def step(state, obs, mask):
    _check_obs(layout, obs, mask)
    obs = jnp.asarray(obs, dtype)
    ok = jnp.logical_and(jnp.asarray(mask, bool), jnp.isfinite(obs))
    safe = jnp.where(ok, obs, 0.0)
    load_ok = jnp.all(ok[load_idx])
    load = jnp.sum(safe[load_idx])
    angle_ok, angle = ok[ankle_idx], safe[ankle_idx]
    if vel_idx is None:
      vel_ok = angle_ok & jnp.isfinite(state.previous_angle)
      velocity = jnp.where(vel_ok, (angle - jnp.nan_to_num(state.previous_angle)) / dt, 0.0)
    else:
      vel_ok, velocity = ok[vel_idx], safe[vel_idx]
    bw = params.body_weight
    s = state.fsm
    es_ls = (
      load_ok
      & angle_ok
      & (load > params.load_late_stance * bw)
      & (angle > params.ankle_late_stance)
    )
    ls_sf = load_ok & (load < params.load_swing * bw)
    sf_se = (
      angle_ok
      & vel_ok
      & (angle > params.ankle_swing_extension)
      & (velocity < params.velocity_swing_extension)
    ) | (state.time_in_state + dt > params.swing_flexion_timeout)
    se_es = load_ok & (load > params.load_heel_strike * bw)
    fire = jnp.stack([es_ls, ls_sf, sf_se, se_es])[s]
    nxt = jnp.where(fire, (s + 1) % 4, s).astype(jnp.int32)
    time_in_state = jnp.where(fire, 0.0, state.time_in_state + dt)
    raw = jnp.broadcast_to(params.equilibrium[nxt], (len(control),))
    cmd, clipped = _clip(raw, lo, hi)
    prev = jnp.where(angle_ok, angle, state.previous_angle)
    info = StepInfo(nxt.astype(dtype) / 4, raw, clipped, jnp.zeros((), dtype), nxt)
    return ImpedanceState(nxt, time_in_state, prev, state.key), cmd, info

  return Controller(init, step)


def run(controller: Controller, key: jax.Array, observations, masks):
  """Run a controller over a `(T, D)` observation stream with ``lax.scan``.

  Returns:
    `(final_state, commands (T, C), infos)` with `(T, ...)` info leaves.
  """
  observations = jnp.asarray(observations)
  masks = jnp.asarray(masks, bool)
  if observations.ndim != 2 or masks.shape != observations.shape:
    raise ValueError(
      f"observations/masks: expected equal (T, D) shapes, got "
      f"{observations.shape} and {masks.shape}"
    )

  def body(state, inp):
    state, cmd, info = controller.step(state, *inp)
    return state, (cmd, info)

  state, (cmds, infos) = jax.lax.scan(body, controller.init(key), (observations, masks))
  return state, cmds, infos


# ---- one tick at a time from Python -------------------------------------------------------


class OnlineController(NamedTuple):
  """A controller for one stream, one tick at a time from Python (``online``).

  Attributes:
    step: `(packed, obs, mask) -> (packed, command)`, jitted; the input's buffers are donated
      (updated in place where the backend allows: do not reuse them).
    init: `() -> packed`, the initial state (``controller.init(key)``) packed afresh: a tuple of
      flat buffers, one per dtype.
    unpack: `packed -> state`, the controller's own state pytree (e.g. the MPIP log).
    pack: `state -> packed` (e.g. a state from ``with_mpc_params``).
  """

  step: Callable
  init: Callable
  unpack: Callable
  pack: Callable


def online(controller: Controller, key: jax.Array, *, donate: bool = True) -> OnlineController:
  """The controller's ``step`` as one jitted call per tick whose state crosses as few arrays.

  From Python every array that crosses into or out of a compiled program costs per-call time,
  and a controller's state has many (the MPIP state ~25: the ensemble, the key, the MPC numbers,
  the log); here the state's leaves are packed into one flat buffer per dtype (three for MPIP)
  inside the program, so per tick only those buffers, `obs` and `mask` cross in and the buffers
  and the command come back (no ``StepInfo``: take it from ``controller.step`` where needed).
  The arithmetic is ``step``'s: the same commands and states bit for bit
  (``tests/test_controllers.py``).

  Args:
    controller: any controller of this module.
    key: the key of ``controller.init``.
    donate: donate the packed buffers to each step.

  Returns:
    ``OnlineController``; a stream is ``s = c.init()`` then, per tick,
    ``s, command = c.step(s, obs, mask)``.

  Raises:
    ValueError: a state with a key of the new typed kind (``jax.random.key``); use
      ``jax.random.PRNGKey``.
  """
  state0 = controller.init(key)
  leaves, treedef = jax.tree.flatten(state0)
  for leaf in leaves:
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      raise ValueError(
        "key: a typed PRNG key in the state cannot be packed; pass a jax.random.PRNGKey"
      )
  dtypes = sorted({np.dtype(leaf.dtype) for leaf in leaves}, key=str)
  groups = [[i for i, leaf in enumerate(leaves) if np.dtype(leaf.dtype) == d] for d in dtypes]
  shapes = [np.shape(leaf) for leaf in leaves]

  def pack(state):
    flat = jax.tree.leaves(state)
    if len(flat) != len(leaves):
      raise ValueError(f"state: expected {len(leaves)} leaves (the controller's), got {len(flat)}")
    return tuple(
      jnp.concatenate([jnp.ravel(jnp.asarray(flat[i], d)) for i in g])
      for d, g in zip(dtypes, groups)
    )

  def unpack(packed):
    out: list = [None] * len(leaves)
    for buf, g in zip(packed, groups):
      at = 0
      for i in g:
        n = int(np.prod(shapes[i], dtype=np.int64))
        out[i] = buf[at : at + n].reshape(shapes[i])
        at += n
    return jax.tree.unflatten(treedef, out)

  def step(packed, obs, mask):
    state, command, _ = controller.step(unpack(packed), obs, mask)
    return pack(state), command

  compiled = jax.jit(step, donate_argnums=(0,) if donate else ())
  pack_j = jax.jit(pack)
  return OnlineController(compiled, lambda: pack_j(state0), jax.jit(unpack), pack_j)
