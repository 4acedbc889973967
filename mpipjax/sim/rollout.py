"""Batched closed-loop rollouts of walkers in MJX, and a plain-MuJoCo single-walker reference.

One physics step of one walker (``dt = ModelConfig.timestep``)::

    d = forward(m, d)                                     # state t: kinematics, forces, qacc
    if step % human_every == 0:                           # human controller tick
        human_state, excitation = human_step(params, human_state, StepInput(d, obs))
        ctrl[muscles] = clip(excitation, 0, 1)
    if step % prosthesis_every == 0:                      # prosthesis controller tick
        ctrl_state, theta_ref = prosthesis_step(ctrl_state, StepInput(d, obs))
        ctrl[prosthesis] = clip(theta_ref, *offset_bounds)
    if step % record_every == 0: record channels of d      # consistent state-t channels
    d = integrate(m, d)                                   # Euler / implicitfast -> t + dt

``obs`` is the observed + control channel vector of :mod:`mpipjax.sim.sensors` at state ``t``. A
command decided at tick ``t`` acts from step ``t + dt`` on (forward dynamics at ``t`` already used
the previous ``ctrl``): a one-physics-step latency, small next to the muscles' activation dynamics.
The prosthesis spring itself is evaluated by MuJoCo at every physics step; only its offset is set
at the controller rate.

Batching: walkers are ``vmap``-ped; each has its own ``mjx.Data``, human-controller state and
parameters, and prosthesis-controller state (pytrees with a leading walker axis). The step counter
is shared, so the controller ticks are ``lax.cond``s with an unbatched predicate (a real branch
under ``vmap``, not a select). A chunk of ``chunk_steps`` physics steps is one jitted ``lax.scan``;
:func:`run` loops over chunks on the host, printing progress, with no recompilation between chunks.

XLA CPU: batched MJX programs of 32 or more walkers never returned on a 2-core machine (jax
0.10.2, mujoco-mjx 3.17; float64 from 32 walkers on, float32 intermittently at 64: every thread
parked on a futex, the host waiting for a result no worker computed). XLA CPU's
concurrency-optimized scheduler is what hangs: with it off the same programs run.
:func:`mpipjax.xla_flags.configure` turns it off before JAX starts (the ``mpipjax``
command calls it first thing); :func:`make_rollout` calls it too and warns on CPU when it came
too late.

Falls: a walker whose pelvis height drops below ``fall_height`` or whose state becomes non-finite
is marked fallen at that time; from then on its state (simulator and controllers) is frozen at the
last finite state before the fall, so it never produces NaN, and its samples are masked out
(``Recording.alive``).
"""

from __future__ import annotations

import math
import sys
import time as _time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mpipjax import xla_flags
from mpipjax.sim import sensors as _sensors
from mpipjax.sim.model import ModelConfig

__all__ = [
  "RolloutConfig",
  "StepInput",
  "WalkerRolloutState",
  "RolloutState",
  "Recording",
  "Rollout",
  "make_rollout",
  "init_state",
  "run",
  "rollout_mujoco",
  "constant_human",
  "constant_prosthesis",
]


@dataclass(frozen=True)
class RolloutConfig:
  """Static rollout settings (changing one recompiles).

  Attributes:
    chunk_steps: physics steps per jitted chunk (host progress granularity).
    record_every: physics steps between recorded samples (decimation); must divide chunk_steps.
    human_every: physics steps between human-controller ticks.
    prosthesis_every: physics steps between prosthesis-controller ticks.
    fall_height: pelvis-origin height (m) below which a walker has fallen (standing: ~0.92 m).
    max_qvel: a walker whose any joint speed exceeds this (rad/s or m/s) has diverged and is
      treated as fallen (explicit integration blow-ups stay finite for a few steps).
    max_pitch: a walker whose pelvis pitch exceeds this (rad) in magnitude has fallen (``None``:
      no pitch criterion; the walker tuning uses 1.0).
    channels: names of the recorded channels (``None``: all of ``sensors.channels``).
  """

  chunk_steps: int = 500
  record_every: int = 5
  human_every: int = 5
  prosthesis_every: int = 5
  fall_height: float = 0.6
  max_qvel: float = 500.0
  max_pitch: float | None = None
  channels: tuple[str, ...] | None = None

  def __post_init__(self):
    for name in ("chunk_steps", "record_every", "human_every", "prosthesis_every"):
      v = getattr(self, name)
      if not (isinstance(v, (int, np.integer)) and v >= 1):
        raise ValueError(f"RolloutConfig.{name} must be an int >= 1, got {v!r}")
    if self.chunk_steps % self.record_every:
      raise ValueError(
        f"RolloutConfig.record_every ({self.record_every}) must divide chunk_steps "
        f"({self.chunk_steps})"
      )
    if not (np.isfinite(self.fall_height) and 0.0 < self.fall_height < 2.0):
      raise ValueError(f"RolloutConfig.fall_height must be in (0, 2) m, got {self.fall_height!r}")
    if not (np.isfinite(self.max_qvel) and self.max_qvel > 0):
      raise ValueError(f"RolloutConfig.max_qvel must be a finite number > 0, got {self.max_qvel!r}")
    if self.max_pitch is not None and not (np.isfinite(self.max_pitch) and self.max_pitch > 0):
      raise ValueError(
        f"RolloutConfig.max_pitch must be None or a number > 0, got {self.max_pitch!r}"
      )
    if self.channels is not None:
      if isinstance(self.channels, str) or not all(isinstance(c, str) for c in self.channels):
        raise ValueError(
          f"RolloutConfig.channels must be a tuple of names or None, got {self.channels!r}"
        )
      object.__setattr__(self, "channels", tuple(self.channels))


