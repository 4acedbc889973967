"""The knee's frontal plane: the external knee adduction moment and the medial / lateral split
of the knee contact force (3D models only).

**Adduction moment.** With ``M`` the moment the thigh side exerts on the shank about the knee
joint (the intersegmental moment: what the simulator's ``cfrc_int`` and Newton–Euler inverse
dynamics give), the *external* knee adduction moment is the opposite moment's component about
the shank's frontal axis

.. math:: e_s = \\mathrm{medial}_s \\times \\mathrm{up}, \\qquad M_{add} = -M \\cdot e_s,

``up`` the shank's long axis (pointing to the knee) and ``medial`` the shank frame's axis
toward the body's midline (its ``-z`` on the right leg, ``+z`` on the left: the frame's z points
to the model's right), so ``e_s`` is the shank's own forward axis (``+x``) on the right leg and
``-x`` on the left, tilting with the shank. Positive is varus:
a ground reaction force passing medial to the knee, as in healthy stance, gives ``M_add > 0``
(healthy peaks about 2.5–3.5 %BW·height).

**Compartments.** A statically determinate two-compartment model (Schipplein & Andriacchi 1991,
J Orthop Res 9:113; used with muscle forces e.g. by Winby et al. 2009, J Biomech 42:2294): the
tibiofemoral contact force ``F`` (compressive, along the shank) acts at a medial and a lateral
contact point a distance ``d`` (the intercondylar distance) apart, centred on the joint, and the
two forces carry the frontal moment the contact must resist, ``M_c``::

    F_med = F / 2 + M_c / d,    F_lat = F - F_med.

``M_c`` is the external adduction moment less what the muscles crossing the knee resist (the
bone-on-bone moment, as ``F`` is the bone-on-bone force). Where a compartment would pull
(``F / 2 < |M_c| / d``: condylar lift-off) the whole force moves to the other one, so both stay
within ``[0, F]`` and always sum to ``F``; a tensile ``F`` (swing, ``F < 0``) is split equally.
``d`` defaults to 40 mm (:data:`INTERCONDYLAR_DISTANCE`, adult knees' medial–lateral contact
points lie roughly 35–50 mm apart).

Pure array math, ``xp`` = NumPy or ``jax.numpy``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["INTERCONDYLAR_DISTANCE", "frontal_axis", "adduction_moment", "split"]

INTERCONDYLAR_DISTANCE = 0.04  # m, medial-lateral contact point distance of the default split


def frontal_axis(shank_rot, side: int, xp=np):
  """The frontal (anteroposterior) axis ``e_s = medial_s x up`` of a shank, from its body frame.

  Args:
    shank_rot: ``(..., 3, 3)`` body orientation (columns: the body's x forward, y up the shank,
      z toward the model's right, as every body of :mod:`mpipjax.sim.model`).
    side: 0 for the right leg, 1 for the left.
  """
  up, right = shank_rot[..., :, 1], shank_rot[..., :, 2]
  medial = -right if side == 0 else right
  return xp.cross(medial, up)


def adduction_moment(moment_on_shank, shank_rot, side: int, xp=np):
  """External knee adduction moment (N·m, varus positive) from the moment ``(..., 3)`` that the
  thigh side exerts on the shank about the knee."""
  return -xp.sum(moment_on_shank * frontal_axis(shank_rot, side, xp), axis=-1)


def split(contact_force, contact_moment, distance: float = INTERCONDYLAR_DISTANCE, xp=np):
  """Medial and lateral compartment forces ``(F_med, F_lat)`` (N, compressive positive).

  Args:
    contact_force: the compressive knee contact force ``F`` along the shank (N).
    contact_moment: the adduction moment the contact resists ``M_c`` (N·m, varus positive).
    distance: intercondylar distance ``d`` (m), > 0.
  """
  if not float(distance) > 0.0:
    raise ValueError(f"distance: the intercondylar distance must be > 0 m, got {distance!r}")
  f = xp.asarray(contact_force)
  half = 0.5 * f
  medial = xp.where(f > 0, xp.clip(half + xp.asarray(contact_moment) / distance, 0.0, f), half)
  return medial, f - medial
