"""The tuner's stages: which model each one walks, what it optimises, the start sets.

Stages (``TuneConfig.stages``, run in order, each from the last one's best walker):

* ``intact``: the intact planar model, symmetric reflex multipliers (51 + 26 dims), from a
  published MyoAssist 2D set or a committed file (validates the port);
* ``cont:<a>``: the intact model with the prosthesis-side (right) ankle blended to the spring by
  ``a`` (muscle force x (1 - a), spring a k, masses blended; `continuation.set_continuation`),
  asymmetric reflex multipliers (2 x 51 + 26 dims);
* ``amputee``: the transtibial amputee model (`mpipjax.sim.model`), passive prosthesis
  (offset 0), asymmetric;
* ``robust``: the amputee with the training prosthesis (quasi-passive curve + random offsets
  resampled per stride, `prosthesis.StrideOffsetPolicy`) on its odd rollouts, asymmetric;
* ``frontal:<r>``: the 3D amputee (free root, hip flexion and adduction, capsule feet
  ``FRONTAL_FOOT_WIDTH`` wide; :func:`frontal_world`), passive prosthesis, reflex multipliers
  ``2 x (51 + 9)`` (the sagittal set and the frontal layer, `mpipjax.sim.walker_frontal`), its
  frontal plane held by a spring on both hips' adduction (``FRONTAL_SPRING`` N m/rad) and the
  pelvis assist (``FRONTAL_ASSIST`` N m/rad on roll and yaw), both at ``1 - r`` of full
  strength: a continuation from a planar set (held, ``r = 0``) to a free 3D walker (``r = 1``);
* ``frontal_intact:<r>``: the same on the 3D intact model (symmetric multipliers, 60 + 26 dims).

A stage's search vector is the reflex multipliers (one row shared by both legs when symmetric,
both rows otherwise) followed by the initial-state multipliers (`encode` / `decode`).
"""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Callable
from typing import NamedTuple, cast

import numpy as np

from mpipjax.config import ShapeExcitation
from mpipjax.sim import continuation, engines
from mpipjax.sim import model as M
from mpipjax.sim import walker as W
from mpipjax.sim import walker_frontal as WF
from mpipjax.sim import world as world_lib
from mpipjax.sim.prosthesis import StrideOffsetPolicy
from mpipjax.sim.step import RolloutConfig
from mpipjax.tune.config import TuneConfig, parse_stage

__all__ = [
  "Stage",
  "decode",
  "encode",
  "load_start",
  "make_stage",
  "model_variant",
  "parse_stage",
  "scale_start",
  "set_frontal_spring",
  "with_width",
]


def load_start(path: str) -> W.WalkerParams:
  """A start set: a committed JSON set, or a published MyoAssist 2D text file (its first 77
  multipliers: 51 reflex, shared by both legs, then 26 initial-state)."""
  if path.endswith(".json"):
    with open(path) as f:
      obj = json.load(f)
    return W.WalkerParams(
      np.asarray(obj["reflex"], np.float32), np.asarray(obj["init"], np.float32)
    )
  p = np.loadtxt(path)[: W.N_REFLEX + W.N_INIT]
  return W.WalkerParams(
    np.tile(p[: W.N_REFLEX], (2, 1)).astype(np.float32), p[W.N_REFLEX :].astype(np.float32)
  )


def scale_start(params: W.WalkerParams, spec: str) -> W.WalkerParams:
  """``spec`` "NAME=F,..." multiplies the named reflex multipliers of both legs by F.

  Raises:
    ValueError: a name that is not in ``walker.REFLEX_NAMES``.
  """
  reflex = np.array(params.reflex, np.float32)
  for item in filter(None, spec.split(",")):
    name, _, f = item.partition("=")
    if name not in W.REFLEX_NAMES:
      raise ValueError(
        f"tune.start_scale: unknown reflex parameter {name!r}; see walker.REFLEX_NAMES"
      )
    reflex[..., W.REFLEX_NAMES.index(name)] *= float(f)
  return W.WalkerParams(reflex, params.init)


def encode(params: W.WalkerParams, symmetric: bool) -> np.ndarray:
  """A walker as a (D,) search vector (the legs' mean reflex row when ``symmetric``)."""
  reflex = np.asarray(params.reflex)
  r = reflex.mean(0) if symmetric else reflex.reshape(-1)
  return np.concatenate([r, np.asarray(params.init)]).astype(np.float32)


# The tuner's search space: every multiplier in [lo, hi].
MULTIPLIER_BOUNDS = (0.0, 3.0)


