"""The walker's tuning world: sensors for the reflex walker, the intact-to-amputee continuation
model, and batched closed-loop rollouts in plain MuJoCo (many ``MjData`` stepped in threads by
``mujoco.rollout``, the JAX reflex step vmapped over walkers once per control step).

Continuation (``continuation_model``): the *intact* model with, on the prosthesis side, the ankle
muscles' force scaled by ``1 - a``, a position-actuator ankle spring ``a k`` (damping ``a b``)
whose ctrl is the offset ``theta_ref``, and the shank / foot masses blended towards the
prosthesis' by ``a``. ``a = 0`` is the intact walker, ``a = 1`` has no ankle muscles on that side
and prosthetic masses; the last stage moves to ``model.build_model(variant="amputee")``.

Walker sensors are MuJoCo sensors added to the spec (``add_walker_sensors``): joint positions and
velocities, the centre of mass position and velocity of the talus / prosthetic foot, muscle forces, and
heel/toe touch sensors on sites around the contact spheres; last, the forces of the knee-crossing
muscles the walker does not feed back (``KNEE_MUSCLES``, for the tuning's knee-load cost). After
``mj_step`` they hold the values of the step's forward pass (one physics step old), as any reading
of ``data`` after a step does.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax.sim import model as model_lib
from mpipjax.sim import walker as walker_lib

GRAVITY = 9.81
# Muscle groups crossing the knee (the bone-on-bone estimate of ``sensors.py`` adds their pull).
KNEE_MUSCLES = ("HAM", "RF", "VAS", "BFSH", "GAS")


class SensorIndex(NamedTuple):
  """Addresses into ``sensordata`` of the walker sensors (``-1`` absent). Leg tuples are (r, l)."""

  root_x: int
  root_z: int
  root_pitch: int
  root_vx: int
  root_pitch_vel: int
  hip: tuple
  hip_vel: tuple
  knee: tuple
  knee_vel: tuple
  ankle: tuple
  ankle_vel: tuple
  mtp: tuple
  foot_x: tuple
  foot_vx: tuple
  heel: tuple
  toe: tuple
  heel_x: tuple
  muscle: tuple  # per leg, per FORCE_FEEDBACK muscle: (adr, F_max) or (-1, 1)
  total_weight: float
  knee_muscle: tuple = ()  # per leg, per KNEE_MUSCLES muscle: (adr, F_max) or (-1, 1)


def add_walker_sensors(spec: mujoco.MjSpec, config: model_lib.ModelConfig) -> None:
  """Add the reflex walker's sensors (named ``ws_*``) to a spec from ``model.build_spec``."""
  pros = config.prosthesis_side if config.amputee else None

  def sensor(name, stype, objtype, objname):
    s = spec.add_sensor()
    s.name = name
    s.type = stype
    s.objtype = objtype
    s.objname = objname

  S, O = mujoco.mjtSensor, mujoco.mjtObj
  for j in ("root_x", "root_z", "root_pitch"):
    sensor(f"ws_pos_{j}", S.mjSENS_JOINTPOS, O.mjOBJ_JOINT, j)
  for j in ("root_x", "root_pitch"):
    sensor(f"ws_vel_{j}", S.mjSENS_JOINTVEL, O.mjOBJ_JOINT, j)
  for side in model_lib.SIDES:
    for j in ("hip_flexion", "knee_angle", "ankle_angle"):
      sensor(f"ws_pos_{j}_{side}", S.mjSENS_JOINTPOS, O.mjOBJ_JOINT, f"{j}_{side}")
      sensor(f"ws_vel_{j}_{side}", S.mjSENS_JOINTVEL, O.mjOBJ_JOINT, f"{j}_{side}")
    if side != pros:
      sensor(f"ws_pos_mtp_angle_{side}", S.mjSENS_JOINTPOS, O.mjOBJ_JOINT, f"mtp_angle_{side}")
    foot = f"pros_foot_{side}" if side == pros else f"talus_{side}"
    sensor(f"ws_footpos_{side}", S.mjSENS_FRAMEPOS, O.mjOBJ_BODY, foot)
    sensor(f"ws_footvel_{side}", S.mjSENS_FRAMELINVEL, O.mjOBJ_BODY, foot)
    # Heel sphere position: the common landmark for step lengths (metrics only).
    sensor(f"ws_heelpos_{side}", S.mjSENS_FRAMEPOS, O.mjOBJ_GEOM, f"heel_{side}")
    for part in ("heel", "toe"):
      g = spec.geom(f"{part}_{side}")
      site = g.parent.add_site()
      site.name = f"ws_site_{part}_{side}"
      site.pos = list(g.pos)
      site.size = [1.5 * config.contact_radius, 0, 0]
      site.group = 5
      sensor(f"ws_touch_{part}_{side}", S.mjSENS_TOUCH, O.mjOBJ_SITE, site.name)
    for m in walker_lib.FORCE_FEEDBACK:
      name = f"{walker_lib.MYOLEG_MUSCLES[m]}_{side}"
      if any(a.name == name for a in spec.actuators):
        sensor(f"ws_frc_{name}", S.mjSENS_ACTUATORFRC, O.mjOBJ_ACTUATOR, name)
  # After every sensor above, so that their addresses do not depend on these.
  for side in model_lib.SIDES:
    for m in KNEE_MUSCLES:
      name = f"{walker_lib.MYOLEG_MUSCLES[m]}_{side}"
      if m not in walker_lib.FORCE_FEEDBACK and any(a.name == name for a in spec.actuators):
        sensor(f"ws_frc_{name}", S.mjSENS_ACTUATORFRC, O.mjOBJ_ACTUATOR, name)


