"""One walker's control step, the one rollout config and the one fall criterion.

Both engines (:mod:`mpipjax.sim.engines`: plain MuJoCo in threads, and MJX) run the same loop, one
walker control step (``control_dt``, 10 ms) at a time::

    offset           = prosthesis(t, strike, observed)      # the prosthesis' command
    wstate, ctrl, e  = walker_step(params, wstate, sensordata, offset)   # reflexes -> ctrl
    physics          = control_dt / timestep physics steps with ctrl held
    fallen          |= fell(qpos, qvel, act)                # the one fall criterion
    strike           = heel_strike(sensordata, ...)         # the spring side's heel strike

:func:`walker_step` is pure and written for one walker; each engine ``vmap``s it once. The walker
senses ``sensordata`` of the last physics step (one physics step old, as any reading of MuJoCo
data after a step), and its excitations act from the next physics step on.

With ``RolloutConfig.noise`` on (:class:`~mpipjax.sim.walker.WalkerNoise`: motor and sensory
noise), the walker state is the pair ``(WalkerState, NoiseState)``: the noise is drawn by
``jax.random`` inside the step from a key per walker (``fold_in(PRNGKey(seed), index)``), so both
engines draw the same noise for the same walker index and seed, and every controller evaluated
on the same walkers meets the same noise (common random numbers). Off (the default), the step is
exactly the noiseless one.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax.sim import walker as walker_lib
from mpipjax.sim import walker_frontal
from mpipjax.sim import world as world_lib
from mpipjax.sim.world import World, walker_sensors

__all__ = [
  "RolloutConfig",
  "RolloutResult",
  "Starts",
  "check_states",
  "constant_offsets",
  "control_substeps",
  "fell",
  "heel_strike",
  "noise_keys",
  "walker_config",
  "walker_init",
  "walker_step",
]

# A heel strike needs this long since the last one (s): load chatter at contact is ignored.
MIN_STRIKE_INTERVAL = 0.3


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  """What a rollout runs and when a walker has fallen (static: changing one recompiles).

  Attributes:
    duration: simulated seconds.
    control_dt: the walker's control period (s), a multiple of the physics step.
    delayed: the walker's neural delays (``walker.WalkerConfig.delayed``).
    noise: the walker's motor and sensory noise (``walker.WalkerNoise``; default none).
    min_pelvis_height: a walker whose pelvis drops below this (m) has fallen (standing: ~0.92).
    max_pitch: a walker whose pelvis pitch exceeds this (rad) in magnitude has fallen (the 3D
      model: whose pelvis tilts more than this from vertical, in any direction).
    max_qvel: a walker any of whose joint speeds exceeds this (rad/s or m/s) has diverged and is
      treated as fallen (explicit integration blow-ups stay finite for a few steps).
    frontal_assist: the 3D model only: a PD torque on the pelvis's roll and yaw (N·m/rad,
      damping 0.1 s of it) that holds the frontal plane while a 3D walker is tuned by
      continuation (released to 0 over the stages); 0 (the default) for every evaluation.
  """

  duration: float = 10.0
  control_dt: float = 0.01
  delayed: bool = False
  noise: walker_lib.WalkerNoise = walker_lib.WalkerNoise()
  min_pelvis_height: float = 0.6
  max_pitch: float = 1.0
  max_qvel: float = 500.0
  frontal_assist: float = 0.0

  def __post_init__(self):
    fa = self.frontal_assist
    if not (isinstance(fa, (int, float, np.number)) and math.isfinite(fa) and fa >= 0):
      raise ValueError(f"RolloutConfig.frontal_assist: must be a finite number >= 0, got {fa!r}")
    for name in ("duration", "control_dt", "min_pelvis_height", "max_pitch", "max_qvel"):
      v = getattr(self, name)
      if not (isinstance(v, (int, float, np.number)) and math.isfinite(v) and v > 0):
        raise ValueError(f"RolloutConfig.{name}: must be a finite number > 0, got {v!r}")
    if not isinstance(self.noise, walker_lib.WalkerNoise):
      raise ValueError(
        f"RolloutConfig.noise: expected a walker.WalkerNoise, got {type(self.noise).__name__}"
      )
    if self.duration < self.control_dt:
      raise ValueError(
        f"RolloutConfig.duration: must be at least control_dt ({self.control_dt}), "
        f"got {self.duration!r}"
      )

  @property
  def steps(self) -> int:
    """Control steps in ``duration``."""
    return int(round(self.duration / self.control_dt))


class RolloutResult(NamedTuple):
  """What a rollout of ``n`` walkers returns (NumPy).

  Attributes:
    time_alive: ``(n,)`` s walked before a fall (``duration`` if none).
    distance: ``(n,)`` pelvis distance (m).
    fell: ``(n,)`` bool.
    effort: ``(n,)`` mean squared excitation per control step alive.
    strikes: ``(n,)`` spring-side (or right) heel strikes.
    strike_times: per walker, the list of their times (s).
    log: with ``log=True`` (MuJoCo engine): per control step ``sensordata``, ``ctrl``, ``qpos``
      and the full physics ``state``, each ``(n, T, ...)``.
    commands: ``(n, T)`` the prosthesis offset commanded at each control step (rad).
    records: ``(n, T, P)`` a ``ControlledProsthesis.record`` of its state at each control step.
    channels: with ``channels=True``: ``(n, T, C)`` every channel of :mod:`mpipjax.sim.sensors`
      of the state after each control step.
    channel_names: their names.
    chunk_s: wall seconds of each jitted chunk (MJX engine; the first includes compilation).
  """

  time_alive: np.ndarray
  distance: np.ndarray
  fell: np.ndarray
  effort: np.ndarray
  strikes: np.ndarray
  strike_times: list
  log: dict | None = None
  commands: np.ndarray | None = None
  records: np.ndarray | None = None
  channels: np.ndarray | None = None
  channel_names: tuple[str, ...] = ()
  chunk_s: tuple[float, ...] = ()


class Starts(NamedTuple):
  """What both engines read off the start states (after ``mj_forward``), one row per walker."""

  qpos: np.ndarray
  qvel: np.ndarray
  act: np.ndarray
  time: np.ndarray
  sensordata: np.ndarray


_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


def check_states(states: np.ndarray, model: mujoco.MjModel) -> int:
  """The number of walkers in ``states``, which must be finite full-physics states (n, nstate)."""
  size = mujoco.mj_stateSize(model, _FULL)
  if states.ndim != 2 or states.shape[1] != size:
    raise ValueError(f"states: expected (n, {size}) full-physics states, got {states.shape}")
  if not np.all(np.isfinite(states)):
    raise ValueError("states: must be finite")
  return states.shape[0]


def read_starts(world: World, states: np.ndarray) -> Starts:
  """``mj_forward`` of every start state on a fresh ``MjData`` (so that the readings do not
  depend on an earlier run): the physics and the walker sensors each engine starts from."""
  m = world.model
  d = mujoco.MjData(m)
  rows = []
  for st in states:
    mujoco.mj_setState(m, d, st, _FULL)
    mujoco.mj_forward(m, d)
    rows.append((d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.time, d.sensordata.copy()))
  return Starts(*(np.array(col) for col in zip(*rows)))


def walker_params32(params: walker_lib.WalkerParams) -> walker_lib.WalkerParams:
  """The walker's parameters as the engines run them (float32 JAX arrays)."""
  return walker_lib.WalkerParams(
    jnp.asarray(params.reflex, jnp.float32), jnp.asarray(params.init, jnp.float32)
  )