class StepInput(NamedTuple):
  """What a controller sees at its tick: the walker's ``mjx.Data`` after forward dynamics at the
  current state, and the observed + control channel vector (``sensors.OBSERVED`` order); the MuJoCo
  reference rollout passes ``data=None`` and a NumPy vector."""

  data: Any
  observed: jnp.ndarray | np.ndarray


HumanStep = Callable[[Any, Any, StepInput], tuple[Any, jnp.ndarray]]
ProsthesisStep = Callable[[Any, StepInput], tuple[Any, jnp.ndarray]]


class WalkerRolloutState(NamedTuple):
  """Per-walker state (every leaf has a leading walker axis in a batch).

  Attributes:
    data: ``mjx.Data``.
    human: human-controller state.
    prosthesis: prosthesis-controller state.
    fallen: bool, the walker has fallen.
    fall_time: time of the fall (s); ``-1`` while not fallen.
  """

  data: Any
  human: Any
  prosthesis: Any
  fallen: jnp.ndarray
  fall_time: jnp.ndarray


class RolloutState(NamedTuple):
  """Batched walkers plus the shared physics-step counter."""

  walkers: WalkerRolloutState
  step: jnp.ndarray


class Recording(NamedTuple):
  """Recorded samples (NumPy after :func:`run`).

  Attributes:
    values: ``(T, B, C)`` channel values (``channel_names`` order).
    time: ``(T,)`` simulation time of each sample (s).
    alive: ``(T, B)`` bool, False once a walker has fallen (its values are then frozen).
    channel_names: the recorded channel names.
    extra: ``(T, B, P)`` values of ``make_rollout``'s ``prosthesis_record`` (the prosthesis
      controller's state at each sample, e.g. its forecasts), or ``None``.
  """

  values: Any
  time: Any
  alive: Any
  channel_names: tuple[str, ...]
  extra: Any = None


class Rollout(NamedTuple):
  """A compiled rollout: ``chunk(params, state) -> (state, Recording)`` (places the inputs on the
  walker sharding with ``place(params, state) -> (params, state)`` and calls ``chunk_jit``, the
  jitted chunk returning ``(state, (values, time, alive))``; records the state at every
  ``record_every``-th step of the chunk) and its settings."""

  chunk: Callable
  chunk_jit: Any
  place: Callable
  model: Any
  slay: _sensors.SensorLayout
  config: RolloutConfig
  model_config: ModelConfig
  channel_names: tuple[str, ...]


def _integrate(m, d):
  integ = int(m.opt.integrator)
  if integ == int(mujoco.mjtIntegrator.mjINT_EULER):
    return mjx.euler(m, d)
  if integ == int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST):
    return mjx.implicit(m, d)
  raise ValueError(
    f"model integrator {integ}: rollouts support Euler and implicitfast (RK4 re-runs forward)"
  )


def _where_tree(pred, a, b):
  """Leafwise ``where(pred[walker], a, b)`` over batched pytrees."""

  def sel(x, y):
    return jnp.where(jnp.reshape(pred, (-1,) + (1,) * (jnp.ndim(x) - 1)), x, y)

  return jax.tree_util.tree_map(sel, a, b)