def sensor_index(model: mujoco.MjModel) -> SensorIndex:
  """Addresses of the ``ws_*`` sensors in a compiled model."""

  def adr(name):
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
    return int(model.sensor_adr[i]) if i >= 0 else -1

  legs = lambda fmt: tuple(adr(fmt.format(s)) for s in model_lib.SIDES)

  def forces(muscles):
    out = []
    for side in model_lib.SIDES:
      row = []
      for m in muscles:
        name = f"{walker_lib.MYOLEG_MUSCLES[m]}_{side}"
        a = adr(f"ws_frc_{name}")
        fmax = 1.0
        if a >= 0:
          act = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
          fmax = float(model.actuator_gainprm[act, 2])
        row.append((a, fmax))
      out.append(tuple(row))
    return tuple(out)

  return SensorIndex(
    root_x=adr("ws_pos_root_x"),
    root_z=adr("ws_pos_root_z"),
    root_pitch=adr("ws_pos_root_pitch"),
    root_vx=adr("ws_vel_root_x"),
    root_pitch_vel=adr("ws_vel_root_pitch"),
    hip=legs("ws_pos_hip_flexion_{}"),
    hip_vel=legs("ws_vel_hip_flexion_{}"),
    knee=legs("ws_pos_knee_angle_{}"),
    knee_vel=legs("ws_vel_knee_angle_{}"),
    ankle=legs("ws_pos_ankle_angle_{}"),
    ankle_vel=legs("ws_vel_ankle_angle_{}"),
    mtp=legs("ws_pos_mtp_angle_{}"),
    foot_x=legs("ws_footpos_{}"),
    foot_vx=legs("ws_footvel_{}"),
    heel=legs("ws_touch_heel_{}"),
    toe=legs("ws_touch_toe_{}"),
    heel_x=legs("ws_heelpos_{}"),
    muscle=forces(walker_lib.FORCE_FEEDBACK),
    total_weight=float(np.sum(model.body_mass)) * GRAVITY,
    knee_muscle=forces(KNEE_MUSCLES),
  )


def walker_sensors(sd, idx: SensorIndex, xp=jnp) -> walker_lib.WalkerSensors:
  """``sensordata`` (..., nsensordata) -> batched ``WalkerSensors`` (leg axis second to last)."""
  sd = xp.asarray(sd)
  col = lambda a: sd[..., a] if a >= 0 else xp.zeros(sd.shape[:-1], sd.dtype)
  legs = lambda adrs: xp.stack([col(a) for a in adrs], axis=-1)
  load = (legs(idx.heel) + legs(idx.toe)) / idx.total_weight
  force = xp.stack(
    [xp.stack([-col(a) / fmax for a, fmax in idx.muscle[i]], axis=-1) for i in range(2)], axis=-2
  )
  return walker_lib.WalkerSensors(
    trunk_pitch=-col(idx.root_pitch),
    trunk_pitch_vel=-col(idx.root_pitch_vel),
    pelvis_x=col(idx.root_x),
    pelvis_vx=col(idx.root_vx),
    load=load,
    hip=legs(idx.hip),
    hip_vel=legs(idx.hip_vel),
    knee=legs(idx.knee),
    knee_vel=legs(idx.knee_vel),
    ankle=legs(idx.ankle),
    mtp=legs(idx.mtp),
    foot_x=legs(tuple(a if a < 0 else a for a in idx.foot_x)),
    foot_vx=legs(idx.foot_vx),
    muscle_force=force,
  )


def knee_muscle_load(sd, idx: SensorIndex, xp=np):
  """Summed tension of the knee-crossing muscles (``KNEE_MUSCLES``) per leg in body weights,
  (..., nsensordata) -> (..., 2): the muscle part of the knee's bone-on-bone load (its pull on
  the shank, before projection onto the contact direction)."""
  sd = xp.asarray(sd)
  zero = xp.zeros(sd.shape[:-1], sd.dtype)
  return xp.stack(
    [
      sum((-sd[..., a] if a >= 0 else zero) for a, _ in idx.knee_muscle[i]) / idx.total_weight
      for i in range(2)
    ],
    axis=-1,
  )


# ---- models -------------------------------------------------------------------------------
class TuningModel(NamedTuple):
  """A compiled model for tuning with its layouts."""

  model: mujoco.MjModel
  model_config: model_lib.ModelConfig
  layout: model_lib.ModelLayout
  sensors: SensorIndex
  muscle_map: np.ndarray  # (2, 11) actuator id per (leg, MUSCLES) or -1
  spring_actuator: int  # ankle spring (prosthesis or continuation) or -1
  spring_side: int  # leg index of that spring or -1


def _muscle_map(model: mujoco.MjModel) -> np.ndarray:
  out = -np.ones((2, len(walker_lib.MUSCLES)), np.int64)
  for i, side in enumerate(model_lib.SIDES):
    for j, m in enumerate(walker_lib.MUSCLES):
      out[i, j] = mujoco.mj_name2id(
        model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{walker_lib.MYOLEG_MUSCLES[m]}_{side}"
      )
  return out