def constant_offsets(prosthesis, n: int) -> np.ndarray:
  """``prosthesis`` as a constant offset per walker (n,), or ``ValueError``."""
  if hasattr(prosthesis, "reset") or callable(prosthesis):
    raise ValueError(
      "prosthesis: expected None, constant offsets (n,), a StrideOffsetPolicy or a "
      f"ControlledProsthesis, got {type(prosthesis).__name__}"
    )
  try:
    const = np.broadcast_to(np.asarray(prosthesis, np.float64), (n,))
  except (ValueError, TypeError):
    raise ValueError(
      f"prosthesis: constant offsets must broadcast to ({n},), got shape {np.shape(prosthesis)}"
    ) from None
  if not np.all(np.isfinite(const)):
    raise ValueError("prosthesis: constant offsets must be finite")
  return const


def control_substeps(world: World, rc: RolloutConfig) -> int:
  """Physics steps per control step; ``rc.control_dt`` must be a whole number of them."""
  dt = float(world.model.opt.timestep)
  nsub = rc.control_dt / dt
  if abs(nsub - round(nsub)) > 1e-6 or round(nsub) < 1:
    raise ValueError(
      f"rollout_config.control_dt: must be a multiple of the physics step {dt}, got {rc.control_dt}"
    )
  return int(round(nsub))