def make_rollout(
  mj_model: mujoco.MjModel,
  model_config: ModelConfig,
  human_step: HumanStep,
  prosthesis_step: ProsthesisStep,
  config: RolloutConfig = RolloutConfig(),
  mx=None,
  prosthesis_record: Callable[[Any], jnp.ndarray] | None = None,
) -> Rollout:
  """Build the jitted chunk function for a batch of walkers.

  Args:
    mj_model: the compiled model (``model.build_model(model_config)``).
    model_config: its configuration (offset bounds, layout).
    human_step: ``(params, human_state, StepInput) -> (human_state, excitation)`` for one
      walker; ``excitation`` has one entry per muscle in ``layout.muscle_ctrl`` order, clipped to
      ``[0, 1]``.
    prosthesis_step: ``(ctrl_state, StepInput) -> (ctrl_state, theta_ref)`` for one walker;
      ``theta_ref`` (rad) is clipped to ``model_config.offset_bounds``. Never called for the
      intact model.
    config: rollout settings.
    mx: an ``mjx.Model`` of ``mj_model`` to reuse (default: ``mjx.put_model(mj_model)``).
    prosthesis_record: optional ``ctrl_state -> (P,)`` for one walker, recorded with the
      channels at every sample (``Recording.extra``): what the prosthesis controller believed.

  Returns:
    A :class:`Rollout`; call ``rollout.chunk(params, state)`` (jitted) or :func:`run`.

  Raises:
    ValueError: on an unknown recorded channel or an unsupported integrator.
  """
  if not isinstance(config, RolloutConfig):
    raise ValueError(f"config must be a RolloutConfig, got {type(config).__name__}")
  if not isinstance(model_config, ModelConfig):
    raise ValueError(f"model_config must be a ModelConfig, got {type(model_config).__name__}")
  if int(mj_model.opt.integrator) not in (
    int(mujoco.mjtIntegrator.mjINT_EULER),
    int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST),
  ):
    raise ValueError("mj_model: rollouts support the Euler and implicitfast integrators only")
  if not xla_flags.configure() and jax.default_backend() == "cpu":
    warnings.warn(
      "XLA CPU's concurrency-optimized scheduler is on (JAX started before "
      "mpipjax.xla_flags.configure() was called, or XLA_FLAGS turns it on): batched MJX "
      "rollouts of 32 or more walkers can hang; call mpipjax.xla_flags.configure() before "
      f"using JAX, or start Python with XLA_FLAGS={xla_flags.CPU_SCHEDULER_FLAG}=false",
      RuntimeWarning,
      stacklevel=2,
    )
  slay = _sensors.sensor_layout(mj_model, model_config)
  if config.max_pitch is not None and slay.base.root_pitch_qpos < 0:
    raise ValueError("config.max_pitch: needs a planar model (the 3D root has no pitch joint)")
  names = slay.channel_names if config.channels is None else config.channels
  idx = _sensors.channel_index(slay, names)
  only_observed = bool(np.all(idx < slay.n_observed))
  lay = slay.base
  if mx is None:
    mx = mjx.put_model(mj_model, impl="jax")
  muscle_ctrl = np.array(lay.muscle_ctrl, dtype=np.int32)
  pa = lay.prosthesis_actuator
  lo, hi = model_config.offset_bounds
  dt = float(mj_model.opt.timestep)
  zq, fall_h, max_qvel = lay.root_z_qpos, config.fall_height, config.max_qvel
  n_records = config.chunk_steps // config.record_every

  def observed(d):
    return _sensors.observed_mjx(mx, d, slay)

  def record(d):
    if only_observed:
      return observed(d)[idx]
    return _sensors.read_mjx(mx, d, slay)[idx]

  def human_tick(params, w, obs):
    def one(p, h, d, o):
      h2, exc = human_step(p, h, StepInput(d, o))
      exc = jnp.clip(jnp.asarray(exc, d.ctrl.dtype), 0.0, 1.0)
      return h2, d.replace(ctrl=d.ctrl.at[muscle_ctrl].set(exc))

    h2, d2 = jax.vmap(one)(params, w.human, w.data, obs)
    return w._replace(human=h2, data=d2)

  def prosthesis_tick(w, obs):
    def one(c, d, o):
      c2, ref = prosthesis_step(c, StepInput(d, o))
      ref = jnp.clip(jnp.asarray(ref, d.ctrl.dtype).reshape(()), lo, hi)
      return c2, d.replace(ctrl=d.ctrl.at[pa].set(ref))

    c2, d2 = jax.vmap(one)(w.prosthesis, w.data, obs)
    return w._replace(prosthesis=c2, data=d2)

  def physics_step(params, carry, k):
    # k: step index within the chunk (unbatched). The carried Data holds the state at t (its
    # derived fields are stale); forward -> controller ticks -> record -> integrate.
    state, buf, tbuf, abuf, xbuf = carry
    w0, step = state.walkers, state.step
    w = w0._replace(data=jax.vmap(lambda d: mjx.forward(mx, d))(w0.data))
    obs = jax.vmap(observed)(w.data)
    w = jax.lax.cond(
      step % config.human_every == 0, lambda w: human_tick(params, w, obs), lambda w: w, w
    )
    if pa >= 0:
      w = jax.lax.cond(
        step % config.prosthesis_every == 0, lambda w: prosthesis_tick(w, obs), lambda w: w, w
      )

    def write(bufs):
      buf, tbuf, abuf, xbuf = bufs
      r = k // config.record_every
      if prosthesis_record is not None:
        xbuf = xbuf.at[r].set(jax.vmap(prosthesis_record)(w.prosthesis).astype(xbuf.dtype))
      return (
        buf.at[r].set(jax.vmap(record)(w.data).astype(buf.dtype)),
        tbuf.at[r].set(w.data.time[0].astype(tbuf.dtype)),
        abuf.at[r].set(~w0.fallen),
        xbuf,
      )

    buf, tbuf, abuf, xbuf = jax.lax.cond(
      k % config.record_every == 0, write, lambda b: b, (buf, tbuf, abuf, xbuf)
    )
    d1 = jax.vmap(lambda d: _integrate(mx, d))(w.data)
    ok = jax.vmap(
      lambda d: (
        jnp.all(jnp.isfinite(d.qpos))
        & jnp.all(jnp.isfinite(d.act))
        & jnp.all(jnp.abs(d.qvel) < max_qvel)
      )
    )(d1)  # NaN fails the comparison too
    ok = ok & (d1.qpos[:, zq] >= fall_h)
    if config.max_pitch is not None:
      ok = ok & (jnp.abs(d1.qpos[:, lay.root_pitch_qpos]) <= config.max_pitch)
    new_fall = (~w0.fallen) & (~ok)
    fallen = w0.fallen | new_fall
    fall_time = jnp.where(new_fall, w0.data.time + dt, w0.fall_time)
    keep = ~fallen  # fallen walkers keep their last state before the fall (finite)
    w_out = WalkerRolloutState(
      data=_where_tree(keep, d1, w0.data),
      human=_where_tree(keep, w.human, w0.human),
      prosthesis=_where_tree(keep, w.prosthesis, w0.prosthesis),
      fallen=fallen,
      fall_time=fall_time,
    )
    return (RolloutState(w_out, step + 1), buf, tbuf, abuf, xbuf), None

  def chunk(params, state: RolloutState):
    B = state.walkers.fallen.shape[0]
    dtype = state.walkers.data.qpos.dtype
    n_extra = 0
    if prosthesis_record is not None:
      one = jax.tree_util.tree_map(lambda x: x[0], state.walkers.prosthesis)
      n_extra = int(np.prod(jax.eval_shape(prosthesis_record, one).shape))
    bufs = (
      jnp.zeros((n_records, B, len(idx)), dtype),
      jnp.zeros((n_records,), dtype),
      jnp.zeros((n_records, B), bool),
      jnp.zeros((n_records, B, n_extra), dtype),
    )
    (state, buf, tbuf, abuf, xbuf), _ = jax.lax.scan(
      lambda c, k: physics_step(params, c, k),
      (state,) + bufs,
      jnp.arange(config.chunk_steps, dtype=jnp.int32),
    )
    return state, (buf, tbuf, abuf, xbuf)

  jitted = jax.jit(chunk)
  names = tuple(names)
  # Walkers are sharded over all local devices (data parallel); putting every input on an
  # explicit sharding also keeps the compiled program's cache key fixed between chunks.
  devices = np.array(jax.devices())
  mesh = jax.sharding.Mesh(devices, ("walkers",))
  batched = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("walkers"))
  replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

  def place(params, state: RolloutState):
    B = state.walkers.fallen.shape[0]
    if B % len(devices):
      raise ValueError(
        f"state: the number of walkers ({B}) must be a multiple of the number of "
        f"devices ({len(devices)})"
      )
    for leaf in jax.tree_util.tree_leaves(params):
      if np.ndim(leaf) == 0 or np.shape(leaf)[0] != B:
        raise ValueError(
          f"params: every leaf needs a leading walker axis of {B}, got {np.shape(leaf)}"
        )
    params = jax.device_put(params, batched)
    state = RolloutState(
      jax.device_put(state.walkers, batched), jax.device_put(state.step, replicated)
    )
    return params, state

  def chunk_recording(params, state: RolloutState):
    state, (vals, t, alive, extra) = jitted(*place(params, state))
    return state, Recording(vals, t, alive, names, extra if prosthesis_record is not None else None)

  return Rollout(chunk_recording, jitted, place, mx, slay, config, model_config, names)