def decode(x: np.ndarray, symmetric: bool, width: int = W.N_REFLEX) -> W.WalkerParams:
  """(..., D) search vectors -> batched WalkerParams with reflex rows of ``width``
  multipliers (51; the 3D walker's 60); multipliers clipped to :data:`MULTIPLIER_BOUNDS`."""
  x = np.clip(np.asarray(x, np.float32), *MULTIPLIER_BOUNDS)
  nr = width if symmetric else 2 * width
  r = x[..., :nr]
  reflex = np.stack([r, r], -2) if symmetric else r.reshape(x.shape[:-1] + (2, width))
  return W.WalkerParams(reflex, x[..., nr:])


# The frontal layer's multipliers a planar set starts the 3D stages with: gains at 0.2 of their
# nominal scales (measured on the committed amputee set, 4 perturbed starts x 8 s: with the
# frontal plane half held, r = 0.5, gains 0 and 0.2 walk every start at 0.97-1.12 m/s, 0.5 and
# 1 fall in 3 of 4; released, r = 1, every start falls within 1.5 s), an upright lean target
# and the foot-placement angle c0_f at 90 deg (neutral adduction; its nominal 80 deg abducts).
FRONTAL_START = np.full(WF.N_FRONTAL, 0.2, np.float32)
FRONTAL_START[WF.FRONTAL_NAMES.index("theta_f_tgt")] = 0.0
FRONTAL_START[WF.FRONTAL_NAMES.index("c0_f")] = 1.5


def with_width(params: W.WalkerParams, width: int) -> W.WalkerParams:
  """``params`` with reflex rows of ``width``: a planar set (51) gets :data:`FRONTAL_START`
  appended for a 3D stage (60); equal widths pass unchanged."""
  reflex = np.asarray(params.reflex, np.float32)
  if reflex.shape[-1] == width:
    return params
  if reflex.shape[-1] == W.N_REFLEX and width == W.N_REFLEX + WF.N_FRONTAL:
    extra = np.broadcast_to(FRONTAL_START, reflex.shape[:-1] + (WF.N_FRONTAL,))
    return W.WalkerParams(np.concatenate([reflex, extra], -1), params.init)
  raise ValueError(
    f"params.reflex: {reflex.shape[-1]} multipliers per leg cannot start a stage of {width} "
    "(a 3D set does not walk a planar stage)"
  )


FRONTAL_FOOT_WIDTH = M.WALKING_3D["foot_width"]  # m, the 3D stages' capsule heel and toe contacts
FRONTAL_SPRING = 2000.0  # N m/rad on each hip's adduction at r = 0 (damping 1/40 s of it)
FRONTAL_ASSIST = 1000.0  # N m/rad on the pelvis's roll and yaw at r = 0


def frontal_world(cfg: TuneConfig, variant: str = "amputee") -> M.ModelConfig:
  """The 3D stages' model (``model.WALKING_3D``): the amputee (or ``variant="intact"``) with a
  free root, hip flexion and adduction, its contact friction as hard as ``cfg.impratio``."""
  return M.ModelConfig(
    variant=variant,
    visual_meshes=False,
    **M.WALKING_3D,
    timestep=cfg.timestep,
    ankle_stiffness=cfg.stiffness,
    torque_limit=cfg.torque_limit,
    impratio=cfg.impratio,
  )


@functools.lru_cache(maxsize=8)
def _model_damping(config: M.ModelConfig) -> np.ndarray:
  return np.array(M.build_model(config).dof_damping)


def set_frontal_spring(tm: world_lib.World, stiffness: float) -> None:
  """Set both hips' adduction spring (N m/rad about adduction 0, and ``stiffness / 40`` N m s/rad
  of damping on top of the model's own) in ``tm.model``, in place; 0 restores the model's
  joints (MyoLeg's damping, no spring)."""
  m = tm.model
  base = _model_damping(tm.model_config)
  for side in M.SIDES:
    j = m.joint(f"hip_adduction_{side}").id
    m.jnt_stiffness[j] = stiffness
    m.qpos_spring[m.jnt_qposadr[j]] = 0.0
    dof = m.jnt_dofadr[j]
    m.dof_damping[dof] = base[dof] + stiffness / 40.0


def model_variant(name: str) -> str:
  """The model a stage walks: ``"intact"`` (intact and continuation stages), ``"amputee"`` or
  ``"amputee_3d"`` (the frontal stages)."""
  kind = parse_stage(name)[0]
  if kind == "frontal":
    return "amputee_3d"
  if kind == "frontal_intact":
    return "intact_3d"
  return "amputee" if kind in ("amputee", "robust") else "intact"