def tuning_model(
  config: model_lib.ModelConfig, continuation_side: str | None = None
) -> TuningModel:
  """Build ``config``'s model with walker sensors; for the intact variant optionally add a
  continuation ankle spring (zero stiffness until ``set_continuation``) on ``continuation_side``."""
  if continuation_side is not None and (config.amputee or continuation_side not in model_lib.SIDES):
    raise ValueError(
      f"continuation_side: needs the intact variant and 'r'/'l', got {continuation_side!r} "
      f"with variant {config.variant!r}"
    )
  spec = model_lib.build_spec(config)
  if continuation_side is not None:
    act = spec.add_actuator()
    act.name = f"continuation_spring_{continuation_side}"
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.target = f"ankle_angle_{continuation_side}"
    act.set_to_position(kp=0.0, kv=0.0)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = list(config.offset_bounds)
  add_walker_sensors(spec, config)
  m = spec.compile()
  lay = model_lib.layout(m, config)
  if continuation_side is not None:
    spring = mujoco.mj_name2id(
      m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"continuation_spring_{continuation_side}"
    )
    side = model_lib.SIDES.index(continuation_side)
  else:
    spring, side = lay.prosthesis_actuator, lay.prosthesis_side
  return TuningModel(m, config, lay, sensor_index(m), _muscle_map(m), int(spring), int(side))


def set_continuation(tm: TuningModel, a: float, base: mujoco.MjModel | None = None) -> None:
  """Blend the continuation side from anatomical (a = 0) to prosthetic (a = 1), in place.

  Ankle muscles' force x (1 - a); spring kp = a k, kv = a b; shank mass and the foot's
  (talus + calcaneus + toes) mass blended linearly to the osim-rl prosthesis' (inertia scaled).
  ``base`` is an unmodified copy of the model (its masses and forces are the a = 0 values).
  """
  if not 0.0 <= a <= 1.0:
    raise ValueError(f"a: must be in [0, 1], got {a!r}")
  m, cfg = tm.model, tm.model_config
  base = base if base is not None else m
  side = model_lib.SIDES[tm.spring_side]
  for mus in walker_lib.ANKLE_MUSCLES:
    i = mujoco.mj_name2id(
      m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{walker_lib.MYOLEG_MUSCLES[mus]}_{side}"
    )
    if i >= 0:
      m.actuator_gainprm[i, 2] = base.actuator_gainprm[i, 2] * (1.0 - a) + 1e-6
      m.actuator_biasprm[i, 2] = base.actuator_biasprm[i, 2] * (1.0 - a) + 1e-6
  s = tm.spring_actuator
  k, b = cfg.ankle_stiffness * a, cfg.ankle_damping * a
  m.actuator_gainprm[s, 0] = k
  m.actuator_biasprm[s, 1] = -k
  m.actuator_biasprm[s, 2] = -b
  tib = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"tibia_{side}")
  foot = [
    mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{n}_{side}")
    for n in ("talus", "calcn", "toes")
  ]
  foot_mass = sum(base.body_mass[f] for f in foot)
  for bid, target in [(tib, cfg.prosthetic_shank_mass)] + [
    (f, cfg.prosthetic_foot_mass * base.body_mass[f] / foot_mass) for f in foot
  ]:
    scale = (1 - a) + a * target / base.body_mass[bid]
    m.body_mass[bid] = base.body_mass[bid] * scale
    m.body_inertia[bid] = base.body_inertia[bid] * scale


# ---- initial states -----------------------------------------------------------------------
def initial_states(
  tm: TuningModel,
  params: walker_lib.WalkerParams,
  rng: np.random.Generator | None,
  n: int,
  joint_sd: float = 0.0,
  speed_frac: float = 0.0,
):
  """``n`` physics states (mjSTATE_FULLPHYSICS) from the walker's initial-state multipliers,
  with joint angles perturbed by N(0, joint_sd) and pelvis speed by U(-speed_frac, speed_frac).

  ``params`` may be batched (leading axis n) or single.
  """
  m = tm.model
  init = np.asarray(params.init, np.float64)
  init = np.broadcast_to(init, (n, walker_lib.N_INIT))
  phys = np.asarray(walker_lib.init_values(init, np), np.float64)
  act0 = np.asarray(
    walker_lib.initial_activations(
      walker_lib.WalkerParams(np.asarray(params.reflex), init),
      walker_lib.WalkerConfig(
        prosthesis_side=tm.model_config.prosthesis_side if tm.model_config.amputee else None
      ),
      np,
    )
  )
  act0 = np.broadcast_to(act0, (n, 2, len(walker_lib.MUSCLES)))
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  states = np.zeros((n, mujoco.mj_stateSize(m, spec)))
  d = mujoco.MjData(m)
  names = (
    "hip_flexion_r",
    "hip_flexion_l",
    "knee_angle_r",
    "knee_angle_l",
    "ankle_angle_r",
    "ankle_angle_l",
  )
  for i in range(n):
    noise = rng.normal(0.0, joint_sd, 7) if (rng is not None and joint_sd > 0) else np.zeros(7)
    joints = {"root_pitch": -(phys[i, 0] + noise[0])}
    for k, name in enumerate(names):
      lo, hi = m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]
      joints[name] = float(np.clip(phys[i, 1 + k] + noise[1 + k], lo + 1e-3, hi - 1e-3))
    speed = phys[i, 7] * (
      1.0 + (rng.uniform(-speed_frac, speed_frac) if (rng is not None and speed_frac > 0) else 0.0)
    )
    qpos, qvel = model_lib.initial_state(m, tm.model_config, joints=joints, forward_speed=speed)
    mujoco.mj_resetData(m, d)
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    for leg in range(2):
      for j in range(len(walker_lib.MUSCLES)):
        a = tm.muscle_map[leg, j]
        if a >= 0:
          d.act[m.actuator_actadr[a]] = act0[i, leg, j]
    mujoco.mj_forward(m, d)
    mujoco.mj_getState(m, d, states[i], spec)
  return states