def init_state(
  rollout: Rollout,
  mj_model: mujoco.MjModel,
  qpos,
  qvel,
  human_state,
  prosthesis_state,
  act=None,
  theta_ref: float | None = None,
) -> RolloutState:
  """Initial batched state (walkers at time 0, step counter 0).

  Args:
    rollout: from :func:`make_rollout`.
    mj_model: the compiled model.
    qpos: ``(B, nq)`` or ``(nq,)`` (broadcast to ``B``, taken from the controller states).
    qvel: ``(B, nv)`` or ``(nv,)``.
    human_state, prosthesis_state: pytrees with a leading walker axis ``B``.
    act: initial muscle activations ``(B, na)`` or ``(na,)`` (default zeros).
    theta_ref: initial prosthesis offset (default the middle of the bounds); the prosthesis
      controller overrides it at its first tick (step 0).

  Raises:
    ValueError: on shape mismatches or non-finite initial values.
  """
  leaves = jax.tree_util.tree_leaves((human_state, prosthesis_state))
  qpos = np.asarray(qpos, float)
  qvel = np.asarray(qvel, float)
  B = (
    qpos.shape[0]
    if qpos.ndim == 2
    else (np.shape(leaves[0])[0] if leaves and np.ndim(leaves[0]) else 1)
  )
  qpos = np.broadcast_to(qpos, (B, mj_model.nq)) if qpos.ndim == 1 else qpos
  qvel = np.broadcast_to(qvel, (B, mj_model.nv)) if qvel.ndim == 1 else qvel
  if qpos.shape != (B, mj_model.nq):
    raise ValueError(f"qpos: expected shape ({B}, {mj_model.nq}), got {qpos.shape}")
  if qvel.shape != (B, mj_model.nv):
    raise ValueError(f"qvel: expected shape ({B}, {mj_model.nv}), got {qvel.shape}")
  for leaf in leaves:
    if np.ndim(leaf) == 0 or np.shape(leaf)[0] != B:
      raise ValueError(
        f"human_state, prosthesis_state: every leaf needs a leading walker axis of "
        f"{B}, got a leaf of shape {np.shape(leaf)}"
      )
  act = (
    np.zeros((B, mj_model.na))
    if act is None
    else np.broadcast_to(np.asarray(act, float), (B, mj_model.na))
  )
  if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel)) and np.all(np.isfinite(act))):
    raise ValueError("qpos, qvel, act: must be finite")
  ctrl = np.zeros((B, mj_model.nu))
  pa = rollout.slay.base.prosthesis_actuator
  if pa >= 0:
    lo, hi = rollout.model_config.offset_bounds
    ref = 0.5 * (lo + hi) if theta_ref is None else float(theta_ref)
    if not lo <= ref <= hi:
      raise ValueError(
        f"theta_ref: must lie in offset_bounds {rollout.model_config.offset_bounds}, got {ref}"
      )
    ctrl[:, pa] = ref
  d0 = mjx.make_data(rollout.model, impl="jax")
  # With jax_enable_x64 mjx.forward returns some int fields as int64 where make_data has int32;
  # cast to forward's output types so the scan carry keeps one type.
  shapes = jax.eval_shape(lambda d: mjx.forward(rollout.model, d), d0)
  d0 = jax.tree_util.tree_map(lambda x, s: jnp.asarray(x, s.dtype), d0, shapes)
  dtype = d0.qpos.dtype
  data = jax.vmap(lambda q, v, a, c: d0.replace(qpos=q, qvel=v, act=a, ctrl=c))(
    jnp.asarray(qpos, dtype),
    jnp.asarray(qvel, dtype),
    jnp.asarray(act, dtype),
    jnp.asarray(ctrl, dtype),
  )
  walkers = WalkerRolloutState(
    data, human_state, prosthesis_state, jnp.zeros(B, bool), -jnp.ones(B, dtype)
  )
  return RolloutState(walkers, jnp.zeros((), jnp.int32))


