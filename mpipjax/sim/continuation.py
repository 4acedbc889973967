"""The intact-to-amputee continuation the walker is tuned along.

The *intact* model with, on the prosthesis side, the ankle muscles' force scaled by ``1 - a``, a
position-actuator ankle spring ``a k`` (damping ``a b``) whose ctrl is the offset ``theta_ref``,
and the shank / foot masses blended towards the prosthesis' by ``a``. ``a = 0`` is the intact
walker, ``a = 1`` has no ankle muscles on that side and prosthetic masses; the last tuning stage
moves to ``model.build_model(variant="amputee")``.

``world.make_world(config, continuation_side=side)`` builds the intact world with the spring
(:func:`add_spring`, zero stiffness); :func:`set_continuation` sets ``a`` in place.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco

from mpipjax.sim import model as model_lib
from mpipjax.sim import walker as walker_lib

if TYPE_CHECKING:
  from mpipjax.sim.world import World

__all__ = ["add_spring", "set_continuation", "spring_actuator"]


def _spring_name(side: str) -> str:
  return f"continuation_spring_{side}"


def add_spring(spec: mujoco.MjSpec, config: model_lib.ModelConfig, side: str) -> None:
  """Add the continuation ankle spring on ``side`` (a position actuator, kp = kv = 0)."""
  act = spec.add_actuator()
  act.name = _spring_name(side)
  act.trntype = mujoco.mjtTrn.mjTRN_JOINT
  act.target = f"ankle_angle_{side}"
  act.set_to_position(kp=0.0, kv=0.0)
  act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
  act.ctrlrange = list(config.offset_bounds)


def spring_actuator(model: mujoco.MjModel, side: str) -> int:
  """The continuation spring's actuator id in a compiled model (-1 if absent)."""
  return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, _spring_name(side)))


def set_continuation(tm: World, a: float, base: mujoco.MjModel | None = None) -> None:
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