# ---- batched closed-loop rollouts -----------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  """duration (s), control period (s), fall thresholds, walker delay mode."""

  duration: float = 10.0
  control_dt: float = 0.01
  delayed: bool = False
  min_pelvis_height: float = 0.6
  max_pitch: float = 1.0


class RolloutResult(NamedTuple):
  """Per walker: time alive (s), pelvis distance (m), fell flag, mean squared excitation,
  number of prosthesis-side (or right) heel strikes, and optional logs."""

  time_alive: np.ndarray
  distance: np.ndarray
  fell: np.ndarray
  effort: np.ndarray
  strikes: np.ndarray
  strike_times: list
  log: dict | None


def _walker_init(tm: TuningModel, wc: walker_lib.WalkerConfig):
  """``(params, sensordata) -> walker state`` for one walker."""
  idx = tm.sensors
  return lambda params, sd: walker_lib.init_state(params, walker_sensors(sd, idx), wc)


def _walker_step(tm: TuningModel, wc: walker_lib.WalkerConfig):
  """One control step of one walker, ``(params, state, sensordata, offset) -> (state, ctrl,
  mean squared excitation)``: the reflex step, its excitations scattered into ``ctrl`` (float32,
  undriven actuators 0) and the spring offset set. The new state keeps the old one's dtypes."""
  idx, nu = tm.sensors, tm.model.nu
  mm = jnp.asarray(np.where(tm.muscle_map >= 0, tm.muscle_map, nu))
  spring = tm.spring_actuator

  def step(params, wstate, sd, offset):
    new, exc = walker_lib.step(params, wstate, walker_sensors(sd, idx), wc)
    new = jax.tree_util.tree_map(lambda a, b: a.astype(b.dtype), new, wstate)
    ctrl = jnp.zeros((nu + 1,), jnp.float32).at[mm.reshape(-1)].set(exc.reshape(-1))[:nu]
    if spring >= 0:
      ctrl = ctrl.at[spring].set(offset)
    return new, ctrl, jnp.mean(exc**2)

  return step