def run(
  rollout: Rollout,
  params,
  state: RolloutState,
  n_steps: int,
  progress: bool = True,
  chunk_seconds: list | None = None,
):
  """Advance ``state`` by at least ``n_steps`` physics steps, in whole chunks, on the host.

  Args:
    rollout: from :func:`make_rollout`.
    params: human-controller parameters, leading walker axis.
    state: from :func:`init_state` or a previous :func:`run`.
    n_steps: physics steps (rounded up to a multiple of ``chunk_steps``).
    progress: print one line per chunk (to stderr).
    chunk_seconds: if a list, the wall seconds of each chunk are appended to it (the first
      includes compilation).

  Returns:
    ``(state, Recording)`` with NumPy arrays concatenated over chunks.
  """
  if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
    raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
  n_chunks = math.ceil(n_steps / rollout.config.chunk_steps)
  vals, ts, alive, extra = [], [], [], []
  t0 = _time.perf_counter()
  for k in range(n_chunks):
    t_chunk = _time.perf_counter()
    state, rec = rollout.chunk(params, state)
    vals.append(np.asarray(rec.values))
    ts.append(np.asarray(rec.time))
    alive.append(np.asarray(rec.alive))
    if rec.extra is not None:
      extra.append(np.asarray(rec.extra))
    if chunk_seconds is not None:
      chunk_seconds.append(_time.perf_counter() - t_chunk)
    if progress:
      el = _time.perf_counter() - t0
      n_alive = int(np.sum(~np.asarray(state.walkers.fallen)))
      print(
        f"[rollout] chunk {k + 1}/{n_chunks}  t={float(ts[-1][-1]):.2f}s  "
        f"alive {n_alive}/{alive[-1].shape[1]}  wall {el:.1f}s",
        file=sys.stderr,
        flush=True,
      )
  rec = Recording(
    np.concatenate(vals),
    np.concatenate(ts),
    np.concatenate(alive),
    rollout.channel_names,
    np.concatenate(extra) if extra else None,
  )
  return state, rec


