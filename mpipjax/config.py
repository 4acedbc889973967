"""One config tree: every setting of mpipjax, from TOML files onto frozen dataclasses.

A config file holds the sections of :class:`Config`, each named after a concept of the paper:

    [world]    the simulated amputee: prosthesis spring, damping, offset bounds, torque limit
    [walker]   the committed reflex-walker parameter set and its motor and sensory noise
    [demos]    where demonstrations come from: synthetic strides, walker walks, or a file
    [ip]       the interaction primitive: its channels and the fit (``[ip.fit]``,
               ``[ip.fit.basis]``)
    [filter]   the EnBIP filter (static choices and traced numbers)
    [mpc]      the model-predictive controller, with its cost (``[mpc.cost]``,
               ``[mpc.cost.weights]``)
    [eval]     held-out evaluation: an open-loop stream or the closed-loop walkers (Table 1)
    [tune]     the reflex-walker tuner (``mpipjax.tune``)
    [export]   the frozen controller for the device
    [sweep]    the values a sweep of filter and MPC settings visits
    [gaitlab]  ``mpipjax import``: gait-lab trials' signals onto the demonstrations' channels,
               stride segmentation (``[gaitlab.strides]``), the knee load by inverse dynamics
               (``[gaitlab.inverse_dynamics]``)

Every key has one default, here; the library's own defaults (``enkf.FilterConfig``,
``enkf.default_params``, ``mpc.MPCConfig``, ``mpc.default_params``) read them from these
classes, so the Python API and a TOML file agree. A file only says what differs; ``--set
section.key=value`` overrides are parsed to the field's type; unknown keys and bad values raise
``ValueError`` naming the key. Reading a config imports no JAX: the ``build`` methods import the
library when they are called.

    cfg = load("configs/tiny.toml", overrides=["ip.fit.basis.n_basis=6", "filter.update=sqrt"])
    filter_config, filter_params = cfg.filter.build(model)
    mpc_config, mpc_params = cfg.mpc.build(model)
    save_resolved(cfg, "runs/tiny/config.json")   # what actually ran, next to the results

The resolved config is JSON (TOML has no null); :func:`load` reads it back like a TOML file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from mpipjax import config_checks as check
from mpipjax.tune.config import TuneConfig

# Cost terms of `mpipjax.costs` (literal here so that reading a config needs no JAX).
COST_TERMS = (
  "knee_force_reduction",
  "muscle_force_reduction",
  "knee_force_increase",
  "ankle_symmetry",
  "control_change",
  "control_mahalanobis",
)
# Where the walker demonstrations' knee loads come from (`mpipjax.biomech.augment`).
KNEE_LOADS = ("simulator", "inverse_dynamics")
# Controllers of the closed-loop evaluation (`mpipjax.paper.table1`); passive is the baseline.
CONTROLLERS = (
  "passive",
  "quasi_passive",
  "reactive_ip",
  "best_fixed_knee",
  "best_fixed_muscle",
  "best_fixed_intact_knee",
  "best_fixed_medial_knee",
  "mpip_knee",
  "mpip_muscle",
  "mpip_intact_knee",
  "mpip_medial_knee",
  "mpip_knee_increase",
  "mpip_symmetry",
  "impedance",
)
# The rows of the CPU-default Table 1 before the best-fixed-curve and other cost rows came.
PAPER_CONTROLLERS = (
  "passive",
  "quasi_passive",
  "reactive_ip",
  "mpip_knee",
  "mpip_muscle",
  "impedance",
)


# ---- the simulated world -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WorldConfig:
  """The simulated planar MyoLeg26 transtibial amputee (``mpipjax.sim.model.ModelConfig``).

  The prosthesis ankle is a spring with an offset, ``tau = -k (theta - theta_ref) - b thetadot``,
  clipped to ``[-torque_limit, torque_limit]`` where a limit is set (a motor's peak torque);
  the controllers command ``theta_ref``.

  Attributes:
    spring_stiffness: ``k`` (N·m/rad); ``None`` keeps the stiffness the walker set was tuned on
      (the paper's prosthesis, osim-rl's ``ankleSpring``: 225).
    spring_damping: ``b`` (N·m·s/rad).
    offset_bounds: ``(lo, hi)`` of the spring offset ``theta_ref`` (rad), the actuator's range.
    torque_limit: the actuator's peak torque (N·m), its ``forcerange``; ``None`` is unlimited
      (the passive spring).
  """

  spring_stiffness: float | None = None
  spring_damping: float = 1.0
  offset_bounds: tuple[float, ...] = (-0.2, 0.2)
  torque_limit: float | None = None

  def __post_init__(self):
    if self.spring_stiffness is not None and not (
      math.isfinite(self.spring_stiffness) and self.spring_stiffness > 0
    ):
      raise ValueError(
        f"world.spring_stiffness: expected a positive number of N·m/rad or none, got "
        f"{self.spring_stiffness!r}"
      )
    if not (math.isfinite(self.spring_damping) and self.spring_damping >= 0):
      raise ValueError(
        f"world.spring_damping: expected a finite number >= 0, got {self.spring_damping!r}"
      )
    b = self.offset_bounds
    if len(b) != 2 or not all(math.isfinite(x) for x in b) or not b[0] < b[1]:
      raise ValueError(f"world.offset_bounds: expected [lo, hi] with lo < hi, got {list(b)}")
    if self.torque_limit is not None and not (
      math.isfinite(self.torque_limit) and self.torque_limit > 0
    ):
      raise ValueError(
        f"world.torque_limit: expected a positive number of N·m or none, got {self.torque_limit!r}"
      )

  def model_overrides(self, tuned_stiffness: float) -> dict[str, Any]:
    """Keyword arguments of ``ModelConfig`` for a walker set tuned at `tuned_stiffness`."""
    k = tuned_stiffness if self.spring_stiffness is None else self.spring_stiffness
    return dict(
      ankle_stiffness=float(k),
      ankle_damping=float(self.spring_damping),
      offset_bounds=(float(self.offset_bounds[0]), float(self.offset_bounds[1])),
      torque_limit=None if self.torque_limit is None else float(self.torque_limit),
    )


@dataclasses.dataclass(frozen=True)
class WalkerSection:
  """The reflex walker (Song & Geyer 2015) that plays the human.

  Human variability (``mpipjax.sim.walker.WalkerNoise``; all 0: the deterministic walker):
  ``motor_noise`` and ``sensory_noise`` are Ornstein-Uhlenbeck processes of correlation time
  ``noise_tau``, one per muscle and per reflex input, drawn per walker from ``noise_seed`` and the
  walker's index (the same walkers meet the same noise under every controller).

  Attributes:
    params: committed parameter set, ``mpipjax/data/walker_<params>.json`` (tuned by
      ``mpipjax.tune`` for one MuJoCo version; its metadata say which), or the path of a set
      file the tuner wrote (``*.json``; e.g. a 3D set under ``experiments/results/tune3d/``).
    motor_noise: sd of the signal-dependent (multiplicative) noise on every muscle excitation,
      ``u' = clip(u (1 + motor_noise n), 0, 1)`` (e.g. 0.1: 10 % of the excitation).
    sensory_noise: sd of the additive noise on every reflex input in its SI unit (joint and
      trunk angles rad, rates rad/s, positions m, velocities m/s, foot loads body weights,
      muscle forces F/F_max).
    noise_tau: correlation time of both noises (s); 0: white at the walker's control rate.
    noise_seed: seed of the noise.
  """

  params: str = "amputee"
  motor_noise: float = 0.0
  sensory_noise: float = 0.0
  noise_tau: float = 0.0
  noise_seed: int = 0

  def __post_init__(self):
    if not self.params:
      raise ValueError(
        "walker.params: expected the name of a committed walker set or a set file, got ''"
      )
    for name in ("motor_noise", "sensory_noise", "noise_tau"):
      v = getattr(self, name)
      if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"walker.{name}: expected a finite number >= 0, got {v!r}")

  def noise(self):
    """The walker's noise (``mpipjax.sim.walker.WalkerNoise``; for ``RolloutConfig.noise``)."""
    from mpipjax.sim.walker import WalkerNoise

    return WalkerNoise(
      motor=float(self.motor_noise),
      sensory=float(self.sensory_noise),
      tau=float(self.noise_tau),
      seed=int(self.noise_seed),
    )


# ---- demonstrations and the IP -------------------------------------------------------------


# Excitations of the training prosthesis (`mpipjax.sim.prosthesis.StrideOffsetPolicy`).
EXCITATIONS = ("offset", "shape")


@dataclasses.dataclass(frozen=True)
class ShapeExcitation:
  """The ``"shape"`` excitation of the training prosthesis (``[demos.shape]``): at every
  prosthetic heel strike, independent random parameters of the stride's offset curve

      theta_ref(phi) = clip(A b(phi; m, w) + (1 - ramp(phi)) s_st + ramp(phi) s_sw + n(phi), lo, hi)

  with the push-off bump ``b(phi; m, w) = -exp(-((phi - m) / w)^2)``, ``A = A_qp +
  U(-amplitude, amplitude)`` (A_qp: ``demos.quasi_passive``), ``m = 0.5 + U(-timing, timing)``,
  ``w = 0.07 exp(U(-log_width, log_width))``, ``s_st ~ U(-stance, stance)``, ``s_sw ~
  U(-swing, swing)`` and ``ramp`` a raised cosine from 0 to 1 over ``toe_off -+ transition /
  2``. ``knots`` K >= 1 adds slow noise ``n`` within the stride: piecewise linear through K + 1
  knots ~ U(-knot_amplitude, knot_amplitude), the first equal to the previous stride's last
  (``mpipjax.sim.prosthesis``); K = 0: ``n = 0``.

  The mean curve over draws is ``A_qp`` times the bump averaged over the timing and width
  jitter (exactly the quasi-passive ``A_qp c(phi)`` with ``timing = log_width = 0``) wherever
  the bounds do not clip; ``prosthesis.shape_mean_curve`` computes it. At the defaults it peaks
  at -0.0939 rad (A_qp = 0.1: 6 % shallower, slightly wider; at most 0.0061 rad from
  ``A_qp c(phi)``), and the bounds (-0.2, 0.2) clip 6 % of the strides somewhere, which moves the
  mean by at most 0.0007 rad.

  The defaults were measured (``experiments/excitation_variance.py``, 16 walkers x 30 s): no
  walker fell (as with the ``"offset"`` excitation), and the control weights' top principal
  direction holds 46 % of their variance (``"offset"``: 93 %, nearly all a uniform shift).
  The amplitude's range reaches a cancelled push-off (A = 0).

  Attributes:
    amplitude: half-range of the push-off bump's amplitude around A_qp (rad).
    timing: half-range of the bump centre's shift (gait phase), < 0.5.
    log_width: half-range of the log of the bump width's factor.
    stance: half-range of the early-stance level (rad).
    swing: half-range of the swing level (rad).
    toe_off: gait phase of the stance-to-swing ramp's midpoint, in (0, 1).
    transition: the ramp's width in gait phase; ``toe_off -+ transition / 2`` lies in [0, 1].
    knots: segments of the within-stride noise (0: none).
    knot_amplitude: half-range of the noise's knots (rad); > 0 needs ``knots`` >= 1.
  """

  amplitude: float = 0.1
  timing: float = 0.03
  log_width: float = 0.3
  stance: float = 0.05
  swing: float = 0.06
  toe_off: float = 0.6
  transition: float = 0.1
  knots: int = 0
  knot_amplitude: float = 0.0

  def __post_init__(self):
    names = ("amplitude", "timing", "log_width", "stance", "swing", "knot_amplitude")
    check.finite(self, "demos.shape", *names, "toe_off", "transition")
    check.nonnegative(self, "demos.shape", *names)
    if isinstance(self.knots, bool) or not isinstance(self.knots, (int, np.integer)):
      raise ValueError(f"demos.shape.knots: expected an integer >= 0, got {self.knots!r}")
    check.nonnegative(self, "demos.shape", "knots")
    if not self.timing < 0.5:
      raise ValueError(f"demos.shape.timing: expected a value < 0.5, got {self.timing!r}")
    if not 0.0 < self.toe_off < 1.0:
      raise ValueError(f"demos.shape.toe_off: expected a phase in (0, 1), got {self.toe_off!r}")
    half = self.transition / 2
    if not (self.transition > 0 and self.toe_off - half >= 0 and self.toe_off + half <= 1):
      raise ValueError(
        f"demos.shape.transition: expected > 0 with toe_off -+ transition / 2 in [0, 1], got "
        f"{self.transition!r} (toe_off {self.toe_off!r})"
      )
    if self.knot_amplitude > 0 and self.knots == 0:
      raise ValueError(
        f"demos.shape.knot_amplitude: {self.knot_amplitude!r} needs knots >= 1, got knots = 0"
      )


@dataclasses.dataclass(frozen=True)
class DemosConfig:
  """Where the training demonstrations come from.

  Attributes:
    source: ``"synthetic"`` (gait-like strides, ``mpipjax.synthetic.cyclic_demos``),
      ``"walker"`` (the reflex walker with the training prosthesis, ``mpipjax.sim.demos``) or
      ``"file"`` (a demonstrations NPZ, ``path``).
    path: the NPZ of ``source = "file"``.
    seed: seed of the strides (synthetic) or of the walkers' starts and random offsets.
    excitation: what the training prosthesis varies from stride to stride (walker):
      ``"offset"`` (the paper's: one random offset per stride, ``random_offset``,
      ``random_knots``) or ``"shape"`` (the push-off bump's amplitude, timing and width and the
      stance and swing levels, ``[demos.shape]``; ``random_offset`` is then unused).
    random_offset: half-range of the training prosthesis's random offsets (rad): one constant
      per stride (``random_knots = 0``) or a piecewise-linear curve of ``random_knots`` segments.
    random_knots: see ``random_offset`` (``excitation = "offset"`` only).
    shape: the ``"shape"`` excitation's ranges (:class:`ShapeExcitation`).
    quasi_passive: amplitude of the training prosthesis's push-off offset curve (rad; walker).
    walkers: walkers in parallel (walker), each from a perturbed start.
    duration: simulated seconds per walker (walker).
    knee_load: where the walker's knee-load channels come from (walker): ``"simulator"`` (the
      simulator's own intersegmental knee force and moment) or ``"inverse_dynamics"`` (estimated,
      as the paper does and a gait lab would, by Newton–Euler inverse dynamics of foot and shank
      from the recorded GRF and COP and the segments' kinematics sampled at the demonstration
      rate, finite differences; ``mpipjax.biomech.augment``). It replaces
      ``knee_reaction_{vertical,ap,axial}_{r,l}`` and ``knee_moment_{r,l}``, and
      ``knee_contact_{vertical,axial}_{r,l}`` as that force plus the model's muscle pull; every
      other channel stays the simulator's. ``augment.cross_check_walker`` measures the
      difference.
    engine: the walker demonstrations' engine (walker): "mujoco" (plain MuJoCo threads) or
      "mjx" (one batched MJX program on a GPU; simulator knee loads only).
    n_demos: strides (synthetic).
    mean_length: mean stride length in samples (synthetic).
    noise: sensor noise relative to each channel's peak (synthetic).
  """

  source: Literal["synthetic", "walker", "file"] = "synthetic"
  path: str = ""
  seed: int = 0
  excitation: Literal["offset", "shape"] = "offset"
  random_offset: float = 0.05
  random_knots: int = 0
  shape: ShapeExcitation = ShapeExcitation()
  quasi_passive: float = 0.1
  walkers: int = 8
  duration: float = 30.0
  knee_load: Literal["simulator", "inverse_dynamics"] = "simulator"
  engine: Literal["mujoco", "mjx"] = "mujoco"
  n_demos: int = 20
  mean_length: int = 100
  noise: float = 0.01

  def __post_init__(self):
    check.positive(self, "demos", "walkers", "duration", "n_demos", "mean_length")
    check.nonnegative(self, "demos", "random_offset", "random_knots", "quasi_passive", "noise")
    check.finite(self, "demos", "random_offset", "quasi_passive", "duration", "noise")
    if self.excitation not in EXCITATIONS:
      raise ValueError(
        f"demos.excitation: expected one of {', '.join(map(repr, EXCITATIONS))}, "
        f"got {self.excitation!r}"
      )
    if not isinstance(self.shape, ShapeExcitation):
      raise ValueError(f"demos.shape: expected a ShapeExcitation, got {type(self.shape).__name__}")
    if self.engine == "mjx" and self.knee_load != "simulator":
      raise ValueError(
        f"demos.knee_load: {self.knee_load!r} needs the MuJoCo engine's recorded states; "
        "with demos.engine = 'mjx' the knee loads are the simulator's"
      )
    if self.excitation == "shape" and self.random_knots:
      raise ValueError(
        f"demos.random_knots: {self.random_knots} is for excitation = 'offset'; the shape "
        "excitation's within-stride noise is demos.shape.knots"
      )
    if self.source == "file" and not self.path:
      raise ValueError("demos.path: source = 'file' needs the path of a demonstrations NPZ")
    if self.knee_load not in KNEE_LOADS:
      raise ValueError(
        f"demos.knee_load: expected one of {', '.join(map(repr, KNEE_LOADS))}, "
        f"got {self.knee_load!r}"
      )
    if self.knee_load != "simulator" and self.source != "walker":
      raise ValueError(
        f"demos.knee_load: {self.knee_load!r} needs source = 'walker' (the walker's recorded "
        f"states), got source = {self.source!r}"
      )


@dataclasses.dataclass(frozen=True)
class BasisConfig:
  """Static choice of basis (``mpipjax.basis``).

  Attributes:
    kind: "vonmises" (periodic, for gait), "gaussian" or "polynomial".
    n_basis: number of basis functions per channel.
    width: Gaussian std `h` in phase units, or von Mises concentration `kappa`. `None` picks a
      default from the spacing of the centres (Gaussian: `h` = spacing; von Mises:
      `kappa` so that neighbouring bumps cross at about 0.6). Unused by polynomials.
  """

  kind: Literal["gaussian", "vonmises", "polynomial"] = "vonmises"
  n_basis: int = 10
  width: float | None = None

  def __post_init__(self):
    kinds = ("gaussian", "vonmises", "polynomial")
    if self.kind not in kinds:
      raise ValueError(f"basis.kind: expected one of {kinds}, got {self.kind!r}")
    if (
      not isinstance(self.n_basis, (int, np.integer))
      or isinstance(self.n_basis, bool)
      or self.n_basis < 1
    ):
      raise ValueError(f"basis.n_basis: expected a positive integer, got {self.n_basis!r}")
    if self.kind == "polynomial" and self.n_basis > 16:
      raise ValueError(
        f"basis.n_basis: polynomial bases support at most 16 terms, got {self.n_basis}"
      )
    if self.width is not None and not (np.isfinite(self.width) and self.width > 0):
      raise ValueError(f"basis.width: expected a positive number or None, got {self.width!r}")


@dataclasses.dataclass(frozen=True)
class FitConfig:
  """Static fit settings (``mpipjax.primitives.fit``).

  Attributes:
    basis: which basis (kind, count, width).
    ridge: per-sample ridge `lam` of the least-squares fit (the penalty is `lam T_n`).
    shrinkage: added to the diagonal of `Sigma`, relative to its mean diagonal per channel
      (keeps the prior invertible with fewer demos than weights).
    noise_factor: `R_d` = residual MSE of channel `d` times this factor.
    noise_floor: lower bound on `R_d` relative to the variance of channel `d` (a perfectly
      fitted channel must not get zero noise).
    bound_margin: bounds widen by this fraction of their range on each side.
    cyclic: the behaviour repeats (gait): phase wraps from 1 to 0.
  """

  basis: BasisConfig = BasisConfig()
  ridge: float = 1e-6
  shrinkage: float = 1e-4
  noise_factor: float = 1.0
  noise_floor: float = 1e-6
  bound_margin: float = 0.0
  cyclic: bool = True

  def __post_init__(self):
    if not isinstance(self.basis, BasisConfig):
      raise ValueError(f"basis: expected a BasisConfig, got {type(self.basis).__name__}")
    for name in ("ridge", "shrinkage", "noise_floor", "bound_margin"):
      v = getattr(self, name)
      if not (np.isfinite(v) and v >= 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    if not (np.isfinite(self.noise_factor) and self.noise_factor > 0):
      raise ValueError(f"noise_factor: expected a positive number, got {self.noise_factor!r}")


@dataclasses.dataclass(frozen=True)
class IPConfig:
  """The interaction primitive: which demonstration channels it models, and how it is fitted.

  Attributes:
    channels: channel names, in this order (empty: every channel of the demonstrations).
      ``muscle_groups_{r,l}`` (the summed tensions of the paper's six muscle groups on one side)
      are derived from the walker's ``group_*`` channels.
    fit: the fit (``[ip.fit]``, ``[ip.fit.basis]``).
  """

  channels: tuple[str, ...] = ()
  fit: FitConfig = FitConfig()


# ---- filter and MPC ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FilterSection:
  """The EnBIP filter: the static ``enkf.FilterConfig`` and the traced ``enkf.FilterParams``.

  Attributes:
    ensemble_size: members `E`; none means one per demonstration (the paper's choice). With
      ``init = "demos"`` it must be none or the number of demonstrations.
    init: "demos" (members are the demonstration weights) or "prior" (`E` draws of the prior).
    update: "sqrt" (deterministic square-root update, what the device runs) or "stochastic"
      (perturbed observations).
    noise_scale: multiplies the fitted observation noise.
    phase_process_noise: `q` of the predict step; 0 makes the predict deterministic, which the
      device runtime requires (it never samples).
    initial_phase_mean, initial_phase_std: the members' initial phases; a walk that starts
      mid-stride needs a spread (0.25 finds any phase).
    phase_velocity_std_scale: scales the prior spread of the phase velocities.
    wrap_pull: how far a member's phase is pulled back towards the ensemble across the wrap.
    seed: PRNG seed of the initial ensemble.
  """

  ensemble_size: int | None = None
  init: Literal["demos", "prior"] = "demos"
  update: Literal["stochastic", "sqrt"] = "sqrt"
  noise_scale: float = 1.0
  phase_process_noise: float = 0.0
  initial_phase_mean: float = 0.0
  initial_phase_std: float = 0.0
  phase_velocity_std_scale: float = 1.0
  wrap_pull: float = 0.25
  seed: int = 0

  _PARAMS = (
    "noise_scale",
    "phase_process_noise",
    "initial_phase_mean",
    "initial_phase_std",
    "phase_velocity_std_scale",
    "wrap_pull",
  )

  def __post_init__(self):
    if self.ensemble_size is not None and self.ensemble_size < 2:
      raise ValueError(
        f"filter.ensemble_size: expected an integer >= 2 or none, got {self.ensemble_size!r}"
      )
    check.finite(self, "filter", *self._PARAMS)
    check.nonnegative(
      self,
      "filter",
      "noise_scale",
      "phase_process_noise",
      "initial_phase_std",
      "phase_velocity_std_scale",
    )
    check.fraction(self, "filter", "wrap_pull")

  def param_values(self) -> dict[str, float]:
    """The traced numbers by ``enkf.FilterParams`` field."""
    return {k: getattr(self, k) for k in self._PARAMS}

  def filter_config(self):
    """The static ``enkf.FilterConfig``."""
    from mpipjax import enkf

    return enkf.FilterConfig(ensemble_size=self.ensemble_size, init=self.init, update=self.update)

  def build(self, model):
    """``(enkf.FilterConfig, enkf.FilterParams)`` for `model` (its fitted observation noise)."""
    from mpipjax import enkf

    return self.filter_config(), enkf.default_params(model, **self.param_values())


@dataclasses.dataclass(frozen=True)
class CostWeights:
  """Weights `alpha_l` of the built-in cost terms (``mpipjax.costs``); 0 switches a term off.

  The default is the paper's knee-force reduction with a small control-change penalty;
  ``control_mahalanobis`` (the squared Mahalanobis distance of the control weights from the
  demonstrated ones, ``costs.control_prior``) is off.
  """

  knee_force_reduction: float = 1.0
  muscle_force_reduction: float = 0.0
  knee_force_increase: float = 0.0
  ankle_symmetry: float = 0.0
  control_change: float = 0.1
  control_mahalanobis: float = 0.0

  def __post_init__(self):
    check.finite(self, "mpc.cost.weights", *COST_TERMS)
    check.nonnegative(self, "mpc.cost.weights", *COST_TERMS)

  def as_dict(self) -> dict[str, float]:
    """The non-zero weights (a zero-weight term needs no channels)."""
    return {k: v for k, v in to_dict(self).items() if v != 0.0}


@dataclasses.dataclass(frozen=True)
class CostSection:
  """The MPC cost: term weights (``[mpc.cost.weights]``) and the channels each term uses.

  Attributes:
    weights: term weights.
    knee_channels: channel(s) of the knee-force terms (reduction and increase).
    muscle_channels: channel(s) of the muscle-force term.
    prosthesis_ankle: prosthesis ankle angle channel of the symmetry term, or none.
    intact_ankle: intact ankle angle channel of the symmetry term, or none.
    control: the control channel(s) the MPC optimises.
    symmetry_shift: phase shift of the intact ankle (half a cycle).
  """

  weights: CostWeights = CostWeights()
  knee_channels: tuple[str, ...] = ("knee_force",)
  muscle_channels: tuple[str, ...] = ("muscle_force",)
  prosthesis_ankle: str | None = "ankle_angle"
  intact_ankle: str | None = None
  control: tuple[str, ...] = ("ankle_offset",)
  symmetry_shift: float = 0.5

  def cost_config(self):
    """The static ``costs.CostConfig``."""
    from mpipjax import costs

    return costs.CostConfig(
      knee_channels=self.knee_channels,
      muscle_channels=self.muscle_channels,
      prosthesis_ankle=self.prosthesis_ankle,
      intact_ankle=self.intact_ankle,
      control=self.control,
      symmetry_shift=self.symmetry_shift,
    )


@dataclasses.dataclass(frozen=True)
class MPCSection:
  """The MPC: the static ``mpc.MPCConfig``, the traced ``mpc.MPCParams`` and the cost.

  Attributes:
    prediction: "conditional" (Gaussian conditional) or "paper" (raw cross-covariance).
    n_candidates: `K` candidate starts solved in parallel.
    iterations: `T` projected-gradient iterations per candidate.
    optimizer: the projected gradient's steps: an optax optimiser ("adam" or "sgd"), or "fista"
      (accelerated, step 1/L from the Hessian, Newton polish; ``mpc.box_qp_fista``).
    quadrature_order, quadrature_panels: Gauss–Legendre nodes per panel and panels per horizon
      piece of the non-quadratic terms.
    grid_size: phases of the predicted trajectories returned over the signal horizon.
    unroll: ``lax.scan`` unroll of the solver loop (speed only).
    control_subspace: 0: the control weights move freely in their box; `r >= 1`: only along
      the `r` principal directions of the prior's control-weight covariance.
    signal_horizon, control_horizon: `H_x`, `H_u` in phase units, in (0, 1].
    learning_rate: `eta`, the first step as a fraction of the box width.
    final_learning_rate: the last step's rate relative to `eta` (exponential decay).
    shrinkage: shrinkage of the posterior covariance toward its diagonal, in [0, 1].
    ridge: ridge on the diagonal relative to each channel's mean weight variance.
    prior_blend: weight of the IP prior covariance in the covariance blend, in [0, 1].
    mahalanobis_floor: floor on the eigenvalues of the prior control-weight covariance, relative
      to the largest, in [0, 1] (``costs.control_prior``; the Mahalanobis term and the trust
      region).
    mahalanobis_ridge: ridge on that covariance relative to its largest eigenvalue, >= 0.
    trust_region: hard trust region: the control weights stay within this Mahalanobis radius of
      the prior mean (in prior standard deviations), enforced by the projection; 0 = off. > 0
      also switches the static ``mpc.MPCConfig.use_trust_region`` on.
    cost: the cost (``[mpc.cost]``, ``[mpc.cost.weights]``).
  """

  prediction: Literal["conditional", "paper"] = "conditional"
  n_candidates: int = 32
  iterations: int = 200
  optimizer: Literal["adam", "sgd", "fista"] = "adam"
  quadrature_order: int = 8
  quadrature_panels: int = 4
  grid_size: int = 50
  unroll: int = 1
  control_subspace: int = 0
  signal_horizon: float = 0.25
  control_horizon: float = 0.25
  learning_rate: float = 0.1
  final_learning_rate: float = 1e-2
  shrinkage: float = 0.1
  ridge: float = 1e-6
  prior_blend: float = 0.5
  mahalanobis_floor: float = 1e-3
  mahalanobis_ridge: float = 0.0
  trust_region: float = 0.0
  cost: CostSection = CostSection()

  _STATIC = (
    "prediction",
    "n_candidates",
    "iterations",
    "optimizer",
    "quadrature_order",
    "quadrature_panels",
    "grid_size",
    "unroll",
    "control_subspace",
  )
  _PARAMS = (
    "signal_horizon",
    "control_horizon",
    "learning_rate",
    "final_learning_rate",
    "shrinkage",
    "ridge",
    "prior_blend",
    "mahalanobis_floor",
    "mahalanobis_ridge",
    "trust_region",
  )

  def __post_init__(self):
    check.positive(
      self,
      "mpc",
      "n_candidates",
      "iterations",
      "quadrature_order",
      "quadrature_panels",
      "grid_size",
      "unroll",
    )
    check.nonnegative(self, "mpc", "control_subspace", "ridge", "mahalanobis_ridge", "trust_region")
    check.finite(self, "mpc", *self._PARAMS)
    for name in ("signal_horizon", "control_horizon"):
      v = getattr(self, name)
      if not 0.0 < v <= 1.0:
        raise ValueError(f"mpc.{name}: expected a phase horizon in (0, 1], got {v!r}")
    check.positive(self, "mpc", "learning_rate", "final_learning_rate")
    check.fraction(self, "mpc", "shrinkage", "prior_blend", "mahalanobis_floor")

  def static_values(self) -> dict[str, Any]:
    """The static fields by ``mpc.MPCConfig`` field (the cost apart)."""
    return {k: getattr(self, k) for k in self._STATIC}

  def param_values(self) -> dict[str, float]:
    """The traced numbers by ``mpc.MPCParams`` field (cost weights and scales apart)."""
    return {k: getattr(self, k) for k in self._PARAMS}

  def mpc_config(self):
    """The static ``mpc.MPCConfig``."""
    from mpipjax import mpc

    return mpc.MPCConfig(
      cost=self.cost.cost_config(), use_trust_region=self.trust_region > 0, **self.static_values()
    )

  def build(self, model, weights: Mapping[str, float] | None = None):
    """``(mpc.MPCConfig, mpc.MPCParams)`` for `model`; `weights` (term name -> weight) replace
    ``[mpc.cost.weights]`` (Table 1's knee and muscle rows each set their own term)."""
    from mpipjax import mpc

    config = self.mpc_config()
    w = self.cost.weights.as_dict() if weights is None else dict(weights)
    return config, mpc.default_params(model, config, w, **self.param_values())


# ---- evaluation, export, sweep -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """Held-out evaluation: an open-loop synthetic stream, or closed-loop walkers (Table 1).

  Attributes:
    mode: "stream" (a frozen controller open loop on a held-out synthetic walk) or
      "closed_loop" (controllers drive the prosthesis of simulated walkers).
    seed: seed of the stream, or of the walkers' perturbed starts (same seed: same walkers for
      every controller).
    n_cycles, length, offset, noise: the stream's strides, samples per stride, control offset
      and sensor noise.
    dropout: probability that an observed channel is missing at a tick (stream).
    nan_rate: probability that an observed value is NaN at a tick (stream).
    observed: channels the device reads (stream); empty means the model's "observed" group.
    controllers: the closed-loop controllers (Table 1's rows); "passive" is the baseline.
    walkers: walkers in parallel.
    duration: simulated seconds per walker.
    prosthesis_every: a prosthesis tick every this many walker control steps (10 ms).
    passive_offset: the passive controller's constant offset (rad).
    engine: "mujoco" (plain MuJoCo in threads, CPU) or "mjx" (one batched float64 MJX program
      per chunk, for GPUs).
    chunk_seconds: simulated seconds per jitted chunk (mjx).
    lds_strides: strides per walker for the local dynamic stability (walkers with fewer
      counted strides are left out).
  """

  mode: Literal["stream", "closed_loop"] = "stream"
  seed: int = 101
  n_cycles: int = 5
  length: int = 100
  offset: float = 0.0
  noise: float = 0.01
  dropout: float = 0.0
  nan_rate: float = 0.0
  observed: tuple[str, ...] = ()
  controllers: tuple[str, ...] = PAPER_CONTROLLERS
  walkers: int = 8
  duration: float = 20.0
  prosthesis_every: int = 2
  passive_offset: float = 0.0
  engine: Literal["mujoco", "mjx"] = "mujoco"
  chunk_seconds: float = 1.0
  lds_strides: int = 12

  def __post_init__(self):
    check.positive(
      self,
      "eval",
      "n_cycles",
      "length",
      "walkers",
      "duration",
      "prosthesis_every",
      "chunk_seconds",
      "lds_strides",
    )
    check.nonnegative(self, "eval", "noise")
    check.finite(self, "eval", "offset", "noise", "passive_offset", "duration")
    check.fraction(self, "eval", "dropout", "nan_rate")
    bad = [c for c in self.controllers if c not in CONTROLLERS]
    if bad:
      raise ValueError(f"eval.controllers: unknown {bad}; valid: {list(CONTROLLERS)}")
    if "passive" not in self.controllers:
      raise ValueError("eval.controllers: 'passive' is the baseline of the paired differences")


@dataclasses.dataclass(frozen=True)
class YardstickConfig:
  """The best-fixed-curve search (``mpipjax.eval.best_curve``): CMA-ES over a five-number family
  of offset curves, each candidate walking ``walkers`` training walkers in closed loop.

  Attributes:
    walkers: training walkers per candidate (their own starts: ``seed``).
    duration: simulated seconds per training walk.
    seed: seed of the training walkers' starts and of CMA-ES; must differ from ``eval.seed``
      (the evaluation walkers exist to report, never to choose).
    population: candidates per CMA-ES generation (walked together in one run).
    generations: CMA-ES generations after the start.
    sigma: CMA-ES's initial step in the search space (``best_curve.decode``'s units).
    per: the search minimises the cost per "stride" or per "second".
    engine: "mujoco" (threads, CPU) or "mjx" (GPU) for the training walks.
    identify_directions: principal control directions of Table 1's identification table
      (``mpipjax.eval.identification``; 0: no table), measured on the same training walkers.
    identify_step: the identification's step along each direction (rad RMS of the curve).
  """

  walkers: int = 8
  duration: float = 12.0
  seed: int = 300
  population: int = 12
  generations: int = 12
  sigma: float = 0.5
  per: Literal["stride", "second"] = "stride"
  engine: Literal["mujoco", "mjx"] = "mujoco"
  identify_directions: int = 3
  identify_step: float = 0.03

  def __post_init__(self):
    check.positive(self, "yardstick", "walkers", "duration", "generations", "sigma")
    check.positive(self, "yardstick", "identify_step")
    check.nonnegative(self, "yardstick", "identify_directions")
    check.finite(self, "yardstick", "duration", "sigma", "identify_step")
    if not (isinstance(self.population, int) and self.population >= 2):
      raise ValueError(f"yardstick.population: expected an int >= 2, got {self.population!r}")


@dataclasses.dataclass(frozen=True)
class ExportConfig:
  """``mpipjax export``: the frozen controller for the device (``export.freeze``).

  Attributes:
    observed: channels the device reads (``step(obs)`` takes them in this order); empty means
      the model's "observed" group.
    control_rate: control ticks per second on the device; none is the demonstrations' rate.
    sensor_gate: values further than this many trained ranges outside the trained range are
      treated as unobserved.
    command_margin: the command range is the trained range widened by this fraction of it.
    observe_command: feed the previous command to the filter as the control channel's
      observation.
    relock: the device runtime watches its lock on the gait (innovations, phase velocity,
      gaps) and re-locks by itself, sending the safe command (the IP's mean control over the
      stride) while unlocked; with it, an export of a cyclic model needs
      ``filter.initial_phase_std >= 0.05`` so that it finds the phase from any start.
  """

  observed: tuple[str, ...] = ()
  control_rate: float | None = None
  sensor_gate: float = 5.0
  command_margin: float = 0.0
  observe_command: bool = False
  relock: bool = True

  def __post_init__(self):
    if self.control_rate is not None and not (
      math.isfinite(self.control_rate) and self.control_rate > 0
    ):
      raise ValueError(
        f"export.control_rate: expected a positive number of Hz, got {self.control_rate!r}"
      )
    if not self.sensor_gate > 0:
      raise ValueError(f"export.sensor_gate: expected a positive number, got {self.sensor_gate!r}")
    check.nonnegative(self, "export", "command_margin")
    check.finite(self, "export", "command_margin")


# Sweep settings that change shapes (looped) and those that are traced (vmapped in one call).
SWEEP_SHAPE_KEYS = ("n_basis", "width_scale", "ensemble_size", "control_every")
SWEEP_TRACED_KEYS = (
  "noise_scale",
  "phase_process_noise",
  "wrap_pull",
  "signal_horizon",
  "knee_weight",
  "muscle_weight",
  "control_change",
)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
  """The values a sweep of filter and MPC settings visits (``mpipjax.paper.sweep``).

  Every other setting (demonstrations, IP channels, basis kind, filter, MPC solver, cost
  channels) comes from the rest of the tree.

  Attributes:
    holdout: fraction of strides (the last ones) held out for evaluation.
    observe_fraction: fraction of each held-out stride observed before forecasting.
    n_basis, width_scale, ensemble_size (0: one member per demonstration), control_every:
      shape-changing settings, looped.
    noise_scale, phase_process_noise, wrap_pull, signal_horizon, knee_weight, muscle_weight,
      control_change: traced settings, vmapped per shape group, in batches that fit the memory.
    memory_gb: the memory one batch may take on each device, in GB (a CPU host is one device,
      however many host devices XLA is told to form); 0: 60% of what is free when the group
      starts (the host's MemAvailable, an accelerator's limit less what is in use).
    batch_size: (setting, held-out stride) pairs per batch; 0: the most that fit ``memory_gb``.
  """

  holdout: float = 0.25
  observe_fraction: float = 0.4
  n_basis: tuple[int, ...] = (8, 12)
  width_scale: tuple[float, ...] = (1.0,)
  ensemble_size: tuple[int, ...] = (0,)
  control_every: tuple[int, ...] = (1, 2)
  noise_scale: tuple[float, ...] = (0.5, 1.0, 2.0)
  phase_process_noise: tuple[float, ...] = (1e-10,)
  wrap_pull: tuple[float, ...] = (0.25,)
  signal_horizon: tuple[float, ...] = (0.2, 0.3)
  knee_weight: tuple[float, ...] = (1.0,)
  muscle_weight: tuple[float, ...] = (0.0,)
  control_change: tuple[float, ...] = (0.1,)
  memory_gb: float = 0.0
  batch_size: int = 0

  def __post_init__(self):
    if not (isinstance(self.batch_size, int) and self.batch_size >= 0):
      raise ValueError(
        f"sweep.batch_size: expected an integer >= 0 (0: planned from the memory), got "
        f"{self.batch_size!r}"
      )
    if not (math.isfinite(self.memory_gb) and self.memory_gb >= 0):
      raise ValueError(
        f"sweep.memory_gb: expected a finite number of GB >= 0 (0: from the free memory), got "
        f"{self.memory_gb!r}"
      )
    for k in SWEEP_SHAPE_KEYS + SWEEP_TRACED_KEYS:
      v = getattr(self, k)
      if not v:
        raise ValueError(f"sweep.{k}: needs at least one value")
      if not all(math.isfinite(x) for x in v):
        raise ValueError(f"sweep.{k}: expected finite values, got {list(v)}")
    if not 0 < self.holdout < 1:
      raise ValueError(f"sweep.holdout: expected a fraction in (0, 1), got {self.holdout}")
    if not 0 < self.observe_fraction < 1:
      raise ValueError(
        f"sweep.observe_fraction: expected a fraction in (0, 1), got {self.observe_fraction}"
      )
    if any(v < 1 for v in self.n_basis):
      raise ValueError(f"sweep.n_basis: values must be integers >= 1, got {list(self.n_basis)}")
    if any(v < 1 for v in self.control_every):
      raise ValueError(
        f"sweep.control_every: values must be integers >= 1, got {list(self.control_every)}"
      )
    if any(v < 0 for v in self.ensemble_size) or any(v == 1 for v in self.ensemble_size):
      raise ValueError(
        f"sweep.ensemble_size: values must be 0 (one member per demonstration) or >= 2, got "
        f"{list(self.ensemble_size)}"
      )
    for k in SWEEP_TRACED_KEYS + ("width_scale",):
      if any(v < 0 for v in getattr(self, k)):
        raise ValueError(f"sweep.{k}: values must be >= 0, got {list(getattr(self, k))}")
    if any(v == 0 for v in self.width_scale):
      raise ValueError(f"sweep.width_scale: values must be > 0, got {list(self.width_scale)}")
    if any(not 0 < h <= 1 for h in self.signal_horizon):
      raise ValueError(
        f"sweep.signal_horizon: values must lie in (0, 1], got {list(self.signal_horizon)}"
      )
    if any(v > 1 for v in self.wrap_pull):
      raise ValueError(f"sweep.wrap_pull: values must lie in [0, 1], got {list(self.wrap_pull)}")


# ---- gait-lab import -----------------------------------------------------------------------


# Groups of the demonstrations' channels (`mpipjax.data.GROUPS`; literal so no import cycle).
CHANNEL_GROUPS = ("observed", "latent", "control")


@dataclasses.dataclass(frozen=True)
class ImportChannel:
  """One channel of the imported demonstrations (a ``[[gaitlab.channels]]`` table).

  ``value = scale * convert(signal, source_unit -> unit)``: the trial's signal ``source`` in
  its unit (the file's, or ``source_unit``), converted to ``unit`` and multiplied by ``scale``.

  Attributes:
    name: the channel's name in the demonstrations (what ``ip.channels`` and the cost name).
    group: "observed" (a sensor the device has), "latent" (no device measures it) or
      "control" (the prosthesis command).
    source: the trial's signal: a C3D point coordinate ``<label>_x`` / ``_y`` / ``_z``, an
      analog channel ``<label>``, a force-plate signal ``fp<k>_force_z`` (``_moment_``,
      ``_cop_``), a ``.mot`` / ``.sto`` or CSV column, or an inverse-dynamics result
      (``knee_force_id_vertical_<side>``, ``[gaitlab.inverse_dynamics]``).
    unit: the channel's unit in the demonstrations (SI: N, m, rad, N·m, ...).
    source_unit: the signal's unit where the file states none or states it wrongly; empty: the
      file's.
    scale: multiplies the converted signal (e.g. -1 to flip a sign convention).
  """

  name: str = ""
  group: Literal["observed", "latent", "control"] = "observed"
  source: str = ""
  unit: str = ""
  source_unit: str = ""
  scale: float = 1.0

  def __post_init__(self):
    if not self.name:
      raise ValueError("gaitlab.channels: a channel needs a name, got ''")
    if not self.source:
      raise ValueError(f"gaitlab.channels: channel {self.name!r} needs a source signal, got ''")
    if self.group not in CHANNEL_GROUPS:
      raise ValueError(
        f"gaitlab.channels: channel {self.name!r} group: expected one of {CHANNEL_GROUPS}, got "
        f"{self.group!r}"
      )
    if not (math.isfinite(self.scale) and self.scale != 0):
      raise ValueError(
        f"gaitlab.channels: channel {self.name!r} scale: expected a finite non-zero number, got "
        f"{self.scale!r}"
      )


@dataclasses.dataclass(frozen=True)
class StrideSegmentation:
  """How imported trials are cut into strides (``[gaitlab.strides]``).

  A stride runs from one heel strike of ``side`` to the next, both samples included (as
  ``mpipjax.biomech.strides.segment`` cuts). Heel strikes come from the file's gait events (C3D
  ``EVENT`` "Foot Strike" of the side's context) or from the vertical force of the side's foot
  (``force``): a heel strike is the first sample above ``threshold`` after at least
  ``min_swing`` s below ``off_threshold`` (``mpipjax.biomech.events``, hysteresis).

  Attributes:
    events: "file" (the file's events; an error where it has none), "force" (the ``force``
      signal) or "auto" (the file's events where it has them, else the force).
    side: "r" or "l": whose heel strikes cut the strides.
    force: signal of that foot's vertical ground reaction force or insole load (its unit is
      converted to N); empty: no force segmentation.
    threshold: force (N) above which a foot is in contact: a heel strike.
    off_threshold: force (N) below which the contact ends, <= ``threshold``.
    min_stance, min_swing: contact and swing runs shorter than this (s) are not gait events.
    min_stride, max_stride: strides shorter or longer than this (s) are left out (counted in
      the import's summary).
  """

  events: Literal["auto", "file", "force"] = "auto"
  side: Literal["r", "l"] = "r"
  force: str = ""
  threshold: float = 20.0
  off_threshold: float = 10.0
  min_stance: float = 0.1
  min_swing: float = 0.1
  min_stride: float = 0.2
  max_stride: float = 3.0

  def __post_init__(self):
    check.finite(self, "gaitlab.strides", "threshold", "off_threshold", "max_stride")
    check.nonnegative(self, "gaitlab.strides", "off_threshold", "min_stance", "min_swing")
    check.nonnegative(self, "gaitlab.strides", "min_stride")
    if not 0 <= self.off_threshold <= self.threshold:
      raise ValueError(
        f"gaitlab.strides.off_threshold: expected 0 <= off_threshold <= threshold "
        f"({self.threshold!r} N), got {self.off_threshold!r}"
      )
    if not self.min_stride < self.max_stride:
      raise ValueError(
        f"gaitlab.strides.max_stride: expected > min_stride ({self.min_stride!r} s), got "
        f"{self.max_stride!r}"
      )


@dataclasses.dataclass(frozen=True)
class KneeInverseDynamics:
  """The knee load of imported trials by Newton–Euler inverse dynamics of foot and shank
  (``[gaitlab.inverse_dynamics]``; ``mpipjax.gaitlab.knee_load``), for trials without a
  simulator's knee force: from one foot's GRF and COP and the knee, ankle, heel and toe
  markers. Each point is three signals ``[x, y, z]`` of a right-handed lab frame whose vertical
  axis is ``up``. The segments' masses, centres of mass and radii of gyration are fractions of
  the body mass and of the segment lengths (defaults: Winter's anthropometric table).

  It adds, for ``side`` s, the signals ``knee_force_id_vertical_<s>`` (compressive, N),
  ``knee_force_id_{x,y,z}_<s>`` (the force the thigh exerts on the shank, z up) and
  ``knee_moment_id_sagittal_<s>`` (N·m), which ``[[gaitlab.channels]]`` can map.

  Attributes:
    enabled: compute the knee load.
    side: "r" or "l": the foot on the force plate.
    body_mass: kg.
    up: "z" (C3D labs) or "y" (OpenSim: x forward, y up, z right).
    grf: ground reaction force on the foot, three signals (N after unit conversion).
    cop: centre of pressure, three signals (m).
    knee, ankle: knee and ankle joint centres, three signals each (m).
    heel, toe: heel and toe markers, three signals each (m): the foot's long axis.
    cop_threshold: below this vertical force (N) the COP is undefined; the ankle centre is used.
    marker_cutoff: cutoff (Hz) of a zero-lag 4th-order Butterworth low-pass (scipy's
      ``filtfilt``) on the four points before they are differentiated, as gait labs filter
      markers (6 Hz is usual); 0: unfiltered.
    foot_mass, shank_mass: segment masses as fractions of ``body_mass``.
    foot_com: the foot's COM as a fraction of the heel -> toe distance.
    shank_com: the shank's COM as a fraction of the knee -> ankle distance.
    foot_gyration, shank_gyration: radius of gyration about the COM (transverse axes) as a
      fraction of the segment length; the long axis' inertia is neglected.
  """

  enabled: bool = False
  side: Literal["r", "l"] = "r"
  body_mass: float = 75.0
  up: Literal["z", "y"] = "z"
  grf: tuple[str, ...] = ()
  cop: tuple[str, ...] = ()
  knee: tuple[str, ...] = ()
  ankle: tuple[str, ...] = ()
  heel: tuple[str, ...] = ()
  toe: tuple[str, ...] = ()
  cop_threshold: float = 20.0
  marker_cutoff: float = 0.0
  foot_mass: float = 0.0145
  shank_mass: float = 0.0465
  foot_com: float = 0.5
  shank_com: float = 0.433
  foot_gyration: float = 0.475
  shank_gyration: float = 0.302

  POINTS = ("grf", "cop", "knee", "ankle", "heel", "toe")

  def __post_init__(self):
    names = ("body_mass", "cop_threshold", "marker_cutoff", "foot_mass", "shank_mass")
    check.finite(self, "gaitlab.inverse_dynamics", *names)
    check.positive(self, "gaitlab.inverse_dynamics", "body_mass", "foot_mass", "shank_mass")
    check.nonnegative(self, "gaitlab.inverse_dynamics", "cop_threshold", "marker_cutoff")
    check.fraction(self, "gaitlab.inverse_dynamics", "foot_com", "shank_com")
    check.fraction(self, "gaitlab.inverse_dynamics", "foot_gyration", "shank_gyration")
    if self.enabled:
      for p in self.POINTS:
        v = getattr(self, p)
        if len(v) != 3:
          raise ValueError(
            f"gaitlab.inverse_dynamics.{p}: expected three signals [x, y, z], got {list(v)}"
          )


@dataclasses.dataclass(frozen=True)
class GaitlabConfig:
  """``mpipjax import``: gait-lab trials (C3D, OpenSim ``.mot`` / ``.sto``, CSV) into
  demonstrations (``mpipjax.gaitlab``).

  Attributes:
    channels: the demonstrations' channels, in order, each mapped from a trial signal
      (``[[gaitlab.channels]]``, :class:`ImportChannel`).
    rate: resample every trial to this rate (Hz) by linear interpolation; none keeps the
      trials' own rate (they must then share one).
    force_plate_sign: multiplies C3D force-plate forces and moments: ezc3d reports the load
      on the plate, the subject receives its opposite (-1); 1 where the file stores the
      reaction.
    strides: stride segmentation (``[gaitlab.strides]``).
    inverse_dynamics: the knee load by inverse dynamics (``[gaitlab.inverse_dynamics]``).
  """

  channels: tuple[ImportChannel, ...] = ()
  rate: float | None = None
  force_plate_sign: float = -1.0
  strides: StrideSegmentation = StrideSegmentation()
  inverse_dynamics: KneeInverseDynamics = KneeInverseDynamics()

  def __post_init__(self):
    if self.rate is not None and not (math.isfinite(self.rate) and self.rate > 0):
      raise ValueError(f"gaitlab.rate: expected a positive number of Hz or none, got {self.rate!r}")
    if self.force_plate_sign not in (-1.0, 1.0):
      raise ValueError(f"gaitlab.force_plate_sign: expected -1 or 1, got {self.force_plate_sign!r}")
    names = [c.name for c in self.channels]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
      raise ValueError(f"gaitlab.channels: duplicate channel names {dup}")


# ---- the root ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Config:
  """Every setting of one run (the root of a ``configs/*.toml`` file).

  Attributes:
    name: run name; results go to ``out_dir/name``.
    out_dir: root directory of results.
    seed: seed of the controllers' PRNG keys in closed loop.
    x64: run JAX in float64 (the device runtime always computes in float64).
    threads: MuJoCo threads of the plain-MuJoCo engine (none: every core).
    world, walker, demos, ip, filter, mpc, eval, yardstick, tune, export, sweep, gaitlab: the
      sections.
  """

  name: str = "default"
  out_dir: str = "runs"
  seed: int = 0
  x64: bool = True
  threads: int | None = None
  world: WorldConfig = WorldConfig()
  walker: WalkerSection = WalkerSection()
  demos: DemosConfig = DemosConfig()
  ip: IPConfig = IPConfig()
  filter: FilterSection = FilterSection()
  mpc: MPCSection = MPCSection()
  eval: EvalConfig = EvalConfig()
  yardstick: YardstickConfig = YardstickConfig()
  tune: TuneConfig = TuneConfig()
  export: ExportConfig = ExportConfig()
  sweep: SweepConfig = SweepConfig()
  gaitlab: GaitlabConfig = GaitlabConfig()

  def __post_init__(self):
    if not self.name or os.sep in self.name:
      raise ValueError(f"name: expected a run name without {os.sep!r}, got {self.name!r}")
    if self.threads is not None and self.threads < 1:
      raise ValueError(
        f"threads: expected a positive number of threads or none, got {self.threads!r}"
      )

  @property
  def run_dir(self) -> str:
    """Where this run's results go: ``out_dir/name``."""
    return os.path.join(self.out_dir, self.name)


# ---- generic mapping -------------------------------------------------------------------------


def _hints(cls) -> dict[str, Any]:
  return typing.get_type_hints(cls)


def _type_name(tp) -> str:
  origin = typing.get_origin(tp)
  if origin is Literal:
    return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
  if origin in (typing.Union, types.UnionType):
    return " or ".join(_type_name(a) for a in typing.get_args(tp))
  if origin is tuple:
    args = typing.get_args(tp)
    return f"list of {_type_name(args[0])}" if args else "list"
  if tp is type(None):
    return "none"
  if dataclasses.is_dataclass(tp):
    return f"table [{typing.cast(type, tp).__name__}]"  # a section's class, not an instance
  return getattr(tp, "__name__", str(tp))


def _coerce(value, tp, key: str):
  """`value` (from TOML/JSON) as type `tp`, or a ValueError naming `key`."""
  origin = typing.get_origin(tp)
  if dataclasses.is_dataclass(tp):
    if not isinstance(value, dict):
      raise ValueError(f"{key}: expected a table ({_type_name(tp)}), got {value!r}")
    return from_dict(tp, value, prefix=key)
  if origin in (typing.Union, types.UnionType):
    args = typing.get_args(tp)
    if value is None and type(None) in args:
      return None
    errors = []
    for a in args:
      if a is type(None):
        continue
      try:
        return _coerce(value, a, key)
      except ValueError as e:
        errors.append(str(e))
    raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
  if origin is Literal:
    if value in typing.get_args(tp) and type(value) in {type(a) for a in typing.get_args(tp)}:
      return value
    raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
  if origin is tuple:
    if not isinstance(value, (list, tuple)):
      raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    args = typing.get_args(tp)
    item = args[0] if args else Any
    return tuple(_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value))
  if tp is Any:
    return value
  if tp is bool:
    if isinstance(value, bool):
      return value
  elif tp is int:
    if isinstance(value, int) and not isinstance(value, bool):
      return value
  elif tp is float:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
      return float(value)
  elif tp is str:
    if isinstance(value, str):
      return value
  elif tp is type(None):
    if value is None:
      return None
  else:
    raise ValueError(f"{key}: unsupported config type {tp!r}")
  raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def from_dict(cls, data: dict, prefix: str = ""):
  """Build the frozen dataclass `cls` from a nested dict; missing keys take the defaults.

  Raises:
    ValueError: an unknown key (the message lists the valid keys), a value of the wrong type, or
      a value the dataclass itself rejects (prefixed with the section).
  """
  if not isinstance(data, dict):
    raise ValueError(f"{prefix or 'config'}: expected a table, got {data!r}")
  hints = _hints(cls)
  fields = [f.name for f in dataclasses.fields(cls)]
  kwargs = {}
  for k, v in data.items():
    key = f"{prefix}.{k}" if prefix else k
    if k not in fields:
      raise ValueError(
        f"unknown config key {key!r}; valid keys"
        f"{' in [' + prefix + ']' if prefix else ''}: {fields}"
      )
    kwargs[k] = _coerce(v, hints[k], key)
  try:
    return cls(**kwargs)
  except ValueError as e:
    raise ValueError(_qualified(str(e), prefix, fields)) from None


def _qualified(message: str, prefix: str, fields: Sequence[str]) -> str:
  """`message` of a section's own check, with the key spelled out from the root."""
  if not prefix:
    return message
  last = prefix.rsplit(".", 1)[-1]
  head = message.split(":", 1)[0]
  if head == prefix or head.startswith(prefix + "."):  # already spelled from the root
    return message
  if head.startswith(last + "."):  # "basis.kind: ..." in [ip.fit.basis]
    return prefix[: len(prefix) - len(last)] + message
  if head in fields:  # "ridge: ..." in [ip.fit]
    return f"{prefix}.{message}"
  return f"{prefix}: {message}"


def to_dict(cfg) -> dict:
  """A config dataclass as a nested JSON-able dict (tuples become lists)."""
  out = {}
  for f in dataclasses.fields(cfg):
    v = getattr(cfg, f.name)
    if dataclasses.is_dataclass(v):
      v = to_dict(v)
    elif isinstance(v, tuple):
      v = [to_dict(x) if dataclasses.is_dataclass(x) else x for x in v]
    out[f.name] = v
  return out


def parse_override(text: str) -> tuple[list[str], Any]:
  """`"fit.basis.n_basis=12"` -> `(["fit", "basis", "n_basis"], 12)`.

  The value is read as a TOML value when it is one (numbers, booleans, quoted strings, lists);
  otherwise it is a bare string; `none`/`null` is None.
  """
  if "=" not in text:
    raise ValueError(f"--set {text!r}: expected key.sub=value")
  key, raw = text.split("=", 1)
  key, raw = key.strip(), raw.strip()
  if not key or any(not part for part in key.split(".")):
    raise ValueError(f"--set {text!r}: empty key")
  if raw.lower() in ("none", "null"):
    return key.split("."), None
  try:
    value = tomllib.loads(f"v = {raw}")["v"]
  except tomllib.TOMLDecodeError:
    value = raw
  return key.split("."), value


def _apply(data: dict, path: list[str], value, cls) -> None:
  """Set `data[path] = value` after checking that every part of `path` names a field."""
  node, tp = data, cls
  for i, part in enumerate(path):
    key = ".".join(path[: i + 1])
    if not dataclasses.is_dataclass(tp):
      raise ValueError(f"--set {'.'.join(path)}: {'.'.join(path[:i])!r} is not a table")
    fields = [f.name for f in dataclasses.fields(tp)]
    if part not in fields:
      section = ".".join(path[:i])
      raise ValueError(
        f"unknown config key {key!r}; valid keys"
        f"{' in [' + section + ']' if section else ''}: {fields}"
      )
    tp = _hints(tp)[part]
    if i == len(path) - 1:
      if dataclasses.is_dataclass(tp):
        raise ValueError(
          f"--set {key}: is a table; set one of its keys {[f.name for f in dataclasses.fields(tp)]}"
        )
      node[part] = value
    else:
      node = node.setdefault(part, {})
      if not isinstance(node, dict):
        raise ValueError(f"{key}: expected a table")


def load(path: str | os.PathLike | None = None, overrides: Sequence[str] = (), cls=Config):
  """Read a TOML (or resolved JSON) config, apply `--set` overrides, build `cls`.

  Args:
    path: `configs/*.toml` or a resolved `config.json`; `None` uses only defaults.
    overrides: `"key.sub=value"` strings, applied in order after the file.
    cls: the root dataclass.
  """
  data: dict = {}
  if path is not None:
    path = os.fspath(path)
    if not os.path.isfile(path):
      raise ValueError(f"config: no such file {path!r}")
    with open(path, "rb") as f:
      raw = f.read()
    try:
      data = json.loads(raw) if path.endswith(".json") else tomllib.loads(raw.decode())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
      raise ValueError(
        f"config {path!r}: not valid {'JSON' if path.endswith('.json') else 'TOML'} ({e})"
      ) from None
  for text in overrides:
    keys, value = parse_override(text)
    _apply(data, keys, value, cls)
  return from_dict(cls, data)


def load_onto(base, overrides: Sequence[str] = ()):
  """`base` (a config dataclass, e.g. an experiment's ``default_config()``) with `overrides`."""
  data = to_dict(base)
  for text in overrides:
    keys, value = parse_override(text)
    _apply(data, keys, value, type(base))
  return from_dict(type(base), data)


def save_resolved(cfg, path: str | os.PathLike) -> str:
  """Write the resolved config as JSON (readable by `load`). Returns the path."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    json.dump(to_dict(cfg), f, indent=2, sort_keys=False)
    f.write("\n")
  return os.fspath(path)
