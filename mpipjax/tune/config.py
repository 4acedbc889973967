"""Settings of the walker tuner (`mpipjax.tune`) as frozen dataclasses.

``TuneConfig`` holds every setting of ``experiments/tune_walker.py`` with the same defaults; its
``cost`` section (``TuneCostConfig``) holds the rollout cost's targets and the weights of its
named terms (``TuneCostWeights``, see `mpipjax.tune.cost`). Values are checked when a config is
built: a bad one raises ``ValueError`` naming the field (``tune.population: ...``).

The field types are those `mpipjax.config.from_dict` maps TOML onto, and this module imports
only the standard library and `mpipjax.config_checks` (the value checks it shares with
`mpipjax.config`, itself standard library only), so a config reader can import it without JAX
or MuJoCo:

    cfg = mpipjax.config.from_dict(TuneConfig, {"stages": ["intact"], "population": 8})
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from mpipjax import config_checks as check

# Stage kinds without a parameter; ``cont:<a>`` is the fourth (see `parse_stage`).
STAGE_KINDS = ("intact", "amputee", "robust")
CONT_PREFIX = "cont:"
# ``frontal:<r>``: the 3D amputee with its frontal plane held by the hip-adduction spring and the
# pelvis assist at (1 - r) of full strength (`mpipjax.tune.stages`): r = 1 is released.
FRONTAL_PREFIX = "frontal:"
# ``frontal_intact:<r>``: the same continuation on the 3D intact model (symmetric multipliers).
FRONTAL_INTACT_PREFIX = "frontal_intact:"

DEFAULT_STAGES = ("intact", "cont:0.25", "cont:0.5", "cont:0.75", "cont:1.0", "amputee")


def parse_stage(name: str) -> tuple[str, float | None]:
  """A stage name as ``(kind, a)``: ``"intact"`` -> ``("intact", None)``, ``"cont:0.5"`` ->
  ``("cont", 0.5)``.

  Raises:
    ValueError: an unknown stage, or a continuation level ``a`` that is not a number in [0, 1].
  """
  if name in STAGE_KINDS:
    return name, None
  for prefix, kind, what in (
    (FRONTAL_PREFIX, "frontal", "a release r"),
    (FRONTAL_INTACT_PREFIX, "frontal_intact", "a release r"),
    (CONT_PREFIX, "cont", "a number a"),
  ):
    if isinstance(name, str) and name.startswith(prefix):
      text = name[len(prefix) :]
      try:
        level = float(text)
      except ValueError:
        level = math.nan
      if not 0.0 <= level <= 1.0:
        raise ValueError(
          f"stage {name!r}: expected {prefix}<{what[-1]}> with {what} in [0, 1], got {text!r}"
        )
      return kind, level
  raise ValueError(
    f"stage {name!r}: expected one of {', '.join(STAGE_KINDS)}, cont:<a> (a in [0, 1]), "
    "frontal:<r> or frontal_intact:<r> (r in [0, 1])"
  )


@dataclasses.dataclass(frozen=True)
class TuneCostWeights:
  """Weights of the named terms of the rollout cost (`mpipjax.tune.cost.TERMS`).

  The defaults are the tuner's cost: the five walking terms on, the four realism terms off.

  Attributes:
    alive: per unit of ``1 - t_alive / T`` (falling early).
    distance: per unit of the distance short of ``v_lo T``, as a fraction of it.
    speed_band: per unit of the squared speed outside the band ``[v_lo, v_hi]``, in units of
      ``TuneCostConfig.speed_scale``.
    effort: per unit of the mean squared muscle excitation.
    cadence: per stride/s above ``TuneCostConfig.cadence_max``.
    knee_load: ``--knee-weight`` (w_k): per BW of knee-crossing muscle load above
      ``knee_target``, summed over the legs.
    grf: ``--grf-weight`` (w_g): per BW of foot load above ``grf_target``, summed over the legs.
    asymmetry: ``--asym-weight`` (w_a): per unit of step-length asymmetry above
      ``asym_target``.
    stride_sd: ``--stride-sd-weight`` (w_s): per second of stride-time sd above
      ``stride_sd_target``, summed over the legs.
  """

  alive: float = 100.0
  distance: float = 20.0
  speed_band: float = 10.0
  effort: float = 10.0
  cadence: float = 5.0
  knee_load: float = 0.0
  grf: float = 0.0
  asymmetry: float = 0.0
  stride_sd: float = 0.0

  def __post_init__(self):
    check.finite_number(self, "tune.cost.weights", *(f.name for f in dataclasses.fields(self)))


@dataclasses.dataclass(frozen=True)
class TuneCostConfig:
  """The rollout cost: term weights and the targets the terms measure against.

  Attributes:
    weights: weight of each named term.
    v_lo, v_hi: ``--v-lo`` / ``--v-hi``: the target speed band (m/s); a stage's bar is every
      rollout alive for the whole duration at a speed >= ``v_lo - 0.1``.
    speed_scale: the speed (m/s) outside the band that costs ``weights.speed_band``.
    cadence_max: strides/s above which ``cadence`` costs.
    knee_target: ``--knee-target`` (L_t, BW) of the knee-load term.
    grf_target: ``--grf-target`` (G_t, BW) of the foot-load term.
    asym_target: ``--asym-target`` (A_t, a fraction: 0.2 = 20 %) of the asymmetry term.
    stride_sd_target: ``--stride-sd-target`` (S_t, s) of the stride-time sd term.
    load_percentile: ``--load-percentile``: the percentile of the per-control-step loads over
      the second half of a rollout.
  """

  weights: TuneCostWeights = TuneCostWeights()
  v_lo: float = 1.0
  v_hi: float = 1.4
  speed_scale: float = 0.2
  cadence_max: float = 1.05
  knee_target: float = 4.0
  grf_target: float = 1.3
  asym_target: float = 0.2
  stride_sd_target: float = 0.01
  load_percentile: float = 98.0

  def __post_init__(self):
    p = "tune.cost"
    if not isinstance(self.weights, TuneCostWeights):
      raise ValueError(f"{p}.weights: expected a TuneCostWeights, got {self.weights!r}")
    check.number(self, p, "v_lo", positive=True)
    check.number(self, p, "v_hi", positive=True)
    if not self.v_hi > self.v_lo:
      raise ValueError(f"{p}.v_hi: expected a speed above v_lo ({self.v_lo!r}), got {self.v_hi!r}")
    check.number(self, p, "speed_scale", positive=True)
    for name in ("cadence_max", "knee_target", "grf_target", "asym_target", "stride_sd_target"):
      check.number(self, p, name)
    check.number(self, p, "load_percentile")
    if not self.load_percentile <= 100:
      raise ValueError(
        f"{p}.load_percentile: expected a percentile in [0, 100], got {self.load_percentile!r}"
      )


@dataclasses.dataclass(frozen=True)
class TuneConfig:
  """One run of the staged CMA-ES walker tuner (`mpipjax.tune.run`).

  Attributes:
    start: ``--start``: the initial multipliers, a committed ``.json`` set or a published
      MyoAssist 2D ``.txt`` file (required by `mpipjax.tune.run`).
    start_scale: ``--start-scale``: ``"NAME=F[,NAME=F...]"`` multiplies these reflex
      multipliers (both legs) of the start set by F before the first stage.
    stages: ``--stages``: stage names run in order (``intact``, ``cont:<a>``, ``amputee``,
      ``robust``; see `mpipjax.tune.stages`).
    out_dir: ``--out``: results, progress and checkpoints (required by `mpipjax.tune.run`);
      rerunning with the same directory resumes.
    population: ``--popsize``: CMA-ES candidates per generation (>= 4).
    rollouts: ``--rollouts``: starts per candidate (0 nominal, the others perturbed).
    sigma: ``--sigma``: initial CMA-ES step size (multiplier units).
    duration: ``--duration``: simulated seconds per rollout (T).
    max_generations: ``--max-generations``: generations per stage at most.
    min_generations: ``--min-generations``: generations per stage at least (up to
      ``max_generations``), even once the bar is reached.
    time_budget: ``--time-budget``: stop cleanly after this many seconds of the run.
    threads: ``--threads``: MuJoCo threads of the ``mujoco`` engine (None: one per core).
    engine: ``--engine``: ``mujoco`` (plain-MuJoCo threads, CPU) or ``mjx`` (one batched MJX
      program, for a GPU).
    chunk_seconds: ``--chunk-seconds``: ``mjx``: simulated seconds per jitted chunk.
    timestep: ``--timestep``: physics step (s).
    control_dt: ``--control-dt``: walker control period (s), a multiple of ``timestep``.
    stiffness: ``--stiffness``: prosthesis (and continuation spring) ankle stiffness (N m/rad).
    joint_sd: ``--joint-sd``: sd of the joint-angle perturbation of rollouts 1.. (rad).
    speed_frac: ``--speed-frac``: half-range of their pelvis-speed perturbation (fraction).
    qp_amplitude: ``--qp-amplitude``: ``robust``: the quasi-passive offset curve's amplitude
      (rad).
    random_offset: ``--random-offset``: ``robust``: half-range of the random offsets resampled
      per stride (rad).
    excitation: ``--excitation``: ``robust``: the training prosthesis' per-stride randomness,
      ``"offset"`` (a random constant per stride, ``random_offset``) or ``"shape"`` (a random
      curve shape per stride, as the demonstrations' ``[demos] excitation = "shape"``, at the
      ``config.ShapeExcitation`` defaults but for its amplitude).
    shape_amplitude: ``--shape-amplitude``: ``robust`` with ``excitation = "shape"``: half-range
      of the push-off bump's amplitude around ``qp_amplitude`` (rad).
    offset_bounds: ``--offset-bounds LO,HI``: the prosthesis offset's bounds (rad), as
      ``[world] offset_bounds``.
    torque_limit: ``--torque-limit``: the prosthesis actuator's peak torque (N·m), as
      ``[world] torque_limit``; None: unlimited (the paper's passive prosthesis).
    impratio: ``--impratio``: the 3D stages' frictional-to-normal contact impedance ratio
      (``model.ModelConfig.impratio``; 1, MuJoCo's default, lets loaded feet creep; larger is
      harder friction; only with 3D stages). A continuation walks it up in steps, each run
      starting from the last set.
    cost: the rollout cost (``--v-lo``, ``--v-hi``, ``--*-weight``, ``--*-target``,
      ``--load-percentile``).
    keep_ok: ``--keep-ok``: rank candidates whose rollouts all pass above any that does not.
    seed: ``--seed``: seed of CMA-ES (the rollouts' perturbations follow the generation).
    checkpoint_every: ``--checkpoint-every``: save the CMA-ES state every this many
      generations.
    final_rollouts: ``--final-rollouts``: fresh starts on which a stage's best sample and the
      CMA-ES mean are re-scored at its end (0: no re-score).
  """

  start: str = ""
  start_scale: str = ""
  stages: tuple[str, ...] = DEFAULT_STAGES
  out_dir: str = ""
  population: int = 32
  rollouts: int = 3
  sigma: float = 0.07
  duration: float = 10.0
  max_generations: int = 60
  min_generations: int = 1
  time_budget: float = 1e9
  threads: int | None = None
  engine: Literal["mujoco", "mjx"] = "mujoco"
  chunk_seconds: float = 2.0
  timestep: float = 0.002
  control_dt: float = 0.01
  stiffness: float = 225.0
  joint_sd: float = 0.02
  speed_frac: float = 0.05
  qp_amplitude: float = 0.1
  random_offset: float = 0.05
  excitation: Literal["offset", "shape"] = "offset"
  shape_amplitude: float = 0.05
  offset_bounds: tuple[float, float] = (-0.2, 0.2)
  torque_limit: float | None = None
  impratio: float = 1.0
  cost: TuneCostConfig = TuneCostConfig()
  keep_ok: bool = False
  seed: int = 0
  checkpoint_every: int = 5
  final_rollouts: int = 8

  def __post_init__(self):
    p = "tune"
    for name in ("start", "start_scale", "out_dir"):
      if not isinstance(getattr(self, name), str):
        raise ValueError(f"{p}.{name}: expected a string, got {getattr(self, name)!r}")
    for item in filter(None, self.start_scale.split(",")):
      name, eq, f = item.partition("=")
      try:
        float(f)
      except ValueError:
        eq = ""
      if not (name and eq):
        raise ValueError(
          f"{p}.start_scale: expected NAME=F[,NAME=F...] with numbers F, got {item!r}"
        )
    stages = self.stages
    if isinstance(stages, str) or not isinstance(stages, (tuple, list)) or not stages:
      raise ValueError(f"{p}.stages: expected a non-empty list of stage names, got {stages!r}")
    object.__setattr__(self, "stages", tuple(stages))
    for s in self.stages:
      try:
        parse_stage(s)
      except ValueError as e:
        raise ValueError(f"{p}.stages: {e}") from None
    check.integer(self, p, "population", 4)
    check.integer(self, p, "rollouts", 1)
    check.integer(self, p, "max_generations", 0)
    check.integer(self, p, "min_generations", 0)
    check.integer(self, p, "checkpoint_every", 1)
    check.integer(self, p, "final_rollouts", 0)
    if self.threads is not None:
      check.integer(self, p, "threads", 1)
    if isinstance(self.seed, bool) or not isinstance(self.seed, int):
      raise ValueError(f"{p}.seed: expected an integer, got {self.seed!r}")
    for name in ("sigma", "duration", "time_budget", "chunk_seconds", "timestep", "control_dt"):
      check.number(self, p, name, positive=True)
    for name in (
      "stiffness",
      "joint_sd",
      "speed_frac",
      "qp_amplitude",
      "random_offset",
      "shape_amplitude",
    ):
      check.number(self, p, name)
    if self.excitation not in ("offset", "shape"):
      raise ValueError(f"{p}.excitation: expected 'offset' or 'shape', got {self.excitation!r}")
    b = self.offset_bounds
    if (
      not isinstance(b, (tuple, list))
      or len(b) != 2
      or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in b)
      or not all(math.isfinite(x) for x in b)
      or not b[0] < 0 < b[1]
    ):
      raise ValueError(f"{p}.offset_bounds: expected [lo, hi] with lo < 0 < hi (rad), got {b!r}")
    object.__setattr__(self, "offset_bounds", (float(b[0]), float(b[1])))
    if self.torque_limit is not None:
      check.number(self, p, "torque_limit", positive=True)
    check.number(self, p, "impratio", positive=True)
    if not 1.0 <= self.impratio <= 100.0:
      raise ValueError(f"{p}.impratio: expected a number in [1, 100], got {self.impratio!r}")
    planar = [s for s in self.stages if parse_stage(s)[0] not in ("frontal", "frontal_intact")]
    if self.impratio != 1.0 and planar:
      raise ValueError(
        f"{p}.impratio: only the 3D stages (frontal:<r>, frontal_intact:<r>) walk it; "
        f"{planar} walk the planar world at 1"
      )
    nsub = self.control_dt / self.timestep
    if abs(nsub - round(nsub)) > 1e-6 or round(nsub) < 1:
      raise ValueError(
        f"{p}.control_dt: expected a multiple of timestep ({self.timestep!r}), "
        f"got {self.control_dt!r}"
      )
    if self.engine not in ("mujoco", "mjx"):
      raise ValueError(f"{p}.engine: expected 'mujoco' or 'mjx', got {self.engine!r}")
    if not isinstance(self.keep_ok, bool):
      raise ValueError(f"{p}.keep_ok: expected true or false, got {self.keep_ok!r}")
    if not isinstance(self.cost, TuneCostConfig):
      raise ValueError(f"{p}.cost: expected a TuneCostConfig, got {self.cost!r}")