# ------------------------------------------------------------------------------------------
# stand-in controllers (tests, benchmarks)


def constant_human(params, human_state, inputs: StepInput):
  """A stand-in human: excitations ``params`` (one per muscle), state unchanged."""
  return human_state, params


def constant_prosthesis(ctrl_state, inputs: StepInput):
  """A passive prosthesis: the offset is the controller state (a scalar), unchanged."""
  return ctrl_state, ctrl_state


# ------------------------------------------------------------------------------------------
# plain MuJoCo reference


def rollout_mujoco(
  mj_model: mujoco.MjModel,
  model_config: ModelConfig,
  qpos,
  qvel,
  n_steps: int,
  human_step: HumanStep | None = None,
  params=None,
  human_state=None,
  prosthesis_step: ProsthesisStep | None = None,
  prosthesis_state=None,
  config: RolloutConfig = RolloutConfig(),
  act=None,
  theta_ref: float | None = None,
  record: bool = True,
):
  """One walker in plain MuJoCo with the same step scheme as the MJX rollout (reference).

  The controllers are called with ``StepInput(data=None, observed=obs)`` (NumPy observed
  channels; they get no ``mjx.Data``). Without ``human_step`` the excitations stay zero.

  Returns:
    ``(mjdata, values (T, C), time (T,), fall_time)``; ``fall_time`` is -1 if no fall. The
    walker's state is left at the last finite state before a fall, and stepping stops there.
  """
  slay = _sensors.sensor_layout(mj_model, model_config)
  names = slay.channel_names if config.channels is None else config.channels
  idx = _sensors.channel_index(slay, names)
  lay = slay.base
  d = mujoco.MjData(mj_model)
  d.qpos[:] = qpos
  d.qvel[:] = qvel
  if act is not None:
    d.act[:] = act
  pa = lay.prosthesis_actuator
  lo, hi = model_config.offset_bounds
  if pa >= 0:
    d.ctrl[pa] = 0.5 * (lo + hi) if theta_ref is None else theta_ref
  muscle_ctrl = np.array(lay.muscle_ctrl)
  vals, ts = [], []
  fall_time = -1.0
  integ = int(mj_model.opt.integrator)
  for step in range(n_steps):
    mujoco.mj_forward(mj_model, d)
    need_obs = (human_step is not None and step % config.human_every == 0) or (
      prosthesis_step is not None and pa >= 0 and step % config.prosthesis_every == 0
    )
    if need_obs or (record and step % config.record_every == 0):
      x = _sensors.inputs_from_mujoco(mj_model, d, slay)
      obs = np.asarray(_sensors._compute_observed_jit(x, slay))
    if human_step is not None and step % config.human_every == 0:
      human_state, exc = human_step(params, human_state, StepInput(None, obs))
      d.ctrl[muscle_ctrl] = np.clip(np.asarray(exc), 0.0, 1.0)
    if prosthesis_step is not None and pa >= 0 and step % config.prosthesis_every == 0:
      prosthesis_state, ref = prosthesis_step(prosthesis_state, StepInput(None, obs))
      d.ctrl[pa] = float(np.clip(ref, lo, hi))
    if record and step % config.record_every == 0:
      x = x._replace(ctrl=np.array(d.ctrl))  # as in MJX: the command just issued
      vals.append(np.asarray(_sensors._compute_jit(x, slay))[idx])
      ts.append(d.time)
    saved = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.time)
    if integ == int(mujoco.mjtIntegrator.mjINT_EULER):
      mujoco.mj_Euler(mj_model, d)
    else:
      mujoco.mj_implicit(mj_model, d)
    bad = not (np.all(np.isfinite(d.qpos)) and np.all(np.abs(d.qvel) < config.max_qvel))
    if config.max_pitch is not None and abs(d.qpos[lay.root_pitch_qpos]) > config.max_pitch:
      bad = True
    if bad or d.qpos[lay.root_z_qpos] < config.fall_height:
      d.qpos[:], d.qvel[:], d.act[:], d.time = saved
      fall_time = saved[3] + float(mj_model.opt.timestep)
      break
  values = np.array(vals).reshape(len(vals), len(idx))
  return d, values, np.array(ts), fall_time


