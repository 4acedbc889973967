"""The walker's world: the compiled model with the reflex walker's sensors, and its start states.

Walker sensors are MuJoCo sensors added to the spec (:func:`add_walker_sensors`): joint positions
and velocities, the centre of mass position and velocity of the talus / prosthetic foot, muscle
forces, and heel/toe touch sensors on sites around the contact spheres; last, the forces of the
knee-crossing muscles the walker does not feed back (``KNEE_MUSCLES``, for the tuning's knee-load
cost). After a physics step they hold the values of the step's forward pass (one physics step
old), as any reading of ``data`` after a step does. Both engines (:mod:`mpipjax.sim.engines`)
read the walker's senses from ``sensordata`` through :func:`walker_sensors`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax.sim import continuation, walker_frontal
from mpipjax.sim import model as model_lib
from mpipjax.sim import walker as walker_lib

__all__ = [
  "GRAVITY",
  "KNEE_MUSCLES",
  "SensorIndex",
  "World",
  "add_walker_sensors",
  "assist_torques",
  "frontal_sensors",
  "pelvis_attitude",
  "initial_states",
  "knee_muscle_load",
  "make_world",
  "sensor_index",
  "sensors_present",
  "walker_sensors",
]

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
  # the 3D model (free root): the pelvis's position, linear velocity, orientation quaternion and
  # angular velocity (world frame; first addresses of 3- / 4-vectors) and hip adduction; -1 absent
  pelvis_pos: int = -1
  pelvis_vel: int = -1
  pelvis_quat: int = -1
  pelvis_angvel: int = -1
  hip_add: tuple = (-1, -1)
  hip_add_vel: tuple = (-1, -1)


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
  if config.planar:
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
      if config.foot_width > 0.0:  # covering the capsule's two ends
        site.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        site.size = [1.5 * config.contact_radius, 0.5 * config.foot_width, 0]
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
  if not config.planar:  # the 3D walker's: the pelvis's frame, the hips' adduction
    # the root body's origin, as the planar root slides read it ("the pelvis origin")
    # (body frames, XBODY: a BODY frame sensor reads the inertial frame)
    sensor("ws_pelvis_pos", S.mjSENS_FRAMEPOS, O.mjOBJ_XBODY, "Full Body")
    sensor("ws_pelvis_vel", S.mjSENS_FRAMELINVEL, O.mjOBJ_XBODY, "Full Body")
    sensor("ws_pelvis_quat", S.mjSENS_FRAMEQUAT, O.mjOBJ_XBODY, "pelvis")
    sensor("ws_pelvis_angvel", S.mjSENS_FRAMEANGVEL, O.mjOBJ_XBODY, "pelvis")
    for side in model_lib.SIDES:
      sensor(
        f"ws_pos_hip_adduction_{side}", S.mjSENS_JOINTPOS, O.mjOBJ_JOINT, f"hip_adduction_{side}"
      )
      sensor(
        f"ws_vel_hip_adduction_{side}", S.mjSENS_JOINTVEL, O.mjOBJ_JOINT, f"hip_adduction_{side}"
      )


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
    pelvis_pos=adr("ws_pelvis_pos"),
    pelvis_vel=adr("ws_pelvis_vel"),
    pelvis_quat=adr("ws_pelvis_quat"),
    pelvis_angvel=adr("ws_pelvis_angvel"),
    hip_add=legs("ws_pos_hip_adduction_{}"),
    hip_add_vel=legs("ws_vel_hip_adduction_{}"),
  )


def _rotate(q, v, xp):
  """World vector of the body-frame constant ``v`` (3,) under unit quaternions ``q`` (..., 4)."""
  w, u = q[..., :1], q[..., 1:]
  v = xp.asarray(v, q.dtype)
  t = 2.0 * xp.cross(u, xp.broadcast_to(v, u.shape))
  return v + w * t + xp.cross(u, t)


# The pelvis's body frame: x forward, y up, z to the model's right (every body of model.py).
_PELVIS_UP, _PELVIS_FORWARD = (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)


def pelvis_attitude(quat, xp=jnp):
  """A 3D pelvis's ``(pitch, roll, yaw)`` (rad) from its orientation quaternions (..., 4), in its
  heading frame (the horizontal forward direction ``h`` of the pelvis and ``right = h x z``):
  pitch positive leaning forward, roll leaning toward the model's right, yaw turning left from
  world ``+x``. A turned walker's lean reads the same as an unturned one's."""
  up = _rotate(quat, _PELVIS_UP, xp)
  fwd = _rotate(quat, _PELVIS_FORWARD, xp)
  yaw = xp.arctan2(fwd[..., 1], fwd[..., 0])
  c, s = xp.cos(yaw), xp.sin(yaw)
  pitch = xp.arctan2(up[..., 0] * c + up[..., 1] * s, up[..., 2])
  roll = xp.arctan2(up[..., 0] * s - up[..., 1] * c, up[..., 2])
  return pitch, roll, yaw


def _heading(sd, idx: SensorIndex, xp):
  """The 3D walker's heading terms: ``(pitch, roll, yaw)``, their rates (pitch about ``z x h``,
  roll about ``h``, yaw about ``z``: world angular velocity projected), and ``along(v)``,
  ``across(v)``: a world vector's (..., 3) components along ``h`` and toward the right."""
  pitch, roll, yaw = pelvis_attitude(sd[..., idx.pelvis_quat : idx.pelvis_quat + 4], xp)
  c, s = xp.cos(yaw), xp.sin(yaw)
  along = lambda v: v[..., 0] * c + v[..., 1] * s
  across = lambda v: v[..., 0] * s - v[..., 1] * c
  w = sd[..., idx.pelvis_angvel : idx.pelvis_angvel + 3]
  rates = (w[..., 1] * c - w[..., 0] * s, along(w), w[..., 2])
  return (pitch, roll, yaw), rates, along, across