class BatchRunner:
  """Closed-loop rollouts of many walkers: plain MuJoCo in threads + the vmapped JAX walker."""

  def __init__(
    self,
    tm: TuningModel,
    rollout_config: RolloutConfig = RolloutConfig(),
    nthread: int | None = None,
  ):
    self.tm = tm
    self.rc = rollout_config
    nsub = rollout_config.control_dt / tm.model.opt.timestep
    if abs(nsub - round(nsub)) > 1e-6 or round(nsub) < 1:
      raise ValueError(
        f"rollout_config.control_dt: must be a multiple of the physics step "
        f"{tm.model.opt.timestep}, got {rollout_config.control_dt}"
      )
    self.nsub = int(round(nsub))
    self.nthread = nthread or max(1, (os.cpu_count() or 1))
    self.datas = [mujoco.MjData(tm.model) for _ in range(self.nthread)]
    self.wc = walker_lib.WalkerConfig(
      control_dt=rollout_config.control_dt,
      delayed=rollout_config.delayed,
      prosthesis_side=tm.model_config.prosthesis_side if tm.model_config.amputee else None,
    )
    self._init = jax.jit(jax.vmap(_walker_init(tm, self.wc)))
    self._step = jax.jit(jax.vmap(_walker_step(tm, self.wc)))
    self._rollout = None

  def run(
    self,
    params: walker_lib.WalkerParams,
    states: np.ndarray,
    offsets=None,
    log: bool = False,
    on_step=None,
  ) -> RolloutResult:
    """Roll out walkers from physics ``states`` (n, nstate) with batched ``params`` (leading n).

    offsets: None (0), constant spring offsets (n,) (rad), or a policy with ``reset(n)`` and
    ``__call__(t, strike) -> (n,)`` offsets, called every control step with the spring-side heel
    strikes of the last step (e.g. ``StrideOffsetPolicy``). ``log`` keeps per-step sensordata,
    ctrl and qpos (for demonstrations). ``on_step(t, sensordata, state, ctrl, alive)`` is called
    after every control step. Fallen walkers stop being stepped.
    """
    from mujoco import rollout as mj_rollout

    m = self.tm.model
    n = states.shape[0]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    sd0 = np.zeros((n, m.nsensordata))
    d = self.datas[0]
    for i in range(n):
      mujoco.mj_setState(m, d, states[i], spec)
      mujoco.mj_forward(m, d)
      sd0[i] = d.sensordata
    params = walker_lib.WalkerParams(
      jnp.asarray(params.reflex, jnp.float32), jnp.asarray(params.init, jnp.float32)
    )
    wstate = self._init(params, jnp.asarray(sd0, jnp.float32))
    policy = None
    if offsets is None:
      const = np.zeros(n)
    elif hasattr(offsets, "reset"):
      policy = offsets
      policy.reset(n)
    else:
      const = np.broadcast_to(np.asarray(offsets, float), (n,))
    steps = int(round(self.rc.duration / self.rc.control_dt))
    alive = np.ones(n, bool)
    t_alive = np.full(n, self.rc.duration)
    x0 = states[:, 1 + self.tm.layout.root_x_qpos].copy()  # state = [time, qpos, ...]
    dist = np.zeros(n)
    effort = np.zeros(n)
    strikes = np.zeros(n, np.int64)
    strike_times: list[list[float]] = [[] for _ in range(n)]
    leg = self.tm.spring_side if self.tm.spring_side >= 0 else 0
    idx = self.tm.sensors
    prev_contact = np.ones(n, bool) if leg == 1 else np.zeros(n, bool)
    hs = np.zeros(n, bool)
    last_strike = np.full(n, -1.0)
    logs: dict[str, list[np.ndarray]] | None = (
      {"sensordata": [], "ctrl": [], "qpos": [], "state": []} if log else None
    )
    sd = sd0
    state = states.copy()
    qz = 1 + self.tm.layout.root_z_qpos
    qp = 1 + self.tm.layout.root_pitch_qpos
    qx = 1 + self.tm.layout.root_x_qpos
    with mj_rollout.Rollout(nthread=self.nthread) as ro:
      for k in range(steps):
        t = k * self.rc.control_dt
        off = const if policy is None else np.asarray(policy(t, hs), float)
        wstate, ctrl, eff = self._step(
          params, wstate, jnp.asarray(sd, jnp.float32), jnp.asarray(off, jnp.float32)
        )
        ctrl = np.asarray(ctrl, np.float64)
        live = np.nonzero(alive)[0]
        out_state, out_sd = ro.rollout(
          m, self.datas, state[live], ctrl[live, None, :], nstep=self.nsub
        )
        state[live] = out_state[:, -1]
        sd = sd.copy()
        sd[live] = out_sd[:, -1]
        if logs is not None:  # i.e. log
          logs["sensordata"].append(sd.astype(np.float32))
          logs["ctrl"].append(ctrl.astype(np.float32))
          logs["qpos"].append(state[:, 1 : 1 + m.nq].astype(np.float32))
          logs["state"].append(state.copy())
        z, pitch = state[:, qz], state[:, qp]
        bad = (
          (~np.isfinite(state).all(axis=1))
          | (z < self.rc.min_pelvis_height)
          | (np.abs(pitch) > self.rc.max_pitch)
        )
        newly = alive & bad
        t_alive[newly] = t + self.rc.control_dt
        alive &= ~bad
        dist = np.where(alive, state[:, qx] - x0, dist)
        effort += np.where(alive, np.asarray(eff), 0.0)
        load = (sd[:, idx.heel[leg]] + sd[:, idx.toe[leg]]) / idx.total_weight
        contact = load > walker_lib.CONTACT_LOAD
        # A heel strike: the foot loads after >= 0.3 s since the last one (ignores chatter).
        hs = contact & ~prev_contact & alive & (t + self.rc.control_dt - last_strike >= 0.3)
        last_strike = np.where(hs, t + self.rc.control_dt, last_strike)
        strikes += hs
        for j in np.nonzero(hs)[0]:
          strike_times[j].append(t + self.rc.control_dt)
        prev_contact = contact
        if on_step is not None:
          on_step(t + self.rc.control_dt, sd, state, ctrl, alive)
        if not alive.any():
          break
    steps_alive = np.maximum(t_alive / self.rc.control_dt, 1)
    return RolloutResult(
      t_alive,
      dist,
      ~alive,
      effort / steps_alive,
      strikes,
      strike_times,
      {k: np.stack(v, 1) for k, v in logs.items()} if logs is not None else None,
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
      self.period[strike] = np.where((dur > 0.6) & (dur < 2.0), dur, self.period[strike])
      self.t_strike[strike] = t
      self.r[strike] = self.rng.uniform(-self.amp, self.amp, int(strike.sum()))
      if self.knots:
        new = self.rng.uniform(-self.amp, self.amp, (int(strike.sum()), self.knots + 1))
        new[:, 0] = self.k[strike, -1]  # continuous across the heel strike
        self.k[strike] = new
    phi = self.phase(t)
    curve = -np.exp(-(((phi - 0.5) / 0.07) ** 2))
    r = self.r
    if self.knots:
      x = phi * self.knots
      i = np.minimum(np.floor(x).astype(int), self.knots - 1)
      f = x - i
      rows = np.arange(self.n)
      r = (1 - f) * self.k[rows, i] + f * self.k[rows, i + 1]
    out = np.clip(self.qp * curve + r, *self.bounds)
    return out if self.mask is None else np.where(self.mask, out, 0.0)


class MjxBatchRunner:
  """:class:`BatchRunner`'s rollouts as one batched MJX program, for a GPU.

  The same model (walker sensors included: MJX computes them), the same per-control-step order
  (walker step from the sensors of the last physics step, then ``control_dt / timestep`` physics
  steps with that ctrl, then the fall check, distance, effort and spring-side heel strike) and
  the same :class:`RolloutResult`. Physics runs in float64 (``jax.enable_x64``; in float32 MJX the
  committed walkers fall), the walker in float32 as in :class:`BatchRunner`. A chunk of
  ``chunk_seconds`` of control steps is one jitted ``lax.scan`` over walkers ``vmap``-ped and
  placed on one device; the host loops over chunks and stops once every walker has fallen.

  ``offsets``: None, constant offsets (n,), or a :class:`StrideOffsetPolicy` (its curve and
  per-stride random offsets run inside the program; the random offsets are drawn by
  ``jax.random`` from the policy's seed, so they differ from :class:`BatchRunner`'s NumPy draws
  but not in distribution). ``on_step(t, sensordata, state, ctrl, alive)`` is called for every
  control step after each chunk, with ``state`` holding ``[time, qpos]`` only. ``log`` is not
  supported (demonstrations are made by :class:`BatchRunner`).

  ``batch_size``: pad every batch to this many walkers (copies of the first; their results are
  dropped) so that batches of different sizes (a CMA-ES generation, its start and its re-score)
  share one compiled program; ``None`` compiles one per batch size.
  """

  def __init__(
    self,
    tm: TuningModel,
    rollout_config: RolloutConfig = RolloutConfig(),
    chunk_seconds: float = 2.0,
    nthread: int | None = None,
    batch_size: int | None = None,
  ):
    del nthread  # the BatchRunner signature; MJX uses the device
    if batch_size is not None and not (
      isinstance(batch_size, (int, np.integer)) and batch_size >= 1
    ):
      raise ValueError(f"batch_size: must be None or an int >= 1, got {batch_size!r}")
    self.batch_size = batch_size
    from mujoco import mjx

    self.tm, self.rc = tm, rollout_config
    m = tm.model
    nsub = rollout_config.control_dt / m.opt.timestep
    if abs(nsub - round(nsub)) > 1e-6 or round(nsub) < 1:
      raise ValueError(
        f"rollout_config.control_dt: must be a multiple of the physics step "
        f"{m.opt.timestep}, got {rollout_config.control_dt}"
      )
    if not (chunk_seconds > 0 and math.isfinite(chunk_seconds)):
      raise ValueError(f"chunk_seconds: must be a finite number > 0, got {chunk_seconds!r}")
    self.nsub = int(round(nsub))
    self.steps = int(round(rollout_config.duration / rollout_config.control_dt))
    want = max(1, int(round(chunk_seconds / rollout_config.control_dt)))
    # the largest chunk <= chunk_seconds that divides the rollout (one compiled program)
    self.chunk = max(c for c in range(1, min(want, self.steps) + 1) if self.steps % c == 0)
    self.wc = walker_lib.WalkerConfig(
      control_dt=rollout_config.control_dt,
      delayed=rollout_config.delayed,
      prosthesis_side=tm.model_config.prosthesis_side if tm.model_config.amputee else None,
    )
    with jax.enable_x64(True):
      self.mx = mjx.put_model(m, impl="jax")
      d0 = mjx.make_data(self.mx, impl="jax")
      # Under x64 mjx.step returns some int fields as int64 where make_data has int32: cast to
      # the step's output types so that the scan carry keeps one type.
      shapes = jax.eval_shape(lambda d: mjx.step(self.mx, d), d0)
      self._d0 = jax.tree_util.tree_map(lambda x, s: jnp.asarray(x, s.dtype), d0, shapes)
    self._chunk = jax.jit(self._make_chunk(), static_argnames=("policy",))
    self._init: Callable[..., Any] | None = None  # jitted _walker_init, built on first use

  def _make_chunk(self):
    from mujoco import mjx

    tm, rc, wc, mx = self.tm, self.rc, self.wc, self.mx
    idx, nsub, dt = tm.sensors, self.nsub, rc.control_dt
    leg = tm.spring_side if tm.spring_side >= 0 else 0
    qx, qz, qp = tm.layout.root_x_qpos, tm.layout.root_z_qpos, tm.layout.root_pitch_qpos
    walker_step = _walker_step(tm, wc)

    def physics(d, ctrl):
      d = d.replace(ctrl=ctrl)
      return jax.lax.fori_loop(0, nsub, lambda _, d: mjx.step(mx, d), d)

    def offsets(pol, carry, t, hs):
      # StrideOffsetPolicy.__call__ in JAX; pol = (qp, amp, lo, hi, key, mask) or None.
      if pol is None:
        return carry["const"], carry
      qp_, amp, lo, hi, key, mask = pol
      dur = t - carry["t_strike"]
      period = jnp.where(hs & (dur > 0.6) & (dur < 2.0), dur, carry["period"])
      t_strike = jnp.where(hs, t, carry["t_strike"])
      count = carry["count"] + hs
      n = hs.shape[0]
      keys = jax.vmap(lambda i, c: jax.random.fold_in(jax.random.fold_in(key, i), c))(
        jnp.arange(n), count
      )
      draw = jax.vmap(lambda k: jax.random.uniform(k, (), jnp.float64, -1.0, 1.0))(keys) * amp
      r = jnp.where(hs, draw, carry["r"])
      phi = jnp.clip((t - t_strike) / period, 0.0, 1.0)
      out = jnp.clip(qp_ * -jnp.exp(-(((phi - 0.5) / 0.07) ** 2)) + r, lo, hi)
      carry = dict(carry, t_strike=t_strike, period=period, count=count, r=r)
      return jnp.where(mask, out, 0.0), carry

    def chunk(params, carry, k0, pol_values, policy):
      pol = pol_values if policy else None

      def body(c, k):
        t = k * dt
        off, c = offsets(pol, c, t, c["hs"])
        wstate, ctrl, eff = jax.vmap(walker_step)(
          params, c["wstate"], c["sd"].astype(jnp.float32), off.astype(jnp.float32)
        )
        ctrl = ctrl.astype(jnp.float64)
        d1 = jax.vmap(physics)(c["d"], ctrl)
        alive = c["alive"]
        keep = lambda new, old: jnp.where(
          jnp.reshape(alive, (-1,) + (1,) * (jnp.ndim(new) - 1)), new, old
        )
        sd = keep(d1.sensordata, c["sd"])
        finite = (
          jnp.all(jnp.isfinite(d1.qpos), 1)
          & jnp.all(jnp.isfinite(d1.qvel), 1)
          & jnp.all(jnp.isfinite(d1.act), 1)
        )
        bad = (
          ~finite
          | (d1.qpos[:, qz] < rc.min_pelvis_height)
          | (jnp.abs(d1.qpos[:, qp]) > rc.max_pitch)
        )
        newly = alive & bad
        t_alive = jnp.where(newly, t + dt, c["t_alive"])
        alive = alive & ~bad
        # A fallen walker is stepped on from its (benign) start, not from the fall, whose contacts
        # would keep the batch's constraint solver at its iteration limit; its readings freeze.
        d = _where_walkers(alive, d1, c["d_start"])
        q = jnp.where(alive[:, None], d1.qpos, c["q"])
        dist = jnp.where(alive, q[:, qx] - c["x0"], c["dist"])
        effort = c["effort"] + jnp.where(alive, eff, 0.0)
        load = (sd[:, idx.heel[leg]] + sd[:, idx.toe[leg]]) / idx.total_weight
        contact = load > walker_lib.CONTACT_LOAD
        hs = contact & ~c["prev"] & alive & (t + dt - c["last"] >= 0.3)
        c = dict(
          c,
          d=d,
          q=q,
          sd=sd,
          wstate=wstate,
          alive=alive,
          t_alive=t_alive,
          dist=dist,
          effort=effort,
          strikes=c["strikes"] + hs,
          hs=hs,
          prev=contact,
          last=jnp.where(hs, t + dt, c["last"]),
          time=jnp.where(alive, d1.time, c["time"]),
        )
        state = jnp.concatenate([c["time"][:, None], q], 1)
        return c, (sd, state, ctrl, alive, hs)

      return jax.lax.scan(body, carry, k0 + jnp.arange(self.chunk))

    return chunk

  def run(
    self,
    params: walker_lib.WalkerParams,
    states: np.ndarray,
    offsets=None,
    log: bool = False,
    on_step=None,
  ) -> RolloutResult:
    """As :meth:`BatchRunner.run` (``log`` unsupported; ``state`` in ``on_step`` is
    ``[time, qpos]``)."""
    if log:
      raise ValueError("log: MjxBatchRunner does not keep logs; use BatchRunner for demonstrations")
    m = self.tm.model
    states = np.asarray(states, np.float64)
    n = states.shape[0]
    if states.ndim != 2 or states.shape[1] != mujoco.mj_stateSize(
      m, mujoco.mjtState.mjSTATE_FULLPHYSICS
    ):
      raise ValueError(
        f"states: expected (n, {mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)}) "
        f"full-physics states, got {states.shape}"
      )
    if not np.all(np.isfinite(states)):
      raise ValueError("states: must be finite")
    if self.batch_size is not None and n > self.batch_size:
      raise ValueError(f"states: {n} walkers exceed the runner's batch_size {self.batch_size}")
    if self.batch_size is not None and n < self.batch_size:
      return self._run_padded(params, states, offsets, on_step)
    d = mujoco.MjData(m)
    q, v, a, t0, sd0 = [], [], [], [], []
    for st in states:
      mujoco.mj_setState(m, d, st, mujoco.mjtState.mjSTATE_FULLPHYSICS)
      mujoco.mj_forward(m, d)
      q.append(d.qpos.copy())
      v.append(d.qvel.copy())
      a.append(d.act.copy())
      t0.append(d.time)
      sd0.append(d.sensordata.copy())
    policy = isinstance(offsets, StrideOffsetPolicy)
    if policy and offsets.knots:
      raise ValueError(
        "offsets: MjxBatchRunner runs StrideOffsetPolicy with knots = 0 only "
        f"(got knots = {offsets.knots}); use BatchRunner"
      )
    if offsets is not None and not policy:
      if hasattr(offsets, "reset"):
        raise ValueError(
          "offsets: MjxBatchRunner takes None, constant offsets (n,) or a "
          f"StrideOffsetPolicy, got {type(offsets).__name__}"
        )
      const = np.broadcast_to(np.asarray(offsets, np.float64), (n,))
      if not np.all(np.isfinite(const)):
        raise ValueError("offsets: must be finite")
    else:
      const = np.zeros(n)
    params = walker_lib.WalkerParams(
      jnp.asarray(params.reflex, jnp.float32), jnp.asarray(params.init, jnp.float32)
    )
    if self._init is None:
      self._init = jax.jit(jax.vmap(_walker_init(self.tm, self.wc)))
    wstate = self._init(params, jnp.asarray(np.array(sd0), jnp.float32))
    leg = self.tm.spring_side if self.tm.spring_side >= 0 else 0
    t_axis = np.arange(1, self.steps + 1) * self.rc.control_dt
    with jax.enable_x64(True):
      dx = jax.vmap(lambda q_, v_, a_, t_: self._d0.replace(qpos=q_, qvel=v_, act=a_, time=t_))(
        jnp.asarray(np.array(q)),
        jnp.asarray(np.array(v)),
        jnp.asarray(np.array(a)),
        jnp.asarray(np.array(t0)),
      )
      carry = dict(
        d=dx,
        d_start=dx,
        q=dx.qpos,
        time=dx.time,
        sd=jnp.asarray(np.array(sd0)),
        wstate=wstate,
        alive=jnp.ones(n, bool),
        t_alive=jnp.full(n, self.rc.duration),
        x0=jnp.asarray(states[:, 1 + self.tm.layout.root_x_qpos]),
        dist=jnp.zeros(n),
        effort=jnp.zeros(n),
        strikes=jnp.zeros(n, jnp.int32),
        hs=jnp.zeros(n, bool),
        prev=jnp.full(n, leg == 1),
        last=jnp.full(n, -1.0),
        const=jnp.asarray(const),
      )
      pol_values = None
      if policy:
        p = offsets
        if p.mask is not None and p.mask.shape != (n,):
          raise ValueError(f"offsets.mask: expected shape ({n},), got {p.mask.shape}")
        mask = np.ones(n, bool) if p.mask is None else p.mask
        pol_values = (
          jnp.float64(p.qp),
          jnp.float64(p.amp),
          jnp.float64(p.bounds[0]),
          jnp.float64(p.bounds[1]),
          jax.random.PRNGKey(p.seed),
          jnp.asarray(mask),
        )
        carry.update(
          t_strike=jnp.zeros(n),
          period=jnp.full(n, float(p.first_stride)),
          count=jnp.zeros(n, jnp.int32),
          r=jax.random.uniform(jax.random.PRNGKey(p.seed + 1), (n,), jnp.float64, -1.0, 1.0)
          * p.amp,
        )
      strike_times: list[list[float]] = [[] for _ in range(n)]
      for k0 in range(0, self.steps, self.chunk):
        carry, (sd, st, ctrl, alive, hs) = self._chunk(params, carry, k0, pol_values, policy=policy)
        hs = np.asarray(hs)
        for k, w in zip(*np.nonzero(hs)):
          strike_times[w].append(float(t_axis[k0 + k]))
        if on_step is not None:
          sd, st, ctrl, alive = (np.asarray(x) for x in (sd, st, ctrl, alive))
          for k in range(self.chunk):
            on_step(float(t_axis[k0 + k]), sd[k], st[k], ctrl[k], alive[k])
        if not bool(np.any(carry["alive"])):
          break
      out = {k: np.asarray(carry[k]) for k in ("t_alive", "dist", "effort", "strikes", "alive")}
    steps_alive = np.maximum(out["t_alive"] / self.rc.control_dt, 1)
    return RolloutResult(
      out["t_alive"],
      out["dist"],
      ~out["alive"],
      out["effort"] / steps_alive,
      out["strikes"].astype(np.int64),
      strike_times,
      None,
    )

  def _run_padded(self, params, states, offsets, on_step):
    n, pad = states.shape[0], self.batch_size - states.shape[0]
    grow = lambda x: np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[:1], pad, 0)])
    params = walker_lib.WalkerParams(
      grow(np.broadcast_to(params.reflex, (n,) + np.shape(params.reflex)[-2:])),
      grow(np.broadcast_to(params.init, (n,) + np.shape(params.init)[-1:])),
    )
    if isinstance(offsets, StrideOffsetPolicy):
      mask = np.ones(n, bool) if offsets.mask is None else offsets.mask
      if mask.shape != (n,):
        raise ValueError(f"offsets.mask: expected shape ({n},), got {mask.shape}")
      offsets = _copy_policy(offsets, np.concatenate([mask, np.zeros(pad, bool)]))
    elif offsets is not None and not hasattr(offsets, "reset"):
      offsets = grow(np.broadcast_to(np.asarray(offsets, np.float64), (n,)))
    cut = (
      None
      if on_step is None
      else (lambda t, sd, st, c, a: on_step(t, sd[:n], st[:n], c[:n], a[:n]))
    )
    r = self.run(params, grow(states), offsets, on_step=cut)
    return RolloutResult(
      r.time_alive[:n],
      r.distance[:n],
      r.fell[:n],
      r.effort[:n],
      r.strikes[:n],
      r.strike_times[:n],
      None,
    )