class TrackedMotion(NamedTuple):
  """Samples of :func:`tracked_motion_mujoco` (one per physics step, NumPy).

  Attributes:
    time: ``(T,)``; values: ``(T, C)`` all sensor channels; channel_names.
    xipos: ``(T, nbody, 3)`` body COM positions; ximat: ``(T, nbody, 3, 3)`` inertial frames.
    xanchor: ``(T, njnt, 3)`` joint anchors.
    sphere_force: ``(T, 4, 3)`` world force on each contact sphere (heel_r, toe_r, heel_l, toe_l).
    sphere_point: ``(T, 4, 3)`` their contact points; in_contact: ``(T, 4)`` bool, the
      simulator's own contact state (the sphere penetrates the floor, ``dist < 0``).
  """

  time: np.ndarray
  values: np.ndarray
  channel_names: tuple[str, ...]
  xipos: np.ndarray
  ximat: np.ndarray
  xanchor: np.ndarray
  sphere_force: np.ndarray
  sphere_point: np.ndarray
  in_contact: np.ndarray


def march_targets(t, period: float = 1.2, start: float = 0.3, hip: float = 0.6, knee: float = 1.0):
  """Joint targets of marching in place: each leg in turn lifts (hip flexion ``hip`` rad, knee
  flexion ``knee`` rad, ``sin^2`` bumps over 40 % of the period), after ``start`` s of standing.

  Returns:
    ``{joint name: angle}`` for hips and knees of both sides.
  """
  out = {}
  tau = (t - start) / period
  for side, shift in (("r", 0.0), ("l", 0.5)):
    u = (tau - shift) % 1.0
    bump = np.where((tau >= shift) & (u < 0.4), np.sin(np.pi * u / 0.4) ** 2, 0.0)
    out[f"hip_flexion_{side}"] = hip * bump
    out[f"knee_angle_{side}"] = -knee * bump
  return out