class Stage(NamedTuple):
  """A built stage.

  Attributes:
    name: the stage name (``"cont:0.5"``).
    tm: its tuning model (for ``cont:<a>``, blended to ``a``).
    symmetric: whether both legs share one reflex row in the search vector.
    runner: a ``MujocoEngine`` or ``MjxEngine`` over ``tm``.
    offset_policy: ``robust``: ``(seed, mask) -> StrideOffsetPolicy`` of the training
      prosthesis on the walkers in ``mask``; None where the prosthesis is passive.
    width: reflex multipliers per leg (51; 60 for the 3D stages).
  """

  name: str
  tm: world_lib.World
  symmetric: bool
  runner: engines.MujocoEngine | engines.MjxEngine
  offset_policy: Callable[[int, np.ndarray], StrideOffsetPolicy] | None
  width: int = W.N_REFLEX


def training_prosthesis(cfg: TuneConfig, seed: int, mask=None) -> StrideOffsetPolicy:
  """The ``robust`` stage's training prosthesis under `cfg`: the quasi-passive curve
  (``qp_amplitude``) with its per-stride randomness (``excitation``: ``random_offset`` or a
  random shape of half-range ``shape_amplitude``), within ``offset_bounds``."""
  return StrideOffsetPolicy(
    quasi_passive=cfg.qp_amplitude,
    random=cfg.random_offset if cfg.excitation == "offset" else 0.0,
    bounds=cfg.offset_bounds,
    seed=seed,
    control_dt=cfg.control_dt,
    mask=mask,
    excitation=cfg.excitation,
    shape=ShapeExcitation(amplitude=cfg.shape_amplitude),
  )


def make_stage(name: str, cfg: TuneConfig) -> Stage:
  """Build stage ``name``'s model and rollout runner under ``cfg``.

  The ``mjx`` runner pads every batch to ``max(population x rollouts, 2 x final_rollouts)``
  walkers: one compiled program for the generations, the start and the re-score.
  """
  kind, a = parse_stage(name)
  offset_policy = None
  if kind == "intact":
    tm = world_lib.make_world(
      M.ModelConfig(variant="intact", visual_meshes=False, timestep=cfg.timestep)
    )
    symmetric = True
  elif kind == "cont":
    mc = M.ModelConfig(
      variant="intact",
      visual_meshes=False,
      timestep=cfg.timestep,
      ankle_stiffness=cfg.stiffness,
    )
    tm = world_lib.make_world(mc, continuation_side="r")
    base = copy.deepcopy(tm.model)  # the unblended masses and forces
    continuation.set_continuation(tm, cast(float, a), base)  # parse_stage gives cont a float a
    symmetric = False
  elif kind in ("frontal", "frontal_intact"):
    intact = kind == "frontal_intact"
    tm = world_lib.make_world(frontal_world(cfg, "intact" if intact else "amputee"))
    hold = 1.0 - cast(float, a)  # parse_stage gives the frontal stages their release r
    set_frontal_spring(tm, hold * FRONTAL_SPRING)
    symmetric = intact
  else:
    tm = world_lib.make_world(
      M.ModelConfig(
        variant="amputee",
        visual_meshes=False,
        timestep=cfg.timestep,
        ankle_stiffness=cfg.stiffness,
        torque_limit=cfg.torque_limit,
      )
    )
    symmetric = False
    if kind == "robust":
      offset_policy = lambda seed, mask: training_prosthesis(cfg, seed, mask)
  frontal = kind in ("frontal", "frontal_intact")
  assist = (1.0 - cast(float, a)) * FRONTAL_ASSIST if frontal else 0.0
  rc = RolloutConfig(duration=cfg.duration, control_dt=cfg.control_dt, frontal_assist=assist)
  runner: engines.MujocoEngine | engines.MjxEngine
  if cfg.engine == "mjx":  # after set_continuation: the MJX model copies the blended one
    batch = max(cfg.population * cfg.rollouts, 2 * cfg.final_rollouts)
    runner = engines.MjxEngine(tm, rc, chunk_seconds=cfg.chunk_seconds, batch_size=batch)
  else:
    runner = engines.MujocoEngine(tm, rc, nthread=cfg.threads)
  width = W.N_REFLEX + (WF.N_FRONTAL if frontal else 0)
  return Stage(name, tm, symmetric, runner, offset_policy, width)