def _vec(sd, a: int):
  return sd[..., a : a + 3]


def walker_sensors(sd, idx: SensorIndex, xp=jnp) -> walker_lib.WalkerSensors:
  """``sensordata`` (..., nsensordata) -> batched ``WalkerSensors`` (leg axis second to last).

  The 3D model (free root): in the pelvis's heading frame (:func:`pelvis_attitude`), the trunk
  pitch and its rate, and the pelvis's and the feet's positions and velocities along the
  heading (the sagittal reflexes' "forward"; only their differences matter)."""
  sd = xp.asarray(sd)
  col = lambda a: sd[..., a] if a >= 0 else xp.zeros(sd.shape[:-1], sd.dtype)
  legs = lambda adrs: xp.stack([col(a) for a in adrs], axis=-1)
  load = (legs(idx.heel) + legs(idx.toe)) / idx.total_weight
  force = xp.stack(
    [xp.stack([-col(a) / fmax for a, fmax in idx.muscle[i]], axis=-1) for i in range(2)], axis=-2
  )
  if idx.pelvis_quat >= 0:
    (pitch, _, _), (pitch_vel, _, _), along, _ = _heading(sd, idx, xp)
    trunk = (pitch, pitch_vel)
    pelvis = (along(_vec(sd, idx.pelvis_pos)), along(_vec(sd, idx.pelvis_vel)))
    feet = tuple(
      xp.stack([along(_vec(sd, a)) for a in adrs], axis=-1) for adrs in (idx.foot_x, idx.foot_vx)
    )
  else:
    trunk = (-col(idx.root_pitch), -col(idx.root_pitch_vel))
    pelvis = (col(idx.root_x), col(idx.root_vx))
    feet = (legs(idx.foot_x), legs(idx.foot_vx))
  return walker_lib.WalkerSensors(
    trunk_pitch=trunk[0],
    trunk_pitch_vel=trunk[1],
    pelvis_x=pelvis[0],
    pelvis_vx=pelvis[1],
    load=load,
    hip=legs(idx.hip),
    hip_vel=legs(idx.hip_vel),
    knee=legs(idx.knee),
    knee_vel=legs(idx.knee_vel),
    ankle=legs(idx.ankle),
    mtp=legs(idx.mtp),
    foot_x=feet[0],
    foot_vx=feet[1],
    muscle_force=force,
  )