def tracked_motion_mujoco(
  mj_model: mujoco.MjModel,
  model_config: ModelConfig,
  duration: float,
  targets: Callable[[float], dict] = march_targets,
  gains: dict | None = None,
) -> TrackedMotion:
  """A stand-in human for tests: joint torques track prescribed joint angles (plain MuJoCo).

  Hips, knees and anatomical ankles / mtp joints get PD torques (``qfrc_applied``) toward
  ``targets(t)`` (joints not named there: their initial angle); the prosthetic ankle is left to
  its spring (offset at mid-bounds); the muscles stay unexcited; and the root pitch is held
  upright by an external PD torque on the pelvis (a pure moment, so it adds no force to any leg
  and does not bias the knee forces). Ground contact is the model's own. With
  :func:`march_targets` this gives alternating single-leg stance with heel strikes and toe offs.

  Args:
    mj_model, model_config: the walker.
    duration: seconds to simulate.
    targets: ``t -> {joint name: angle}``.
    gains: ``{"hip": (kp, kv), "knee": ..., "ankle": ..., "mtp": ..., "pitch": ...}`` overrides.
  """
  g = {
    "hip": (1500.0, 40.0),
    "knee": (1000.0, 20.0),
    "ankle": (300.0, 1.0),
    "mtp": (2.0, 0.02),
    "pitch": (3000.0, 300.0),
  }
  g.update(gains or {})
  slay = _sensors.sensor_layout(mj_model, model_config)
  lay = slay.base
  q0, v0 = initial_state_for(mj_model, model_config)
  d = mujoco.MjData(mj_model)
  d.qpos[:], d.qvel[:] = q0, v0
  pa = lay.prosthesis_actuator
  if pa >= 0:
    d.ctrl[pa] = 0.5 * sum(model_config.offset_bounds)
  held = []  # (qpos adr, dof adr, kp, kv, joint name)
  for s in range(2):
    for key, qa, da, jn in (
      ("hip", lay.hip_qpos, lay.hip_dof, "hip_flexion"),
      ("knee", lay.knee_qpos, lay.knee_dof, "knee_angle"),
      ("ankle", lay.ankle_qpos, lay.ankle_dof, "ankle_angle"),
      ("mtp", lay.mtp_qpos, lay.mtp_dof, "mtp_angle"),
    ):
      if qa[s] < 0 or (key == "ankle" and s == lay.prosthesis_side):
        continue
      held.append((qa[s], da[s], *g[key], f"{jn}_{'rl'[s]}"))
  n = int(round(duration / mj_model.opt.timestep))
  T: dict[str, list[Any]] = {
    k: [] for k in ("time", "values", "xipos", "ximat", "xanchor", "sf", "sp", "con")
  }
  for _ in range(n):
    tg = targets(d.time)
    d.qfrc_applied[:] = 0.0
    for q_adr, v_adr, kp, kv, name in held:
      ref = float(tg.get(name, q0[q_adr]))
      d.qfrc_applied[v_adr] = -kp * (d.qpos[q_adr] - ref) - kv * d.qvel[v_adr]
    kp, kv = g["pitch"]
    d.qfrc_applied[lay.root_pitch_dof] = (
      -kp * d.qpos[lay.root_pitch_qpos] - kv * d.qvel[lay.root_pitch_dof]
    )
    mujoco.mj_forward(mj_model, d)
    x = _sensors.inputs_from_mujoco(mj_model, d, slay)
    T["time"].append(d.time)
    T["values"].append(np.asarray(_sensors._compute_jit(x, slay)))
    T["xipos"].append(d.xipos.copy())
    T["ximat"].append(d.ximat.reshape(-1, 3, 3).copy())
    T["xanchor"].append(d.xanchor.copy())
    T["sf"].append(np.asarray(x.sphere_force))
    T["sp"].append(np.asarray(x.sphere_point))
    con = np.zeros(4, bool)
    for c in range(d.ncon):
      for k, gid in enumerate(slay.spheres):
        if gid in (d.contact[c].geom[0], d.contact[c].geom[1]) and d.contact[c].dist < 0:
          con[k] = True
    T["con"].append(con)
    mujoco.mj_Euler(mj_model, d)
  a = {k: np.array(v) for k, v in T.items()}
  return TrackedMotion(
    a["time"],
    a["values"],
    slay.channel_names,
    a["xipos"],
    a["ximat"],
    a["xanchor"],
    a["sf"],
    a["sp"],
    a["con"],
  )


def initial_state_for(mj_model, model_config):
  """``model.initial_state`` (standing, feet on the floor) for ``mj_model``."""
  from mpipjax.sim.model import initial_state

  return initial_state(mj_model, model_config)
