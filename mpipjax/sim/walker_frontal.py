"""The 3D walker's frontal-plane layer after Song & Geyer (2015): hip abductor (HAB) and adductor
(HAD) reflexes, as a pure JAX function beside the sagittal step of :mod:`mpipjax.sim.walker`.

MyoLeg26 has the two muscles per leg the layer drives (``abd_<s>``, ``add_<s>``); the planar
walker leaves them unexcited. Per leg ``s`` (``sign`` +1 right, -1 left), with the trunk's
frontal lean ``theta_f = sign * roll`` (positive: leaning toward that leg's side), the frontal leg
angle ``alpha_f = pi/2 + adduction`` and the stance / swing phases of the sagittal step::

    stance balance  (module 3):  S_HAB += stance * load * max(-P_HAB (theta_f - theta_f0) - D_HAB dtheta_f, 0)
                                 S_HAD += stance * load * max( P_HAD (theta_f - theta_f0) + D_HAD dtheta_f, 0)
    foot placement  (module 6):  alpha_f_tgt = c0_f - c_v,f * v_s - theta_f
                                 S_HAB += (st_sw0 * load_contra + swing) * max( G_HAB (alpha_f - alpha_f_tgt), 0)
                                 S_HAD += (st_sw0 * load_contra + swing) * max(-G_HAD (alpha_f - alpha_f_tgt), 0)

``v_s`` is the pelvis's lateral velocity toward leg ``s``'s side: moving toward a leg's side
places that leg wider. The stance hip abductors hold the pelvis level over the stance leg
(they lift the swing side), the swing hip places the foot under the moving centre of mass.
The structure and the parameters' scales follow the 3D reflex controller of the 2019
Learn-to-Move challenge (osim-rl 3.0.11, ``loco_reflex_song2019.py``: its ``theta_tgt_f``,
``c0_f``, ``cv_f``, ``HAB_3_PG`` ... ``HAD_6_PG``), read for facts; this is an independent
re-implementation. Every tuned value is a multiplier ``m`` near 1: ``value = m * scale +
offset``. The layer has no neural delays (the non-delayed mode, in which the sagittal sets were
tuned) and no sensory noise.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax.sim import walker as walker_lib

__all__ = [
  "FRONTAL_MUSCLES",
  "MYOLEG_FRONTAL",
  "FRONTAL_NAMES",
  "N_FRONTAL",
  "FrontalSensors",
  "frontal_gains",
  "excitation",
]

FRONTAL_MUSCLES = ("HAB", "HAD")
MYOLEG_FRONTAL = {"HAB": "abd", "HAD": "add"}

_DEG = math.pi / 180.0
# name, scale, offset (angles in rad): value = multiplier * scale + offset
_FRONTAL_SPEC = (
  ("theta_f_tgt", 5 * _DEG, 0.0),
  ("c0_f", 20 * _DEG, 60 * _DEG),
  ("cv_f", 10 * _DEG, 0.0),
  ("3_HAB_PG", 10.0, 0.0),
  ("3_HAB_DG", 1.0, 0.0),
  ("6_HAB_PG", 2.0, 0.0),
  ("3_HAD_PG", 2.0, 0.0),
  ("3_HAD_DG", 0.3, 0.0),
  ("6_HAD_PG", 2.0, 0.0),
)
FRONTAL_NAMES = tuple(s[0] for s in _FRONTAL_SPEC)
N_FRONTAL = len(FRONTAL_NAMES)  # 9
assert N_FRONTAL == walker_lib.N_FRONTAL_3D
_SCALE = np.array([s[1] for s in _FRONTAL_SPEC])
_OFFSET = np.array([s[2] for s in _FRONTAL_SPEC])
_SIGN = np.array([1.0, -1.0])  # r, l: a lean / velocity toward the model's right is +1 for r


class FrontalSensors(NamedTuple):
  """What the frontal layer senses (SI units; leg arrays (r, l)).

  trunk_roll: the pelvis's frontal lean, positive toward the model's right (rad); its rate
    trunk_roll_vel (rad/s).
  pelvis_vright: the pelvis's velocity toward the model's right (m/s).
  hip_adduction: per leg, adduction positive (rad).
  """

  trunk_roll: jax.Array
  trunk_roll_vel: jax.Array
  pelvis_vright: jax.Array
  hip_adduction: jax.Array


def frontal_gains(multipliers, xp=jnp):
  """Multipliers (..., 9) -> physical gains and targets (..., 9)."""
  return multipliers * xp.asarray(_SCALE, xp.float32) + xp.asarray(_OFFSET, xp.float32)


def excitation(multipliers, sensors: FrontalSensors, phases: walker_lib.Phases) -> jax.Array:
  """HAB, HAD excitations ``(2, 2)`` (legs r, l x ``FRONTAL_MUSCLES``) in ``[BASE_STIM, 1]``.

  Args:
    multipliers: ``(2, 9)`` per leg (``FRONTAL_NAMES``).
    sensors: this control step's :class:`FrontalSensors`.
    phases: the sagittal step's :class:`~mpipjax.sim.walker.Phases` of the same step.
  """
  g = frontal_gains(jnp.asarray(multipliers, jnp.float32))
  gi = {n: g[:, i] for i, n in enumerate(FRONTAL_NAMES)}
  sign = jnp.asarray(_SIGN, jnp.float32)
  theta = sign * sensors.trunk_roll
  dtheta = sign * sensors.trunk_roll_vel
  v_side = sign * sensors.pelvis_vright
  alpha = 0.5 * math.pi + sensors.hip_adduction
  target = gi["c0_f"] - gi["cv_f"] * v_side - theta
  relu = lambda x: jnp.maximum(x, 0.0)
  stance_gate = phases.stance * phases.load
  swing_gate = phases.st_sw0 * phases.load_contra + phases.swing
  err = theta - gi["theta_f_tgt"]
  hab = stance_gate * relu(-gi["3_HAB_PG"] * err - gi["3_HAB_DG"] * dtheta) + swing_gate * relu(
    gi["6_HAB_PG"] * (alpha - target)
  )
  had = stance_gate * relu(gi["3_HAD_PG"] * err + gi["3_HAD_DG"] * dtheta) + swing_gate * relu(
    -gi["6_HAD_PG"] * (alpha - target)
  )
  stim = jnp.stack([hab, had], axis=1)
  return jnp.clip(walker_lib.BASE_STIM + stim, walker_lib.BASE_STIM, 1.0)