def frontal_sensors(sd, idx: SensorIndex, xp=jnp) -> walker_frontal.FrontalSensors:
  """``sensordata`` -> the 3D walker's :class:`~mpipjax.sim.walker_frontal.FrontalSensors`, in
  the pelvis's heading frame (hip adduction positive on both legs: the model's
  ``hip_adduction_l`` turns the other way)."""
  if idx.pelvis_quat < 0:
    raise ValueError("idx: the frontal layer needs the 3D model's pelvis sensors (planar=False)")
  sd = xp.asarray(sd)
  (_, roll, _), (_, roll_vel, _), _, across = _heading(sd, idx, xp)
  add = xp.stack([sd[..., idx.hip_add[0]], -sd[..., idx.hip_add[1]]], axis=-1)
  return walker_frontal.FrontalSensors(
    trunk_roll=roll,
    trunk_roll_vel=roll_vel,
    pelvis_vright=across(_vec(sd, idx.pelvis_vel)),
    hip_adduction=add,
  )


def assist_torques(sd, idx: SensorIndex, gain: float, xp=jnp):
  """The frontal assist's ``(roll, yaw)`` torques (N m): ``-gain (angle + 0.1 s rate)`` of the
  pelvis's roll and yaw (:func:`pelvis_attitude`)."""
  (_, roll, yaw), (_, roll_vel, yaw_vel), _, _ = _heading(xp.asarray(sd), idx, xp)
  return -gain * (roll + 0.1 * roll_vel), -gain * (yaw + 0.1 * yaw_vel)


def sensors_present(idx: SensorIndex) -> np.ndarray:
  """``(walker.N_SENSORS,)`` bool: which entries of the walker's raw sensor vector
  (``walker.sensor_names``) a sensor of the model feeds (absent ones read 0)."""
  body = dict(
    trunk_pitch=max(idx.root_pitch, idx.pelvis_quat),
    trunk_pitch_vel=max(idx.root_pitch_vel, idx.pelvis_angvel),
    pelvis_x=max(idx.root_x, idx.pelvis_pos),
    pelvis_vx=max(idx.root_vx, idx.pelvis_vel),
  )
  legs = dict(
    load=tuple(max(h, t) for h, t in zip(idx.heel, idx.toe)),
    hip=idx.hip,
    hip_vel=idx.hip_vel,
    knee=idx.knee,
    knee_vel=idx.knee_vel,
    ankle=idx.ankle,
    mtp=idx.mtp,
    foot_x=idx.foot_x,
    foot_vx=idx.foot_vx,
  )
  for j, m in enumerate(walker_lib.FORCE_FEEDBACK):
    legs[f"F_{m}"] = tuple(idx.muscle[i][j][0] for i in range(2))
  adr = dict(body)
  for n, a in legs.items():
    adr[f"{n}_r"], adr[f"{n}_l"] = a
  return np.array([adr[n] >= 0 for n in walker_lib.sensor_names()])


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


# ---- the compiled world -------------------------------------------------------------------
class World(NamedTuple):
  """A compiled model with the walker's sensors and the layouts every engine reads.

  Attributes:
    model: the compiled ``MjModel`` (walker sensors ``ws_*`` included).
    model_config: the configuration it was built from.
    layout: joint, actuator and body addresses (``model.layout``).
    sensors: addresses of the walker sensors in ``sensordata``.
    muscle_map: ``(2, 11)`` actuator id per (leg, ``walker.MUSCLES``), or -1.
    spring_actuator: the ankle spring (prosthesis, or the continuation's), or -1.
    spring_side: leg index of that spring, or -1.
    frontal_map: the 3D model's ``(2, 2)`` actuator ids of the hip abductor and adductor per
      leg (the frontal layer's muscles), None for the planar model.
    assist_actuators: the 3D model's ``(roll, yaw)`` torque actuators on the free root (about the
      pelvis's forward and up axes), driven by the frontal assist of a rollout
      (``RolloutConfig.frontal_assist``: the tuning's continuation); ``()`` when planar.
  """

  model: mujoco.MjModel
  model_config: model_lib.ModelConfig
  layout: model_lib.ModelLayout
  sensors: SensorIndex
  muscle_map: np.ndarray  # (2, 11) actuator id per (leg, MUSCLES) or -1
  spring_actuator: int  # ankle spring (prosthesis or continuation) or -1
  spring_side: int  # leg index of that spring or -1
  # the 3D model: (2, 2) actuator ids of the frontal layer's muscles (leg, FRONTAL_MUSCLES), and
  # the frontal assist's (roll, yaw) torque actuators on the free root; None / () when planar
  frontal_map: np.ndarray | None = None
  assist_actuators: tuple = ()


