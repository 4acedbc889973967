"""Newton–Euler inverse dynamics of the foot and shank: knee load from GRF, COP and kinematics.

The paper augments its training data with knee loads estimated this way from force-plate and
motion-capture data. With world gravity ``g``, for each segment (a group of rigid bodies ``i``
with mass ``m_i``, COM ``c_i``, COM acceleration ``a_i``, world inertia ``I_i = R_i J_i R_i^T``,
angular velocity ``w_i`` and acceleration ``al_i``), the foot first, then the shank::

    F_ankle = sum_foot m_i (a_i - g) - GRF                          # shank on foot
    M_ankle = sum_foot [I_i al_i + w_i x I_i w_i + (c_i - p_a) x m_i (a_i - g)]
              - (cop - p_a) x GRF - M_free                          # about the ankle p_a
    F_knee  = sum_shank m_i (a_i - g) + F_ankle                     # thigh on shank
    M_knee  = sum_shank [I_i al_i + w_i x I_i w_i + (c_i - p_k) x m_i (a_i - g)]
              + (p_a - p_k) x F_ankle + M_ankle                     # about the knee p_k

``F_knee`` is the intersegmental knee force (muscle forces included), the quantity the
simulator reports as ``knee_reaction_*`` (``sensors``): vertical compressive ``-F_knee[z]``,
sagittal moment ``M_knee . (0, -1, 0)``. The loads are 3D vectors: in the frontal plane,
:func:`knee_adduction_moment` gives the external knee adduction moment of a 3D model (the
simulator's ``knee_adduction_moment_*``; conventions in :mod:`mpipjax.biomech.knee_frontal`).

Segment masses, COMs and inertias come from the MuJoCo model (:func:`segments`); kinematics from
sampled COM positions and orientations by finite differences (:func:`kinematics`), as from motion
capture.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from mpipjax.biomech import knee_frontal
from mpipjax.sim.model import ModelLayout

__all__ = [
  "Segment",
  "Kinematics",
  "JointLoads",
  "segments",
  "kinematics",
  "foot_shank",
  "knee_adduction_moment",
]


class Segment(NamedTuple):
  """One segment as a group of bodies.

  Attributes:
    body_ids: ``(K,)`` MuJoCo body ids.
    mass: ``(K,)`` kg.
    inertia: ``(K, 3)`` principal inertias in each body's inertial frame (kg·m²).
  """

  body_ids: np.ndarray
  mass: np.ndarray
  inertia: np.ndarray


class Kinematics(NamedTuple):
  """Sampled kinematics of a segment's bodies, all ``(T, K, ...)``: ``com`` (m), ``acc``
  (m/s²), ``rot`` (inertial-frame orientation, 3x3), ``omega`` (rad/s), ``alpha`` (rad/s²)."""

  com: np.ndarray
  acc: np.ndarray
  rot: np.ndarray
  omega: np.ndarray
  alpha: np.ndarray


class JointLoads(NamedTuple):
  """Inverse-dynamics loads, each ``(T, 3)`` in the world frame (N, N·m): the force / moment the
  proximal segment exerts on the distal one at the ankle and at the knee."""

  ankle_force: np.ndarray
  ankle_moment: np.ndarray
  knee_force: np.ndarray
  knee_moment: np.ndarray


def _subtree(model: mujoco.MjModel, root: int) -> list[int]:
  out = [root]
  for b in range(root + 1, model.nbody):
    if int(model.body_parentid[b]) in out:
      out.append(b)
  return out


def segments(model: mujoco.MjModel, lay: ModelLayout, side: int) -> tuple[Segment, Segment]:
  """Foot and shank segments of one side from the model.

  The foot is the subtree below the ankle hinge (talus, calcaneus, toes; the prosthetic foot);
  the shank is the rest of the shank subtree (tibia or prosthetic shank, with its moving
  via-point bodies). Massless bodies are dropped.
  """
  if side not in (0, 1):
    raise ValueError(f"side: expected 0 (r) or 1 (l), got {side!r}")
  ankle_body = int(model.jnt_bodyid[lay.ankle_jnt[side]])
  foot = [b for b in _subtree(model, ankle_body) if model.body_mass[b] > 0]
  shank = [
    b for b in _subtree(model, lay.tibia_body[side]) if b not in foot and model.body_mass[b] > 0
  ]
  mk = lambda ids: Segment(
    np.array(ids), model.body_mass[ids].copy(), model.body_inertia[ids].copy()
  )
  return mk(foot), mk(shank)


def _second_difference(x, dt):
  a = np.empty_like(x)
  a[1:-1] = (x[2:] - 2.0 * x[1:-1] + x[:-2]) / dt**2
  a[0], a[-1] = a[1], a[-2]
  return a


def _vee(W):
  return 0.5 * np.stack(
    [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], axis=-1
  )


def kinematics(com, rot, dt: float) -> Kinematics:
  """Finite-difference kinematics from sampled COM positions and orientations.

  ``acc[t] = (c[t+1] - 2 c[t] + c[t-1]) / dt^2`` (for MuJoCo's semi-implicit Euler this is
  exactly the acceleration of step ``t`` in joint space); ``omega`` from the skew part of
  ``(R[t+1] - R[t-1]) R[t]^T / (2 dt)``; ``alpha`` by central differences of ``omega``. End samples
  copy their neighbours.

  Args:
    com: ``(T, K, 3)`` positions (m); rot: ``(T, K, 3, 3)``; dt: sample period (s).
  """
  com = np.asarray(com, float)
  rot = np.asarray(rot, float)
  if com.ndim != 3 or com.shape[-1] != 3 or rot.shape != com.shape + (3,):
    raise ValueError(f"com, rot: expected (T, K, 3) and (T, K, 3, 3), got {com.shape}, {rot.shape}")
  if com.shape[0] < 3:
    raise ValueError(f"com: needs >= 3 samples, got {com.shape[0]}")
  if not (np.isfinite(dt) and dt > 0):
    raise ValueError(f"dt: expected a positive sample period, got {dt!r}")
  acc = _second_difference(com, dt)
  W = np.zeros_like(rot)
  W[1:-1] = np.einsum("tkij,tklj->tkil", rot[2:] - rot[:-2], rot[1:-1]) / (2 * dt)
  omega = _vee(W)
  omega[0], omega[-1] = omega[1], omega[-2]
  alpha = np.zeros_like(omega)
  alpha[1:-1] = (omega[2:] - omega[:-2]) / (2 * dt)
  alpha[0], alpha[-1] = alpha[1], alpha[-2]
  return Kinematics(com, acc, rot, omega, alpha)


def _segment_sums(seg: Segment, kin: Kinematics, point, gravity):
  """``sum m (a - g)`` and ``sum [I al + w x I w + (c - p) x m (a - g)]`` over a segment."""
  ma = seg.mass[None, :, None] * (kin.acc - gravity[None, None, :])
  I_world = np.einsum("tkij,kj,tklj->tkil", kin.rot, seg.inertia, kin.rot)
  Iw = np.einsum("tkij,tkj->tki", I_world, kin.omega)
  ang = (
    np.einsum("tkij,tkj->tki", I_world, kin.alpha)
    + np.cross(kin.omega, Iw)
    + np.cross(kin.com - point[:, None, :], ma)
  )
  return ma.sum(axis=1), ang.sum(axis=1)


def foot_shank(
  grf,
  cop,
  foot: Segment,
  foot_kin: Kinematics,
  shank: Segment,
  shank_kin: Kinematics,
  ankle,
  knee,
  gravity=(0.0, 0.0, -9.81),
  free_moment=None,
) -> JointLoads:
  """Ankle and knee loads by Newton–Euler, foot then shank (see the module docstring).

  Args:
    grf: ``(T, 3)`` ground reaction force on the foot (N).
    cop: ``(T, 3)`` centre of pressure (m); any point on the GRF's line of action works.
    foot, shank: segments (:func:`segments`); foot_kin, shank_kin: their kinematics.
    ankle, knee: ``(T, 3)`` joint centres (m).
    gravity: ``(3,)`` (m/s²).
    free_moment: ``(T, 3)`` ground free moment (N·m), default zero.
  """
  grf, cop, ankle, knee = (np.asarray(x, float) for x in (grf, cop, ankle, knee))
  T = grf.shape[0]
  for name, x in (("grf", grf), ("cop", cop), ("ankle", ankle), ("knee", knee)):
    if x.shape != (T, 3):
      raise ValueError(f"{name}: expected shape ({T}, 3), got {x.shape}")
  if foot_kin.com.shape[:2] != (T, foot.mass.shape[0]) or shank_kin.com.shape[:2] != (
    T,
    shank.mass.shape[0],
  ):
    raise ValueError("foot_kin, shank_kin: expected (T, K) matching the segments' bodies")
  g = np.asarray(gravity, float).reshape(3)
  mfree = np.zeros((T, 3)) if free_moment is None else np.asarray(free_moment, float)
  lin_f, ang_f = _segment_sums(foot, foot_kin, ankle, g)
  f_ankle = lin_f - grf
  m_ankle = ang_f - np.cross(cop - ankle, grf) - mfree
  lin_s, ang_s = _segment_sums(shank, shank_kin, knee, g)
  f_knee = lin_s + f_ankle
  m_knee = ang_s + np.cross(ankle - knee, f_ankle) + m_ankle
  return JointLoads(f_ankle, m_ankle, f_knee, m_knee)


def knee_adduction_moment(loads: JointLoads, shank_rot, side: int) -> np.ndarray:
  """The frontal plane of `loads`: the external knee adduction moment ``(T,)`` (N·m, varus
  positive) from the knee moment and the shank's body frames ``(T, 3, 3)`` (x forward, y up the
  shank, z to the model's right; e.g. from a marker cluster); `side` 0 right, 1 left."""
  rot = np.asarray(shank_rot, float)
  if rot.shape != loads.knee_moment.shape + (3,):
    raise ValueError(
      f"shank_rot: expected shape {loads.knee_moment.shape + (3,)} (one frame per sample), "
      f"got {rot.shape}"
    )
  return knee_frontal.adduction_moment(loads.knee_moment, rot, side)
