"""Knee loads of walker demonstrations by inverse dynamics, as a gait lab estimates them.

The paper augments its recorded data with knee loads estimated by Newton–Euler inverse dynamics
from force plates (GRF, COP) and motion capture (segment kinematics). ``demos.knee_load =
"inverse_dynamics"`` does the same for the walker's demonstrations (``mpipjax.sim.demos``)
instead of reading the simulator's own knee force:

* **force plates**: each foot's recorded ``grf_x_{s}``, ``grf_z_{s}`` and ``cop_x_{s}`` channels,
  the COP on the floor's surface (``z = 0``);
* **motion capture**: each segment body's COM and orientation and the ankle and knee joint
  centres, reconstructed from the logged physics states (``mj_setState`` + ``mj_kinematics``),
  sampled at the demonstration rate only, accelerations by finite differences
  (:func:`mpipjax.biomech.inverse_dynamics.kinematics`);
* **segment parameters**: masses, COMs and inertias of the model
  (:func:`mpipjax.biomech.inverse_dynamics.segments`);
* **loads**: :func:`mpipjax.biomech.inverse_dynamics.foot_shank`, foot then shank.

The channels it replaces (:data:`ESTIMATED`, both sides), with the meanings of
:mod:`mpipjax.sim.sensors`:

* ``knee_reaction_vertical_{s}``, ``knee_reaction_ap_{s}``, ``knee_reaction_axial_{s}``,
  ``knee_moment_{s}``: the intersegmental knee force and sagittal moment, inverse dynamics alone;
* ``knee_contact_vertical_{s}``, ``knee_contact_axial_{s}``: the inverse-dynamics force plus the
  pull of the muscles crossing the knee, taken from the musculoskeletal model (the simulator's
  muscle tensions, as the paper takes muscle forces from OpenSim; no device measures them):
  ``contact = reaction_ID + (contact_sim - reaction_sim)``, the last term being exactly the muscle
  pull along the channel's direction;
* a 3D model's frontal plane (force plates with ``grf_y_{s}``, ``cop_y_{s}``):
  ``knee_adduction_moment_{s}`` by inverse dynamics, ``knee_contact_adduction_moment_{s}`` the same
  plus the muscles' frontal moment from the model (as their pull above), and
  ``knee_contact_medial_{s}``, ``knee_contact_lateral_{s}`` the two-compartment split of those
  estimates (:mod:`mpipjax.biomech.knee_frontal`).

Every other channel stays the simulator's. :func:`cross_check` reports, per channel, how far
the estimate is from the simulator's own value on the same demonstrations;
:func:`cross_check_walker` simulates the same walkers both ways (``simulate`` is deterministic
for a config) and compares them.

Accuracy (``tests/test_biomech_augment.py``): sampled at every physics step the estimate
reproduces the simulator's forces to 0.04-0.35 % RMS and its moments to ~2 %; with the
simulator's own accelerations at the demonstration samples, to 1e-7 (forces). At the 100 Hz
demonstration rate the finite differences cannot follow a foot landing or leaving between two
samples: on walker demonstrations the vertical knee force is within 1.5-1.7 % RMS of the
simulator's on the prosthetic side and 3-5 % on the intact side (correlation > 0.998), the
knee contact force within 0.5-1.4 %, the AP force and the sagittal moment within 16-21 %
(correlation ~0.98).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import mujoco
import numpy as np

from mpipjax.biomech import inverse_dynamics as ID
from mpipjax.biomech import knee_frontal
from mpipjax.config import KNEE_LOADS  # values of demos.knee_load
from mpipjax.data import Demonstrations
from mpipjax.sim.model import SIDES, ModelLayout

__all__ = [
  "KNEE_LOADS",
  "ESTIMATED",
  "check_knee_load",
  "estimated_channels",
  "knee_loads",
  "with_knee_loads",
  "cross_check",
  "cross_check_walker",
  "WalkerCheck",
]


_REACTION = ("knee_reaction_vertical", "knee_reaction_ap", "knee_reaction_axial", "knee_moment")
_CONTACT = {
  "knee_contact_vertical": "knee_reaction_vertical",
  "knee_contact_axial": "knee_reaction_axial",
}
# the 3D model's frontal plane (mpipjax.biomech.knee_frontal)
_FRONTAL = (
  "knee_adduction_moment",
  "knee_contact_adduction_moment",
  "knee_contact_medial",
  "knee_contact_lateral",
)
ESTIMATED = tuple(f"{c}_{s}" for s in SIDES for c in _REACTION + tuple(_CONTACT) + _FRONTAL)
"""The channels that ``knee_load = "inverse_dynamics"`` estimates (the frontal-plane ones exist
in a 3D model's recordings only)."""

_LATERAL = np.array([0.0, -1.0, 0.0])  # right-pointing lateral axis (sensors' sagittal axis)


def check_knee_load(value: Any, key: str = "knee_load") -> None:
  """Raise a ValueError naming `key` unless `value` is one of :data:`KNEE_LOADS`."""
  if value not in KNEE_LOADS:
    raise ValueError(f"{key}: expected one of {', '.join(map(repr, KNEE_LOADS))}, got {value!r}")


def estimated_channels(names: Sequence[str]) -> tuple[str, ...]:
  """The channels of `names` that inverse dynamics estimates, in :data:`ESTIMATED` order."""
  return tuple(c for c in ESTIMATED if c in names)


class _Capture:
  """Per-sample world kinematics of one side's foot and shank (the motion capture)."""

  def __init__(self, model: mujoco.MjModel, lay: ModelLayout, states: np.ndarray, side: int):
    self.foot, self.shank = ID.segments(model, lay, side)
    d = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    bodies = np.concatenate([self.foot.body_ids, self.shank.body_ids])
    com, rot, ankle, knee, frame = [], [], [], [], []
    for s in states:
      mujoco.mj_setState(model, d, s, spec)
      mujoco.mj_kinematics(model, d)
      com.append(d.xipos[bodies].copy())
      rot.append(d.ximat[bodies].reshape(-1, 3, 3).copy())
      ankle.append(d.xanchor[lay.ankle_jnt[side]].copy())
      knee.append(d.xanchor[lay.knee_jnt[side]].copy())
      frame.append(d.xmat[lay.tibia_body[side]].reshape(3, 3).copy())
    nf = self.foot.body_ids.size
    self.com, self.rot = np.array(com), np.array(rot)
    self.foot_part, self.shank_part = slice(0, nf), slice(nf, None)
    self.ankle, self.knee = np.array(ankle), np.array(knee)
    self.shank_frame = np.array(frame)  # the shank's body frames (a marker cluster's)
    self.axis = self.shank_frame[:, :, 1]  # its long axis, up toward the knee


def knee_loads(
  model: mujoco.MjModel,
  lay: ModelLayout,
  states: np.ndarray,
  samples: np.ndarray,
  names: Sequence[str],
  dt: float,
  start: int = 0,
) -> dict[str, np.ndarray]:
  """Inverse-dynamics estimates of the :data:`ESTIMATED` channels of `samples`.

  Args:
    model, lay: the walker's MuJoCo model and its layout.
    states: ``(S, nstate)`` logged full-physics states (``mjSTATE_FULLPHYSICS``) at the sample
      period `dt`, a walker's whole record.
    samples: ``(T, D)`` channels (`names`) of ``states[start : start + T]``; their
      ``grf_*``, ``cop_x_*`` are the force plates, their knee channels the simulator's.
    dt: sample period (s) of the states and samples.
    start: index of ``samples[0]`` in `states`. The states just before and after the samples
      (where there are some) give the end samples central differences too.

  Returns:
    ``{channel: (T,) estimate}`` for the channels of `names` in :data:`ESTIMATED`.

  Raises:
    ValueError: mismatched shapes, too few states, or missing force-plate channels.
  """
  samples = np.asarray(samples, float)
  states = np.asarray(states, float)
  names = list(names)
  T = samples.shape[0]
  if samples.ndim != 2 or samples.shape[1] != len(names):
    raise ValueError(f"samples: expected (T, {len(names)}), got {samples.shape}")
  if states.ndim != 2 or not (0 <= start and start + T <= states.shape[0]):
    raise ValueError(
      f"states: expected (S, nstate) covering samples {start}..{start + T}, got {states.shape}"
    )
  lo, hi = max(start - 1, 0), min(start + T + 1, states.shape[0])
  if hi - lo < 3:
    raise ValueError(f"states: inverse dynamics needs >= 3 samples, got {hi - lo}")
  keep = slice(start - lo, start - lo + T)
  want = estimated_channels(names)
  out: dict[str, np.ndarray] = {}
  for si, s in enumerate(SIDES):
    if not any(c.endswith(f"_{s}") for c in want):
      continue
    frontal = any(f"{c}_{s}" in want for c in _FRONTAL)
    need = [f"grf_x_{s}", f"grf_z_{s}", f"cop_x_{s}"]
    need += [f"grf_y_{s}", f"cop_y_{s}"] if frontal else []
    missing = [c for c in need if c not in names]
    if missing:
      raise ValueError(f"names: inverse dynamics needs the force-plate channels {missing}")
    col = lambda c: samples[:, names.index(c)]
    cap = _Capture(model, lay, states[lo:hi], si)
    grf = np.zeros((T, 3))
    grf[:, 0], grf[:, 2] = col(f"grf_x_{s}"), col(f"grf_z_{s}")
    cop = np.zeros((T, 3))  # on the floor (z = 0); planar: in the leg's plane
    cop[:, 0], cop[:, 1] = col(f"cop_x_{s}"), cap.ankle[keep, 1]
    if f"grf_y_{s}" in names and f"cop_y_{s}" in names:  # a 3D model's force plates
      grf[:, 1], cop[:, 1] = col(f"grf_y_{s}"), col(f"cop_y_{s}")
    kin = ID.kinematics(cap.com, cap.rot, dt)
    part = lambda sl: ID.Kinematics(*(a[keep, sl] for a in kin))
    loads = ID.foot_shank(
      grf,
      cop,
      cap.foot,
      part(cap.foot_part),
      cap.shank,
      part(cap.shank_part),
      cap.ankle[keep],
      cap.knee[keep],
      gravity=np.array(model.opt.gravity),
    )
    f = loads.knee_force
    est = {
      "knee_reaction_vertical": -f[:, 2],
      "knee_reaction_ap": f[:, 0],
      "knee_reaction_axial": -np.einsum("ti,ti->t", f, cap.axis[keep]),
      "knee_moment": loads.knee_moment @ _LATERAL,
    }
    for c, ref in _CONTACT.items():
      if f"{c}_{s}" in names and f"{ref}_{s}" in names:
        pull = col(f"{c}_{s}") - col(f"{ref}_{s}")  # the simulator's muscle pull
        est[c] = est[ref] + pull
    if frontal:
      kam = ID.knee_adduction_moment(loads, cap.shank_frame[keep], si)
      est["knee_adduction_moment"] = kam
      # the muscles' part of the moment from the musculoskeletal model, as their pull above
      muscles = col(f"knee_contact_adduction_moment_{s}") - col(f"knee_adduction_moment_{s}")
      est["knee_contact_adduction_moment"] = kam + muscles
      axial = est.get("knee_contact_axial", col(f"knee_contact_axial_{s}"))
      med, lat = knee_frontal.split(axial, est["knee_contact_adduction_moment"])
      est["knee_contact_medial"], est["knee_contact_lateral"] = med, lat
    for c, v in est.items():
      if f"{c}_{s}" in want:
        out[f"{c}_{s}"] = v
  return out


def with_knee_loads(
  knee_load: str,
  model: mujoco.MjModel,
  lay: ModelLayout,
  states: np.ndarray,
  samples: np.ndarray,
  names: Sequence[str],
  dt: float,
  start: int = 0,
) -> np.ndarray:
  """`samples` with their knee channels as `knee_load` says (see :func:`knee_loads`).

  ``"simulator"`` returns `samples` unchanged; ``"inverse_dynamics"`` a copy with the
  :data:`ESTIMATED` channels replaced by their inverse-dynamics estimates.
  """
  check_knee_load(knee_load)
  if knee_load == "simulator":
    return samples
  est = knee_loads(model, lay, states, samples, names, dt, start)
  out = np.array(samples, float)
  names = list(names)
  for c, v in est.items():
    out[:, names.index(c)] = v
  return out


def cross_check(
  reference: Demonstrations, estimate: Demonstrations, channels: Sequence[str] | None = None
) -> dict[str, dict[str, float]]:
  """Per channel: the estimate against the reference on the same demonstrations.

  Args:
    reference: the simulator's channels (``knee_load = "simulator"``).
    estimate: the same demonstrations with inverse-dynamics knee loads.
    channels: which (default: the :data:`ESTIMATED` channels present).

  Returns:
    ``{channel: {"rmse", "relative_rmse", "correlation", "reference_rms", "max_abs_error"}}``
    over all samples of all demonstrations pooled; ``relative_rmse`` is the RMSE over the
    reference's RMS.

  Raises:
    ValueError: the two are not the same demonstrations (channels, count, lengths, rate).
  """
  if reference.schema.names != estimate.schema.names:
    raise ValueError("estimate: expected the reference's channels")
  if len(reference) != len(estimate) or not np.array_equal(reference.lengths, estimate.lengths):
    raise ValueError(
      f"estimate: expected the reference's demonstrations (lengths {reference.lengths.tolist()}), "
      f"got lengths {estimate.lengths.tolist()}"
    )
  if reference.sample_rate != estimate.sample_rate:
    raise ValueError("estimate: expected the reference's sample rate")
  names = list(reference.schema.names)
  channels = estimated_channels(names) if channels is None else tuple(channels)
  bad = [c for c in channels if c not in names]
  if bad:
    raise ValueError(f"channels: unknown {bad}")
  ref = np.concatenate(reference.trajectories)
  est = np.concatenate(estimate.trajectories)
  out = {}
  for c in channels:
    r, e = ref[:, names.index(c)], est[:, names.index(c)]
    rmse = float(np.sqrt(np.mean((e - r) ** 2)))
    rms = float(np.sqrt(np.mean(r**2)))
    corr = float(np.corrcoef(r, e)[0, 1]) if np.std(r) > 0 and np.std(e) > 0 else float("nan")
    out[c] = dict(
      rmse=rmse,
      relative_rmse=rmse / rms if rms > 0 else float("nan"),
      correlation=corr,
      reference_rms=rms,
      max_abs_error=float(np.max(np.abs(e - r))),
    )
  return out


class WalkerCheck(NamedTuple):
  """:func:`cross_check_walker`'s result: the per-channel ``report`` (:func:`cross_check`), the
  demonstrations with the simulator's knee loads (``reference``) and with inverse dynamics
  (``estimate``)."""

  report: dict[str, dict[str, float]]
  reference: Demonstrations
  estimate: Demonstrations


def cross_check_walker(config) -> WalkerCheck:
  """Simulate `config` (a ``sim.demos.SimulateConfig``; its ``knee_load`` and ``out`` are
  ignored) with the simulator's knee loads and with inverse dynamics, and :func:`cross_check`
  them. ``simulate`` is deterministic for a config, so both are the same strides."""
  from mpipjax.sim import demos as demos_lib  # sim.demos calls into this module

  base = dataclasses.replace(config, out=None)
  ref = demos_lib.simulate(dataclasses.replace(base, knee_load="simulator"))
  est = demos_lib.simulate(dataclasses.replace(base, knee_load="inverse_dynamics"))
  return WalkerCheck(cross_check(ref, est), ref, est)