def walker_config(world: World, rc: RolloutConfig) -> walker_lib.WalkerConfig:
  """The reflex walker's static configuration in ``world`` under ``rc``."""
  mc = world.model_config
  return walker_lib.WalkerConfig(
    control_dt=rc.control_dt,
    delayed=rc.delayed,
    prosthesis_side=mc.prosthesis_side if mc.amputee else None,
  )


def noise_keys(rc: RolloutConfig, n: int, index=None) -> np.ndarray:
  """The walkers' noise keys (n, 2) uint32: walker ``j`` draws as walker ``index[j]`` (default
  ``j``); copies of a population that pass the same indices meet the same noise."""
  index = np.arange(n) if index is None else np.asarray(index).reshape(-1)
  if index.shape != (n,) or not np.issubdtype(index.dtype, np.integer) or np.any(index < 0):
    raise ValueError(f"noise_index: expected ({n},) non-negative integers, got {index!r}")
  return walker_lib.noise_keys(rc.noise.seed, index)


def walker_init(world: World, wc: walker_lib.WalkerConfig, noise=walker_lib.WalkerNoise()):
  """``(params, sensordata, noise key) -> walker state`` for one walker: the reflex state, and
  with ``noise`` on the pair (reflex state, ``walker.NoiseState``); off, the key is unused."""
  idx = world.sensors

  def init(params, sd, key):
    sagittal = walker_lib.WalkerParams(params.reflex[..., : walker_lib.N_REFLEX], params.init)
    ws = walker_lib.init_state(sagittal, walker_sensors(sd, idx), wc)
    return (ws, walker_lib.noise_init(key)) if noise.on else ws

  return init


def walker_step(
  world: World,
  wc: walker_lib.WalkerConfig,
  noise=walker_lib.WalkerNoise(),
  assist_gain: float = 0.0,
):
  """One control step of one walker, ``(params, state, sensordata, offset) -> (state, ctrl,
  mean squared excitation)``: the reflex step, its excitations scattered into ``ctrl`` (float32,
  undriven actuators 0) and the spring offset set. The new state keeps the old one's dtypes.

  With ``noise`` on, the walker senses ``sensordata`` plus the sensory noise and its excitations
  carry the motor noise (``walker.noisy_sensors``, ``walker.noisy_excitation``; the effort is
  that of the noisy excitations); then the noise processes advance one control step.

  The 3D model (``world.frontal_map``): the walker's reflex multipliers are ``(2, 51 + 9)``, the
  sagittal set and the frontal layer's (:mod:`mpipjax.sim.walker_frontal`), which drives the
  hip abductors and adductors; ``assist_gain`` (``RolloutConfig.frontal_assist``) > 0 adds the
  frontal assist's torques on the pelvis's roll and yaw."""
  idx, nu = world.sensors, world.model.nu
  mm = jnp.asarray(np.where(world.muscle_map >= 0, world.muscle_map, nu))
  spring = world.spring_actuator
  present = world_lib.sensors_present(idx)
  decay = noise.decay(wc.control_dt)
  frontal = world.frontal_map is not None  # the 3D walker: + the frontal layer (and assist)
  if frontal and wc.delayed:
    raise ValueError("rollout_config.delayed: the 3D walker's frontal layer has no delays yet")
  fm = jnp.asarray(world.frontal_map) if frontal else None
  assist, rc_assist = world.assist_actuators, float(assist_gain)

  width = walker_lib.N_REFLEX + (walker_lib.N_FRONTAL_3D if frontal else 0)

  def step(params, wstate, sd, offset):
    if params.reflex.shape[-1] != width:  # static: raised when the step is traced
      raise ValueError(
        f"params.reflex: this {'3D' if frontal else 'planar'} world's walker takes {width} "
        f"multipliers per leg, got {params.reflex.shape[-1]}"
      )
    sensors = walker_sensors(sd, idx)
    sagittal = walker_lib.WalkerParams(params.reflex[..., : walker_lib.N_REFLEX], params.init)
    if noise.on:
      ws, ns = wstate
      sensors = walker_lib.noisy_sensors(sensors, noise, ns, present)
      new, exc, phases = walker_lib.step_with_phases(sagittal, ws, sensors, wc)
      exc = walker_lib.noisy_excitation(exc, noise, ns)
      new = (new, walker_lib.noise_advance(ns, decay))
    else:
      new, exc, phases = walker_lib.step_with_phases(sagittal, wstate, sensors, wc)
    new = jax.tree_util.tree_map(lambda a, b: a.astype(b.dtype), new, wstate)
    ctrl = jnp.zeros((nu + 1,), jnp.float32).at[mm.reshape(-1)].set(exc.reshape(-1))[:nu]
    if spring >= 0:
      ctrl = ctrl.at[spring].set(offset)
    effort = jnp.mean(exc**2)
    if frontal:
      fs = world_lib.frontal_sensors(sd, idx)
      fexc = walker_frontal.excitation(params.reflex[..., walker_lib.N_REFLEX :], fs, phases)
      ctrl = ctrl.at[fm.reshape(-1)].set(fexc.reshape(-1))
      effort = (jnp.sum(exc**2) + jnp.sum(fexc**2)) / (exc.size + fexc.size)
      if rc_assist:
        roll_t, yaw_t = world_lib.assist_torques(sd, idx, rc_assist)
        ctrl = ctrl.at[assist[0]].set(roll_t).at[assist[1]].set(yaw_t)
    return new, ctrl, effort

  return step


