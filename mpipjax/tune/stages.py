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
  resampled per stride, `prosthesis.StrideOffsetPolicy`) on its odd rollouts, asymmetric.

A stage's search vector is the reflex multipliers (one row shared by both legs when symmetric,
both rows otherwise) followed by the initial-state multipliers (`encode` / `decode`).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from typing import NamedTuple, cast

import numpy as np

from mpipjax.config import ShapeExcitation
from mpipjax.sim import continuation, engines
from mpipjax.sim import model as M
from mpipjax.sim import walker as W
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


def decode(x: np.ndarray, symmetric: bool) -> W.WalkerParams:
  """(..., D) search vectors -> batched WalkerParams; multipliers clipped to [0, 3]."""
  x = np.clip(np.asarray(x, np.float32), 0.0, 3.0)
  nr = W.N_REFLEX if symmetric else 2 * W.N_REFLEX
  r = x[..., :nr]
  reflex = np.stack([r, r], -2) if symmetric else r.reshape(x.shape[:-1] + (2, W.N_REFLEX))
  return W.WalkerParams(reflex, x[..., nr:])


def model_variant(name: str) -> str:
  """The model a stage walks: ``"intact"`` (intact and continuation stages) or ``"amputee"``."""
  return "amputee" if parse_stage(name)[0] in ("amputee", "robust") else "intact"


class Stage(NamedTuple):
  """A built stage.

  Attributes:
    name: the stage name (``"cont:0.5"``).
    tm: its tuning model (for ``cont:<a>``, blended to ``a``).
    symmetric: whether both legs share one reflex row in the search vector.
    runner: a ``MujocoEngine`` or ``MjxEngine`` over ``tm``.
    offset_policy: ``robust``: ``(seed, mask) -> StrideOffsetPolicy`` of the training
      prosthesis on the walkers in ``mask``; None where the prosthesis is passive.
  """

  name: str
  tm: world_lib.World
  symmetric: bool
  runner: engines.MujocoEngine | engines.MjxEngine
  offset_policy: Callable[[int, np.ndarray], StrideOffsetPolicy] | None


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
  rc = RolloutConfig(duration=cfg.duration, control_dt=cfg.control_dt)
  runner: engines.MujocoEngine | engines.MjxEngine
  if cfg.engine == "mjx":  # after set_continuation: the MJX model copies the blended one
    batch = max(cfg.population * cfg.rollouts, 2 * cfg.final_rollouts)
    runner = engines.MjxEngine(tm, rc, chunk_seconds=cfg.chunk_seconds, batch_size=batch)
  else:
    runner = engines.MujocoEngine(tm, rc, nthread=cfg.threads)
  return Stage(name, tm, symmetric, runner, offset_policy)