def _muscle_map(model: mujoco.MjModel) -> np.ndarray:
  out = -np.ones((2, len(walker_lib.MUSCLES)), np.int64)
  for i, side in enumerate(model_lib.SIDES):
    for j, m in enumerate(walker_lib.MUSCLES):
      out[i, j] = mujoco.mj_name2id(
        model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{walker_lib.MYOLEG_MUSCLES[m]}_{side}"
      )
  return out


def make_world(config: model_lib.ModelConfig, continuation_side: str | None = None) -> World:
  """Build ``config``'s model with walker sensors; for the intact variant optionally add a
  continuation ankle spring (zero stiffness until ``continuation.set_continuation``) on
  ``continuation_side``."""
  if continuation_side is not None and (config.amputee or continuation_side not in model_lib.SIDES):
    raise ValueError(
      f"continuation_side: needs the intact variant and 'r'/'l', got {continuation_side!r} "
      f"with variant {config.variant!r}"
    )
  spec = model_lib.build_spec(config)
  if continuation_side is not None:
    continuation.add_spring(spec, config, continuation_side)
  add_walker_sensors(spec, config)
  if not config.planar:
    _add_assist(spec)
  with model_lib.quiet_empty_prefix():
    m = spec.compile()
  lay = model_lib.layout(m, config)
  if continuation_side is not None:
    spring = continuation.spring_actuator(m, continuation_side)
    side = model_lib.SIDES.index(continuation_side)
  else:
    spring, side = lay.prosthesis_actuator, lay.prosthesis_side
  if config.planar:
    return World(m, config, lay, sensor_index(m), _muscle_map(m), int(spring), int(side))
  frontal = np.array(
    [
      [
        mujoco.mj_name2id(
          m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{walker_frontal.MYOLEG_FRONTAL[k]}_{s}"
        )
        for k in walker_frontal.FRONTAL_MUSCLES
      ]
      for s in model_lib.SIDES
    ]
  )
  assist = tuple(
    int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)) for n in ASSIST_ACTUATORS
  )
  return World(
    m, config, lay, sensor_index(m), _muscle_map(m), int(spring), int(side), frontal, assist
  )


ASSIST_ACTUATORS = ("assist_roll", "assist_yaw")


def root_up_axis(model: mujoco.MjModel) -> np.ndarray:
  """The 3D model's root-body axis (its own frame) that points up at the reference pose."""
  q0 = np.array(model.qpos0[model.jnt_qposadr[0] + 3 : model.jnt_qposadr[0] + 7])
  out = np.zeros(3)
  neg = np.zeros(4)
  mujoco.mju_negQuat(neg, q0)
  mujoco.mju_rotVecQuat(out, np.array([0.0, 0.0, 1.0]), neg)
  return out


def _add_assist(spec: mujoco.MjSpec) -> None:
  """Two torque motors on the 3D model's free root, about the pelvis's forward and up axes (in
  the root body's frame at the model's reference pose): the frontal assist's actuators."""
  with model_lib.quiet_empty_prefix():
    m = spec.compile()
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  root = int(m.jnt_bodyid[0])
  rot = d.xmat[root].reshape(3, 3)  # world <- root body
  pelvis = d.xmat[m.body("pelvis").id].reshape(3, 3)
  for name, axis in zip(ASSIST_ACTUATORS, (pelvis[:, 0], pelvis[:, 1])):
    a = spec.add_actuator()
    a.name = name
    a.trntype = mujoco.mjtTrn.mjTRN_JOINT
    a.target = m.joint(0).name
    a.gear = [0.0, 0.0, 0.0, *(rot.T @ axis)]
    a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


# ---- initial states -------------------------------------------------------------------------
def initial_states(
  tm: World,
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