def fell(qpos, qvel, act, world: World, rc: RolloutConfig, xp=jnp):
  """The fall criterion, ``(..., nq), (..., nv), (..., na) -> (...,)`` bool: a non-finite state,
  the pelvis below ``min_pelvis_height``, pitched beyond ``max_pitch`` (the 3D model: tilted
  beyond it from vertical in any direction; its heading is free) or a joint faster than
  ``max_qvel`` (NaN fails every comparison, so it counts as fallen)."""
  lay = world.layout
  finite = (
    xp.all(xp.isfinite(qpos), axis=-1)
    & xp.all(xp.isfinite(qvel), axis=-1)
    & xp.all(xp.isfinite(act), axis=-1)
  )
  if lay.root_pitch_qpos >= 0:
    upright = xp.abs(qpos[..., lay.root_pitch_qpos]) <= rc.max_pitch
  else:  # the 3D model: the tilt of the root's upright axis from vertical (any direction;
    # turning is not falling)
    a = world.model.jnt_qposadr[0] + 3
    q = qpos[..., a : a + 4]
    up = world_lib.root_up_axis(world.model)  # the root body's axis that is vertical at qpos0
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * xp.cross(u, xp.broadcast_to(xp.asarray(up, q.dtype), u.shape))
    up_z = up[2] + w[..., 0] * t[..., 2] + xp.cross(u, t)[..., 2]
    upright = up_z >= math.cos(rc.max_pitch)
  ok = (
    finite
    & (qpos[..., lay.root_z_qpos] >= rc.min_pelvis_height)
    & upright
    & xp.all(xp.abs(qvel) < rc.max_qvel, axis=-1)
  )
  return ~ok


def strike_leg(world: World) -> int:
  """The leg whose heel strikes are counted: the spring's side, else the right leg."""
  return world.spring_side if world.spring_side >= 0 else 0


def heel_strike(sd, prev_contact, last_strike, t_next, alive, world: World, xp=jnp):
  """The counted leg's heel strike at the end of a control step (ending at ``t_next``).

  The foot loads (heel + toe touch above ``walker.CONTACT_LOAD`` body weights) after being
  unloaded, at least ``MIN_STRIKE_INTERVAL`` s after the last strike. Returns ``(strike,
  contact)``; the caller keeps ``contact`` as the next ``prev_contact``.
  """
  idx, leg = world.sensors, strike_leg(world)
  load = (sd[..., idx.heel[leg]] + sd[..., idx.toe[leg]]) / idx.total_weight
  contact = load > walker_lib.CONTACT_LOAD
  strike = contact & ~prev_contact & alive & (t_next - last_strike >= MIN_STRIKE_INTERVAL)
  return strike, contact