def _where_walkers(pred, a, b):
  """Leafwise ``where(pred[walker], a, b)`` over batched pytrees."""
  return jax.tree_util.tree_map(
    lambda x, y: jnp.where(jnp.reshape(pred, (-1,) + (1,) * (jnp.ndim(x) - 1)), x, y), a, b
  )


def _copy_policy(p: StrideOffsetPolicy, mask) -> StrideOffsetPolicy:
  return StrideOffsetPolicy(
    quasi_passive=p.qp,
    random=p.amp,
    bounds=p.bounds,
    control_dt=p.dt,
    seed=p.seed,
    first_stride=p.first_stride,
    mask=mask,
    knots=p.knots,
  )


def progress_printer(label: str, duration: float, every_s: float = 5.0):
  """An ``on_step`` callback for :meth:`BatchRunner.run` that prints a progress bar to stderr
  every ``every_s`` wall seconds (and at the end): simulated time and walkers still walking."""
  import sys

  t0 = time.perf_counter()
  last = [t0]

  def on_step(t, sd, state, ctrl, alive):
    now = time.perf_counter()
    done = t >= duration - 1e-9
    if now - last[0] > every_s or done:
      last[0] = now
      bar = "#" * int(30 * min(t / duration, 1.0))
      print(
        f"\r  {label:<22s} [{bar:<30s}] {t:5.1f}/{duration:.0f} s sim, "
        f"{int(np.sum(alive))}/{len(alive)} walking, {now - t0:5.0f} s",
        end="",
        file=sys.stderr,
        flush=True,
      )
      if done:
        print(file=sys.stderr)

  return on_step
