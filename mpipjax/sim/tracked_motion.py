"""A stand-in human for biomechanics checks: joint torques track prescribed joint angles.

Plain MuJoCo, one walker, one sample per physics step with everything a gait lab would measure
(body COM positions and frames, contact forces and points) beside the simulator's own channels:
the reference motion that inverse dynamics and gait events are checked against.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import mujoco
import numpy as np

from mpipjax.sim import sensors as _sensors
from mpipjax.sim.model import ModelConfig, initial_state

__all__ = ["TrackedMotion", "march_targets", "tracked_motion_mujoco"]


class TrackedMotion(NamedTuple):
  """Samples of :func:`tracked_motion_mujoco` (one per physics step, NumPy).

  Attributes:
    time: ``(T,)``; values: ``(T, C)`` all sensor channels; channel_names.
    xipos: ``(T, nbody, 3)`` body COM positions; ximat: ``(T, nbody, 3, 3)`` inertial frames.
    xanchor: ``(T, njnt, 3)`` joint anchors.
    sphere_force: ``(T, 4, 3)`` world force on each contact sphere (heel_r, toe_r, heel_l, toe_l).
    sphere_point: ``(T, 4, 3)`` their contact points; in_contact: ``(T, 4)`` bool, the
      simulator's own contact state (the sphere penetrates the floor, ``dist < 0``).
    xmat: ``(T, nbody, 3, 3)`` body frames (the anatomical axes a marker set gives: x forward,
      y up the segment, z to the model's right).
    state: ``(T, nstate)`` the physics states (``mjSTATE_FULLPHYSICS``), as a rollout logs them.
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
  xmat: np.ndarray
  state: np.ndarray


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
  The 3D model (``planar=False``): its hip adduction and rotation joints are held too (targets
  ``hip_adduction_<s>``, ``hip_rotation_<s>``), and the pelvis's whole orientation by a PD pure
  moment on the free joint's rotational degrees of freedom (gains ``"pitch"``).

  Args:
    mj_model, model_config: the walker.
    duration: seconds to simulate.
    targets: ``t -> {joint name: angle}``.
    gains: ``{"hip": (kp, kv), "hip_frontal": ..., "knee": ..., "ankle": ..., "mtp": ...,
      "pitch": ...}`` overrides.
  """
  g = {
    "hip": (1500.0, 40.0),
    "hip_frontal": (1500.0, 10.0),  # 3D: hip adduction and rotation (less damping: the leg's
    # inertia about its own axis is small, and explicit Euler's damping limits kv dt / I < 2)
    "knee": (1000.0, 20.0),
    "ankle": (300.0, 1.0),
    "mtp": (2.0, 0.02),
    "pitch": (3000.0, 300.0),
  }
  g.update(gains or {})
  slay = _sensors.sensor_layout(mj_model, model_config)
  lay = slay.base
  q0, v0 = initial_state(mj_model, model_config)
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
  free = lay.root_pitch_dof < 0  # the 3D model's free root
  if free:
    for sd in "rl":
      for jn in (f"hip_adduction_{sd}", f"hip_rotation_{sd}"):
        j = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, jn)
        if j < 0:  # ModelConfig(hip_rotation=False) has no hip rotation joints
          continue
        held.append(
          (int(mj_model.jnt_qposadr[j]), int(mj_model.jnt_dofadr[j]), *g["hip_frontal"], jn)
        )
    root = int(mj_model.jnt_qposadr[0]), int(mj_model.jnt_dofadr[0])
    quat0 = q0[root[0] + 3 : root[0] + 7].copy()
    inv0, err_q, err_v = np.zeros(4), np.zeros(4), np.zeros(3)
    mujoco.mju_negQuat(inv0, quat0)
  n = int(round(duration / mj_model.opt.timestep))
  nstate = mujoco.mj_stateSize(mj_model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
  T: dict[str, list[Any]] = {
    k: []
    for k in ("time", "values", "xipos", "ximat", "xanchor", "sf", "sp", "con", "xmat", "state")
  }
  for _ in range(n):
    tg = targets(d.time)
    d.qfrc_applied[:] = 0.0
    for q_adr, v_adr, kp, kv, name in held:
      ref = float(tg.get(name, q0[q_adr]))
      d.qfrc_applied[v_adr] = -kp * (d.qpos[q_adr] - ref) - kv * d.qvel[v_adr]
    kp, kv = g["pitch"]
    if free:  # orientation error as a rotation vector in the pelvis frame; torque there too
      mujoco.mju_mulQuat(err_q, inv0, d.qpos[root[0] + 3 : root[0] + 7])
      mujoco.mju_quat2Vel(err_v, err_q, 1.0)
      rot = slice(root[1] + 3, root[1] + 6)
      d.qfrc_applied[rot] = -kp * err_v - kv * d.qvel[rot]
    else:
      d.qfrc_applied[lay.root_pitch_dof] = (
        -kp * d.qpos[lay.root_pitch_qpos] - kv * d.qvel[lay.root_pitch_dof]
      )
    mujoco.mj_forward(mj_model, d)
    x = _sensors.inputs_from_mujoco(mj_model, d, slay)
    T["time"].append(d.time)
    T["values"].append(np.asarray(_sensors._compute_jit(x, slay)))
    T["xipos"].append(d.xipos.copy())
    T["ximat"].append(d.ximat.reshape(-1, 3, 3).copy())
    T["xmat"].append(d.xmat.reshape(-1, 3, 3).copy())
    state = np.zeros(nstate)
    mujoco.mj_getState(mj_model, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    T["state"].append(state)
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
    a["xmat"],
    a["state"],
  )
