"""A planar muscle-reflex walking controller after Song & Geyer (2015), as a pure JAX step.

The human of the simulated world. Ten reflex modules per leg (stance: positive force feedback on
GLU, VAS, SOL, FDL, a knee-hyperextension guard, trunk balance gated by load, contralateral
copies; swing: leg-angle tracking, knee flexion, damping, late-swing braking and positioning),
a per-leg stance/swing state machine driven by foot load, and a supraspinal layer that places
the foot:

    alpha     = phi_hip - phi_knee / 2                                   (leg angle, body frame)
    alpha_tgt = alpha_0 - C_d (x_pelvis - x_foot_c) - C_v (v_pelvis - v_foot_c) - theta_trunk

The structure, the 51 reflex parameters and their scales follow the public MyoAssist port
(neumovelab/myoassist, ``reflex_ctrl.py``, Apache-2.0); this is an independent re-implementation,
read for facts and numbers. Every tuned value is a dimensionless multiplier ``m`` near 1 with a
fixed scale and offset in code: ``value = m * scale + offset``.

Angles follow Song & Geyer: ``phi_hip = pi - hip_flexion``, ``phi_knee = pi + knee_angle``
(``pi`` straight), ``phi_ankle = pi/2 - ankle_angle``, trunk pitch ``theta`` positive forward.

Neural delays are ring buffers of the raw sensor vector and of the module outputs, read at a
fixed number of control steps back (``WalkerConfig.delayed``); in the non-delayed mode, which the
published parameter sets were tuned in, every delay is zero control steps.

On an amputee (``WalkerConfig.prosthesis_side``) the prosthetic side has no ankle muscles: their
force feedback reads zero, their excitations are zero, and that leg's stance/swing phase comes
from the prosthetic foot's load. The walker reacts to the prosthesis only through what it senses
(foot load, joint angles, trunk pitch): no trajectory is hard-coded.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections import deque
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

LEGS = ("r", "l")
# Song-Geyer muscle groups of the planar 22-muscle model, and their MyoLeg26 actuator stems.
MUSCLES = ("HFL", "GLU", "HAM", "RF", "VAS", "BFSH", "GAS", "SOL", "TA", "FDL", "EDL")
MYOLEG_MUSCLES = {
  "HFL": "iliopsoas",
  "GLU": "glutmax",
  "HAM": "hamstrings",
  "RF": "rectfem",
  "VAS": "vasti",
  "BFSH": "bifemsh",
  "GAS": "gastroc",
  "SOL": "soleus",
  "TA": "tibant",
  "FDL": "fdl",
  "EDL": "edl",
}
ANKLE_MUSCLES = ("GAS", "SOL", "TA", "FDL", "EDL")
# Muscles whose normalised force F / F_max is fed back (WalkerSensors.muscle_force columns).
FORCE_FEEDBACK = ("GLU", "VAS", "SOL", "GAS", "HAM", "FDL")
# Contralateral afferent copies used by module 4.
AFFERENT_COPIES = ("HFL", "GLU", "HAM", "RF")

BASE_STIM = 0.01  # minimal excitation of every muscle
CONTACT_LOAD = 0.1  # foot load (body weights) above which a foot is in contact

_DEG = math.pi / 180.0

# name, scale, offset: value = multiplier * scale + offset (angles in rad).
_REFLEX_SPEC = (
  ("theta_tgt", 10 * _DEG, 0.0),
  ("alpha_0", 20 * _DEG, 55 * _DEG),
  ("alpha_delta", 10 * _DEG, 0.0),
  ("C_d", 2 * _DEG, 0.0),
  ("C_v", 2 * _DEG, 0.0),
  ("Tr_St_sup", 1.0, 0.0),
  ("Tr_Sw", 1.5, 0.0),
  ("knee_tgt", 15 * _DEG, 160 * _DEG),
  ("knee_sw_tgt", 20 * _DEG, 100 * _DEG),
  ("knee_off_st", 10 * _DEG, 165 * _DEG),
  ("ankle_tgt", 20 * _DEG, 60 * _DEG),
  ("mtp_tgt", 10 * _DEG, 35 * _DEG),
  ("1_GLU_FG", 0.2, 0.0),
  ("1_VAS_FG", 2.0, 0.0),
  ("1_SOL_FG", 1.9, 0.0),
  ("1_FDL_FG", 1.1, 0.0),
  ("2_HAM_FG", 0.5, 0.0),
  ("2_VAS_BFSH_PG", 1.2, 0.0),
  ("2_BFSH_PG", 1.2, 0.0),
  ("2_GAS_FG", 1.0, 0.0),
  ("3_HFL_Th", 0.6, 0.0),
  ("3_HFL_d_Th", 0.3, 0.0),
  ("3_GLU_Th", 0.5, 0.0),
  ("3_GLU_d_Th", 0.1, 0.0),
  ("3_HAM_GLU_SG", 1.0, 0.0),
  ("4_HFL_C_GLU_PG", 0.1, 0.0),
  ("4_HFL_C_HAM_PG", 0.1, 0.0),
  ("4_GLU_C_HFL_PG", 0.1, 0.0),
  ("4_GLU_C_RF_PG", 0.1, 0.0),
  ("4_HAM_GLU_PG", 0.1, 0.0),
  ("5_TA_PG", 1.1, 0.0),
  ("5_TA_SOL_FG", 0.4, 0.0),
  ("5_EDL_PG", 1.1, 0.0),
  ("5_EDL_FDL_FG", 0.4, 0.0),
  ("6_HFL_RF_PG", 1.5, 0.0),
  ("6_HFL_RF_VG", 0.15, 0.0),
  ("6_GLU_HAM_PG", 0.5, 0.0),
  ("6_GLU_HAM_VG", 0.05, 0.0),
  ("7_BFSH_RF_VG", 0.5, 0.0),
  ("7_BFSH_PG", 0.2, 0.0),
  ("8_RF_VG", 0.1, 0.0),
  ("8_BFSH_PG", 1.0, 0.0),
  ("8_BFSH_VG", 2.5, 0.0),
  ("9_HAM_PG", 1.0, 0.0),
  ("9_BFSH_HAM_SG", 3.0, 0.0),
  ("9_BFSH_HAM_Thr", 0.65, 0.0),
  ("9_GAS_HAM_SG", 2.0, 0.0),
  ("9_GAS_HAM_Thr", 0.65, 0.0),
  ("10_HFL_PG", 0.4, 0.0),
  ("10_GLU_PG", 0.4, 0.0),
  ("10_VAS_PG", 0.3, 0.0),
)
REFLEX_NAMES = tuple(s[0] for s in _REFLEX_SPEC)
N_REFLEX = len(REFLEX_NAMES)  # 51
N_FRONTAL_3D = 9  # the 3D walker's frontal-layer multipliers after these (walker_frontal)
_R = {n: i for i, n in enumerate(REFLEX_NAMES)}
REFLEX_SCALE = np.array([s[1] for s in _REFLEX_SPEC])
REFLEX_OFFSET = np.array([s[2] for s in _REFLEX_SPEC])

# Initial state (the walker starts in a left-stance, right-swing posture, "walk_left"):
# MuJoCo joint angles (rad) and pelvis speed, then 18 initial muscle activations.
_INIT_SPEC = (
  ("trunk_pitch", 10 * _DEG, 0.0),
  ("hip_r", 5 * _DEG, -15 * _DEG),
  ("hip_l", 5 * _DEG, 20 * _DEG),
  ("knee_r", 5 * _DEG, -30 * _DEG),
  ("knee_l", 5 * _DEG, -10 * _DEG),
  ("ankle_r", 5 * _DEG, -5 * _DEG),
  ("ankle_l", 5 * _DEG, -8 * _DEG),
  ("speed", 0.1, 1.4),
)
INIT_ACT_MUSCLES = ("GLU", "HFL", "HAM", "RF", "BFSH", "GAS", "SOL", "VAS", "TA")
INIT_NAMES = tuple(s[0] for s in _INIT_SPEC) + tuple(
  f"act_{m}_{leg}" for leg in LEGS for m in INIT_ACT_MUSCLES
)
N_INIT = len(INIT_NAMES)  # 26
INIT_SCALE = np.array([s[1] for s in _INIT_SPEC] + [0.01] * 18)
INIT_OFFSET = np.array([s[2] for s in _INIT_SPEC] + [0.0] * 18)

# One-way neural delays (s), Song & Geyer 2015 / MyoAssist.
LONG_LOOP = 0.015
LONG = 0.010
MID = 0.005
SHORT = 0.003


class WalkerParams(NamedTuple):
  """Tuned multipliers (dimensionless, near 1).

  reflex: Float[Array, "2 51"], one row per leg (r, l); a symmetric walker has equal rows.
  init: Float[Array, "26"], initial posture, pelvis speed and activations (``INIT_NAMES``).
  Host code (tuning, demonstrations, continuation) holds them as NumPy arrays.
  """

  reflex: jax.Array | np.ndarray
  init: jax.Array | np.ndarray


class WalkerSensors(NamedTuple):
  """What the walker senses, in SI units; leg arrays are ordered (r, l).

  trunk_pitch: trunk pitch from vertical, positive leaning forward (rad); trunk_pitch_vel (rad/s).
  pelvis_x, pelvis_vx: pelvis forward position (m) and velocity (m/s), world frame.
  load: vertical foot load (heel + toe normal force) in body weights, Float[Array, "2"].
  hip, knee, ankle, mtp: MuJoCo joint angles (hip_flexion, knee_angle, ankle_angle, mtp_angle);
    hip_vel, knee_vel their rates. A prosthetic ankle reads its hinge angle; a missing mtp 0.
  foot_x, foot_vx: forward position and velocity of each foot's reference point (m, m/s): the
    centre of mass of the talus, or of the prosthetic foot on the prosthetic side.
  muscle_force: F / F_max of ``FORCE_FEEDBACK`` per leg, tension positive, Float[Array, "2 6"].
  """

  trunk_pitch: jax.Array
  trunk_pitch_vel: jax.Array
  pelvis_x: jax.Array
  pelvis_vx: jax.Array
  load: jax.Array
  hip: jax.Array
  hip_vel: jax.Array
  knee: jax.Array
  knee_vel: jax.Array
  ankle: jax.Array
  mtp: jax.Array
  foot_x: jax.Array
  foot_vx: jax.Array
  muscle_force: jax.Array


class WalkerState(NamedTuple):
  """Controller state: delay lines and the per-leg phase machine (floats 0/1, shape (2,)).

  sensor_buffer: Float[Array, "L 34"], raw sensor history, slot ``ptr`` newest.
  output_buffer: Float[Array, "L 34"], history of alpha_tgt (2), swing_init (2),
    excitations (2x11) and contralateral afferent copies (2x4).
  """

  sensor_buffer: jax.Array
  output_buffer: jax.Array
  ptr: jax.Array
  stance: jax.Array
  swing: jax.Array
  sw1: jax.Array
  sw2: jax.Array
  sw3: jax.Array
  sw4: jax.Array
  sw2_flag: jax.Array
  in_contact: jax.Array


@dataclasses.dataclass(frozen=True)
class WalkerConfig:
  """Static settings of the walker.

  control_dt: controller period (s); the published sets ran at 0.01 s over 1 ms physics.
  delayed: neural delays on (ring buffers) or off (every delay zero steps).
  prosthesis_side: None for an intact walker, or "r"/"l" for a transtibial amputee.
  """

  control_dt: float = 0.01
  delayed: bool = False
  prosthesis_side: str | None = None

  def __post_init__(self):
    if not (isinstance(self.control_dt, (int, float)) and 0.0 < self.control_dt <= 0.05):
      raise ValueError(f"control_dt: must be in (0, 0.05] s, got {self.control_dt!r}")
    if self.prosthesis_side not in (None, "r", "l"):
      raise ValueError(f"prosthesis_side: must be None, 'r' or 'l', got {self.prosthesis_side!r}")

  def steps(self, delay: float) -> int:
    """A delay in control steps (0 in the non-delayed mode)."""
    if not self.delayed:
      return 0
    return int(math.floor(delay / self.control_dt + 0.5))

  @property
  def buffer_length(self) -> int:
    return self.steps(max(LONG + LONG_LOOP, MID + LONG_LOOP, SHORT + LONG_LOOP)) + 1


# ---- raw sensor vector layout -------------------------------------------------------------
_BODY = ("trunk_pitch", "trunk_pitch_vel", "pelvis_x", "pelvis_vx")
_LEG = ("load", "hip", "hip_vel", "knee", "knee_vel", "ankle", "mtp", "foot_x", "foot_vx") + tuple(
  f"F_{m}" for m in FORCE_FEEDBACK
)
N_SENSORS = len(_BODY) + 2 * len(_LEG)  # 34
_SB = {n: i for i, n in enumerate(_BODY)}
_SL = {n: len(_BODY) + 2 * i for i, n in enumerate(_LEG)}  # index of the r entry; l is +1

# ---- output vector layout -----------------------------------------------------------------
_O_ALPHA = 0
_O_SWING = 2
_O_STIM = 4  # 2 x 11, leg-major
_O_CAFF = _O_STIM + 2 * len(MUSCLES)  # 2 x 4, leg-major
N_OUTPUTS = _O_CAFF + 2 * len(AFFERENT_COPIES)  # 34
_STIM_DELAY = {
  "GLU": SHORT,
  "HAM": SHORT,
  "HFL": SHORT,
  "RF": SHORT,
  "BFSH": MID,
  "VAS": MID,
  "SOL": LONG,
  "GAS": LONG,
  "TA": LONG,
  "FDL": LONG,
  "EDL": LONG,
}


def flatten_sensors(s: WalkerSensors, xp=jnp):
  """WalkerSensors -> raw vector of length ``N_SENSORS`` (the delay lines' layout)."""
  body = [xp.asarray(getattr(s, n), dtype=xp.float32).reshape(1) for n in _BODY]
  legs = []
  for n in _LEG[:9]:
    legs.append(xp.asarray(getattr(s, n), dtype=xp.float32).reshape(2))
  f = xp.asarray(s.muscle_force, dtype=xp.float32).reshape(2, len(FORCE_FEEDBACK))
  for j in range(len(FORCE_FEEDBACK)):
    legs.append(f[:, j])
  return xp.concatenate(body + legs)


def sensor_names() -> tuple[str, ...]:
  """Names of the raw sensor vector's entries (``flatten_sensors`` order; legs ``_r``, ``_l``)."""
  names = [""] * N_SENSORS
  for n, i in _SB.items():
    names[i] = n
  for n, i in _SL.items():
    names[i], names[i + 1] = f"{n}_r", f"{n}_l"
  return tuple(names)


def unflatten_sensors(raw) -> WalkerSensors:
  """The inverse of :func:`flatten_sensors`: a raw vector (``N_SENSORS``,) -> WalkerSensors."""
  leg = lambda n: raw[_SL[n] : _SL[n] + 2]
  return WalkerSensors(
    **{n: raw[i] for n, i in _SB.items()},
    **{n: leg(n) for n in _LEG[:9]},
    muscle_force=jnp.stack([leg(f"F_{m}") for m in FORCE_FEEDBACK], axis=1),
  )


# ---- human variability: motor and sensory noise ---------------------------------------------
@dataclasses.dataclass(frozen=True)
class WalkerNoise:
  """Motor and sensory noise of the walker (stride-to-stride variability); all zero: none.

  Both are Ornstein-Uhlenbeck processes (white noise low-passed with time constant ``tau``),
  sampled exactly at the control period ``dt``, unit stationary variance, one per muscle and
  per sensor::

      n[0] ~ N(0, 1),   n[k+1] = a n[k] + sqrt(1 - a^2) xi[k],   a = exp(-dt / tau)   (0 if tau = 0)

  * motor: signal-dependent noise (Harris & Wolpert 1998; force sd grows in proportion to the
    command, Jones, Hamilton & Wolpert 2002), multiplicative on each excitation:
    ``u' = clip(u (1 + motor n_u), 0, 1)``. Missing muscles (``u = 0``) stay silent.
  * sensory: additive on every reflex input present (``flatten_sensors``' channels: trunk
    pitch, joint angles, rates, foot positions and loads, normalised muscle forces),
    ``s' = s + sensory n_s`` in the input's own unit: rad, rad/s, m, m/s, body weights, F/F_max.

  Attributes:
    motor: sd of the relative excitation noise (e.g. 0.1: 10 % of the excitation).
    sensory: sd of the sensor noise in SI units (e.g. 0.01: 0.01 rad, 1 cm, 0.01 BW...).
    tau: correlation time (s); 0 is white noise at the control rate.
    seed: seed of the noise; walker ``i`` draws from ``fold_in(PRNGKey(seed), i)`` (the same
      walker index and seed draw the same noise in every run and in both engines).
  """

  motor: float = 0.0
  sensory: float = 0.0
  tau: float = 0.0
  seed: int = 0

  def __post_init__(self):
    for name in ("motor", "sensory", "tau"):
      v = getattr(self, name)
      if not (isinstance(v, (int, float, np.number)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"WalkerNoise.{name}: must be a finite number >= 0, got {v!r}")
    if not (isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool)):
      raise ValueError(f"WalkerNoise.seed: must be an int, got {self.seed!r}")

  @property
  def on(self) -> bool:
    """Whether there is any noise (if not, the walker runs exactly as without this)."""
    return self.motor > 0 or self.sensory > 0

  def for_population(self, population_seed: int) -> WalkerNoise:
    """This noise for the population of walkers started from ``population_seed`` (the seed of
    their perturbed starts): the seed becomes a mix of both, so walker ``i`` of two populations
    (demonstrations, training walkers, evaluation walkers) meets different noise, while every
    controller run on one population still meets the same."""
    mixed = np.random.SeedSequence([int(self.seed), int(population_seed)]).generate_state(1)[0]
    return dataclasses.replace(self, seed=int(mixed) & 0x7FFFFFFF)

  def decay(self, dt: float) -> float:
    """The OU process's one-step autocorrelation ``a`` at period ``dt``."""
    return math.exp(-dt / self.tau) if self.tau > 0 else 0.0


class NoiseState(NamedTuple):
  """One walker's noise processes: its PRNG key (raw uint32) and the current unit-variance OU
  values of the muscles (2 x 11, ``MUSCLES`` order) and the sensors (``N_SENSORS``)."""

  key: jax.Array
  motor: jax.Array
  sensory: jax.Array


def noise_keys(seed: int, index) -> np.ndarray:
  """Raw PRNG keys (n, 2) uint32 of the walkers ``index`` (n,): ``fold_in(PRNGKey(seed), i)``."""
  base = jax.random.PRNGKey(int(seed))
  index = jnp.asarray(np.asarray(index, np.int64).reshape(-1), jnp.uint32)
  return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(index))


def _noise_draw(key):
  """Standard normals for the muscles and the sensors; separate streams, so that turning one
  kind of noise on does not change the other's draws."""
  m = jax.random.normal(jax.random.fold_in(key, 0), (2, len(MUSCLES)), jnp.float32)
  s = jax.random.normal(jax.random.fold_in(key, 1), (N_SENSORS,), jnp.float32)
  return m, s


def noise_init(key) -> NoiseState:
  """The noise state of one walker at the start (stationary: unit normal values)."""
  key, sub = jax.random.split(key)
  m, s = _noise_draw(sub)
  return NoiseState(key, m, s)


def noise_advance(state: NoiseState, a: float) -> NoiseState:
  """One control step of the OU processes with one-step autocorrelation ``a``."""
  key, sub = jax.random.split(state.key)
  m, s = _noise_draw(sub)
  b = math.sqrt(1.0 - a * a)
  return NoiseState(key, a * state.motor + b * m, a * state.sensory + b * s)


def noisy_sensors(sensors: WalkerSensors, noise: WalkerNoise, state: NoiseState, present=None):
  """``sensors`` with the additive sensory noise of ``state`` (``present``: (N_SENSORS,) mask of
  the sensors that exist; an absent one, e.g. a prosthetic foot's muscle force, stays 0)."""
  z = noise.sensory * state.sensory
  if present is not None:
    z = z * jnp.asarray(present, jnp.float32)
  return unflatten_sensors(flatten_sensors(sensors) + z)


def noisy_excitation(excitation, noise: WalkerNoise, state: NoiseState):
  """Excitations (2, 11) with the signal-dependent motor noise of ``state``, in [0, 1]."""
  return jnp.clip(excitation * (1.0 + noise.motor * state.motor), 0.0, 1.0)


def physical_gains(reflex, xp=jnp):
  """Multipliers (..., 51) -> physical gains and targets (..., 51)."""
  return reflex * xp.asarray(REFLEX_SCALE, dtype=xp.float32) + xp.asarray(
    REFLEX_OFFSET, dtype=xp.float32
  )


def init_values(init, xp=jnp):
  """Initial-state multipliers (26,) -> physical values (rad, m/s, activations)."""
  return init * xp.asarray(INIT_SCALE, dtype=xp.float32) + xp.asarray(INIT_OFFSET, dtype=xp.float32)


def initial_activations(params: WalkerParams, config: WalkerConfig, xp=jnp):
  """Initial excitations/activations per leg, Float[Array, "2 11"] (``MUSCLES`` order)."""
  v = init_values(params.init, xp)
  cols = []
  for m in MUSCLES:
    if m in INIT_ACT_MUSCLES:
      j = INIT_ACT_MUSCLES.index(m)
      cols.append(xp.stack([v[..., 8 + j], v[..., 8 + len(INIT_ACT_MUSCLES) + j]], axis=-1))
    else:
      cols.append(xp.full(v.shape[:-1] + (2,), BASE_STIM, dtype=xp.float32))
  act = xp.stack(cols, axis=-1)
  return act * xp.asarray(_muscle_mask(config), dtype=xp.float32)


def _muscle_mask(config: WalkerConfig) -> np.ndarray:
  """1 where the muscle exists: the prosthetic side has no ankle muscles."""
  mask = np.ones((2, len(MUSCLES)), np.float32)
  if config.prosthesis_side is not None:
    leg = LEGS.index(config.prosthesis_side)
    for m in ANKLE_MUSCLES:
      mask[leg, MUSCLES.index(m)] = 0.0
  return mask


def default_params(symmetric_reflex=None) -> WalkerParams:
  """All multipliers 1 (the nominal Song-Geyer/MyoAssist scales)."""
  reflex = (
    np.ones((2, N_REFLEX), np.float32)
    if symmetric_reflex is None
    else np.tile(np.asarray(symmetric_reflex, np.float32).reshape(1, N_REFLEX), (2, 1))
  )
  return WalkerParams(jnp.asarray(reflex), jnp.ones((N_INIT,), jnp.float32))


def tile_params(params: WalkerParams, n: int) -> WalkerParams:
  """One set's multipliers repeated for ``n`` walkers (NumPy views; planar or 3D width)."""
  reflex, init = np.asarray(params.reflex), np.asarray(params.init)
  return WalkerParams(
    np.broadcast_to(reflex, (n,) + reflex.shape[-2:]), np.broadcast_to(init, (n, N_INIT))
  )


def check_params(params: WalkerParams) -> None:
  """Structural check before entering jit: shapes and finiteness (ValueError names the field)."""
  reflex = np.asarray(params.reflex)
  init = np.asarray(params.init)
  if reflex.shape[-2:] not in ((2, N_REFLEX), (2, N_REFLEX + N_FRONTAL_3D)):
    raise ValueError(
      f"params.reflex: expected shape (..., 2, {N_REFLEX}) (the 3D walker's: (..., 2, "
      f"{N_REFLEX + N_FRONTAL_3D})), got {reflex.shape}"
    )
  if init.shape[-1:] != (N_INIT,):
    raise ValueError(f"params.init: expected shape (..., {N_INIT}), got {init.shape}")
  if not (np.all(np.isfinite(reflex)) and np.all(np.isfinite(init))):
    raise ValueError("params: multipliers must be finite")


# ---- the step -----------------------------------------------------------------------------
def _alpha_target(g, theta, pelvis_x, pelvis_vx, foot_x_contra, foot_vx_contra):
  """Foot placement in the body frame (alpha_tgt_global - theta), per leg."""
  d = pelvis_x - foot_x_contra
  v = pelvis_vx - foot_vx_contra
  return g["alpha_0"] - g["C_d"] * d - g["C_v"] * v - theta


def _gain_dict(reflex):
  phys = physical_gains(reflex)
  return {n: phys[..., i] for n, i in _R.items()}


def init_state(params: WalkerParams, sensors: WalkerSensors, config: WalkerConfig) -> WalkerState:
  """Controller state at the initial posture ("walk_left": left leg in stance, right in swing).

  Delay lines are filled with the initial sensor values, the initial activations and the
  foot-placement target of the initial state, as if the walker had held that state forever.
  """
  length = config.buffer_length
  raw = flatten_sensors(sensors)
  g = _gain_dict(params.reflex)
  s = lambda n: raw[_SL[n] : _SL[n] + 2]
  alpha_tgt = _alpha_target(
    g,
    raw[_SB["trunk_pitch"]],
    raw[_SB["pelvis_x"]],
    raw[_SB["pelvis_vx"]],
    s("foot_x")[::-1],
    s("foot_vx")[::-1],
  )
  out = jnp.concatenate(
    [
      alpha_tgt.astype(jnp.float32),
      jnp.array([1.0, 0.0], jnp.float32),  # the right leg is initiating swing
      initial_activations(params, config).reshape(-1),
      jnp.full((2 * len(AFFERENT_COPIES),), BASE_STIM, jnp.float32),
    ]
  )
  one = jnp.array([1.0, 0.0], jnp.float32)
  zero = jnp.zeros((2,), jnp.float32)
  return WalkerState(
    sensor_buffer=jnp.tile(raw[None], (length, 1)),
    output_buffer=jnp.tile(out[None], (length, 1)),
    ptr=jnp.zeros((), jnp.int32),
    stance=one[::-1],
    swing=one,
    sw1=one,
    sw2=zero,
    sw3=zero,
    sw4=zero,
    sw2_flag=zero,
    in_contact=one[::-1],
  )


class Phases(NamedTuple):
  """A step's per-leg phase signals (each ``(2,)``, r, l), for the 3D walker's frontal layer
  (:mod:`mpipjax.sim.walker_frontal`): stance, swing, stance with swing initiation (``st_sw0``),
  and the ipsi- and contralateral foot loads (body weights) the modules gate with."""

  stance: jax.Array
  swing: jax.Array
  st_sw0: jax.Array
  load: jax.Array
  load_contra: jax.Array


def step(
  params: WalkerParams,
  state: WalkerState,
  sensors: WalkerSensors,
  config: WalkerConfig = WalkerConfig(),
) -> tuple[WalkerState, jax.Array]:
  """One control step: new sensors in, muscle excitations out (:func:`step_with_phases` also
  returns the step's :class:`Phases`)."""
  new_state, excitation, _ = step_with_phases(params, state, sensors, config)
  return new_state, excitation


def step_with_phases(
  params: WalkerParams,
  state: WalkerState,
  sensors: WalkerSensors,
  config: WalkerConfig = WalkerConfig(),
) -> tuple[WalkerState, jax.Array, Phases]:
  """One control step: new sensors in, muscle excitations out.

  Args:
    params: multipliers (``WalkerParams``); traced.
    state: ``WalkerState`` from ``init_state`` or the previous step.
    sensors: ``WalkerSensors`` at this control step.
    config: static ``WalkerConfig``.

  Returns:
    (new state, excitations Float[Array, "2 11"] in ``MUSCLES`` order, in [0, 1] (zero for
    muscles an amputee lacks), the step's :class:`Phases`).
  """
  length = config.buffer_length
  ptr = state.ptr
  sbuf = state.sensor_buffer.at[ptr].set(flatten_sensors(sensors))
  g = _gain_dict(params.reflex)
  f32 = lambda x: x.astype(jnp.float32)

  def body(name, delay):
    return sbuf[(ptr - config.steps(delay)) % length, _SB[name]]

  def leg(name, delay, contra=False):
    idx = np.array([_SL[name], _SL[name] + 1])
    return sbuf[(ptr - config.steps(delay)) % length, idx[::-1].copy() if contra else idx]

  # -- supraspinal layer: foot placement and swing initiation in double support.
  alpha_tgt_new = _alpha_target(
    g,
    body("trunk_pitch", SHORT),
    body("pelvis_x", SHORT),
    body("pelvis_vx", SHORT),
    leg("foot_x", LONG + LONG_LOOP, contra=True),
    leg("foot_vx", LONG + LONG_LOOP, contra=True),
  )
  supra_alpha = (math.pi - leg("hip", SHORT + LONG_LOOP)) - 0.5 * (
    math.pi + leg("knee", MID + LONG_LOOP)
  )
  supra_contact = leg("load", MID + LONG_LOOP) > CONTACT_LOAD
  obuf = state.output_buffer.at[ptr, _O_ALPHA : _O_ALPHA + 2].set(f32(alpha_tgt_new))
  alpha_tgt = obuf[(ptr - config.steps(LONG_LOOP)) % length, _O_ALPHA : _O_ALPHA + 2]
  double = supra_contact[0] & supra_contact[1]
  err = jnp.abs(supra_alpha - alpha_tgt)
  r_far = err[0] > err[1]
  far = jnp.stack([r_far, ~r_far])
  obuf = obuf.at[ptr, _O_SWING : _O_SWING + 2].set(f32(double & far))
  swing_delayed = obuf[(ptr - config.steps(LONG_LOOP)) % length, _O_SWING : _O_SWING + 2]
  swing_init = jnp.where(double & ~far, 0.0, swing_delayed)

  # -- module-level sensing.
  phi_hip = math.pi - leg("hip", SHORT)
  dphi_hip = -leg("hip_vel", SHORT)
  phi_knee = math.pi + leg("knee", MID)
  dphi_knee = leg("knee_vel", MID)
  phi_ankle = 0.5 * math.pi - leg("ankle", LONG)
  phi_mtp = 0.5 * math.pi - leg("mtp", LONG)
  alpha = phi_hip - 0.5 * phi_knee
  dalpha = dphi_hip - 0.5 * dphi_knee
  load = leg("load", SHORT)
  load_c = leg("load", SHORT, contra=True)
  contact = f32(leg("load", MID) > CONTACT_LOAD)
  theta = body("trunk_pitch", SHORT + LONG_LOOP)
  dtheta = body("trunk_pitch_vel", SHORT + LONG_LOOP)
  F = {
    m: leg(f"F_{m}", d)
    for m, d in (
      ("GLU", SHORT),
      ("HAM", SHORT),
      ("VAS", MID),
      ("GAS", LONG),
      ("SOL", LONG),
      ("FDL", LONG),
    )
  }

  # -- phase machine.
  touchdown = (1.0 - state.in_contact) * contact
  liftoff = state.in_contact * (1.0 - contact)
  td = touchdown > 0
  lo = liftoff > 0
  stance = jnp.where(td, 1.0, jnp.where(lo, 0.0, state.stance))
  swing = jnp.where(td, 0.0, jnp.where(lo, 1.0, state.swing))
  sw1 = jnp.where(td, 0.0, jnp.where(lo, 1.0, state.sw1))
  sw2 = jnp.where(td, 0.0, state.sw2)
  sw3 = jnp.where(td, 0.0, state.sw3)
  sw4 = jnp.where(td, 0.0, state.sw4)
  sw2_flag = jnp.where(td, 0.0, state.sw2_flag)
  st_sw0 = stance * swing_init
  st_st = stance * (1.0 - st_sw0)
  in_sw = swing > 0
  knee_flexed = in_sw & (sw1 > 0) & (phi_knee <= g["knee_sw_tgt"])
  late = in_sw & (sw1 <= 0)
  sw2_new = jnp.where(
    knee_flexed, 1.0, jnp.where(late & (sw2 > 0) & (alpha <= alpha_tgt), 0.0, sw2)
  )
  sw3_new = jnp.where(late & (alpha <= alpha_tgt + g["alpha_delta"]), 1.0, sw3)
  sw4_new = jnp.where(late & (dalpha >= 0) & (sw2_flag > 0), 1.0, sw4)
  sw1 = jnp.where(knee_flexed, 0.0, sw1)
  sw2_flag = jnp.where(knee_flexed, 1.0, sw2_flag)
  sw2, sw3, sw4 = sw2_new, sw3_new, sw4_new

  relu = lambda x: jnp.maximum(x, 0.0)
  # -- swing modules (6-10) first: their afferent copies feed the other leg's module 4.
  transfer = st_sw0 * g["Tr_Sw"] * load_c
  hip_tgt = alpha_tgt + 0.5 * g["knee_tgt"]
  s_hfl6 = (transfer + swing) * relu(
    g["6_HFL_RF_PG"] * (alpha - alpha_tgt) + g["6_HFL_RF_VG"] * dalpha
  )
  s_glu6 = (transfer + swing) * relu(
    -g["6_GLU_HAM_PG"] * (alpha - alpha_tgt) - g["6_GLU_HAM_VG"] * dalpha
  )
  s_bfsh7 = (sw1 + transfer) * relu(-g["7_BFSH_RF_VG"] * dalpha)
  s_rf8 = sw2 * relu(-g["8_RF_VG"] * dphi_knee)
  s_bfsh8 = sw2 * relu(g["8_BFSH_VG"] * dphi_knee) * relu(g["8_BFSH_PG"] * (alpha - alpha_tgt))
  s_ham9 = sw3 * relu(-g["9_HAM_PG"] * (alpha - (alpha_tgt + g["alpha_delta"])))
  s_bfsh9 = sw3 * relu(g["9_BFSH_HAM_SG"] * (s_ham9 - g["9_BFSH_HAM_Thr"]))
  s_gas9 = sw3 * relu(g["9_GAS_HAM_SG"] * (s_ham9 - g["9_GAS_HAM_Thr"]))
  s_hfl10 = sw4 * relu(g["10_HFL_PG"] * (phi_hip - hip_tgt))
  s_glu10 = sw4 * relu(-g["10_GLU_PG"] * (phi_hip - hip_tgt))
  s_vas10 = sw4 * relu(-g["10_VAS_PG"] * (phi_knee - g["knee_tgt"]))
  caff_new = jnp.clip(
    jnp.stack([s_hfl6 + s_hfl10, s_glu6 + s_glu10, s_ham9, s_rf8], axis=1), BASE_STIM, 1.0
  )  # (2, 4): HFL, GLU, HAM, RF
  obuf = obuf.at[ptr, _O_CAFF:].set(f32(caff_new.reshape(-1)))
  caff = obuf[(ptr - config.steps(SHORT)) % length, _O_CAFF:].reshape(2, 4)[::-1]  # contra's

  # -- stance modules (1-3), module 4 (contralateral copies) and module 5 (ankle).
  support = st_st + st_sw0 * jnp.clip(1.0 - g["Tr_St_sup"] * load_c, 0.0, 1.0)
  s_glu1 = support * relu(g["1_GLU_FG"] * F["GLU"])
  s_vas1 = support * relu(g["1_VAS_FG"] * F["VAS"])
  s_sol1 = stance * relu(g["1_SOL_FG"] * F["SOL"])
  s_fdl1 = stance * relu(g["1_FDL_FG"] * F["FDL"])
  s_ham2 = support * relu(g["2_HAM_FG"] * F["HAM"])
  s_vas2 = -support * relu(g["2_VAS_BFSH_PG"] * (phi_knee - g["knee_off_st"]))
  s_bfsh2 = support * g["2_BFSH_PG"] * relu(phi_knee - g["knee_off_st"])
  s_gas2 = stance * relu(g["2_GAS_FG"] * F["GAS"])
  trunk = stance * load
  s_hfl3 = trunk * relu(-g["3_HFL_Th"] * (theta - g["theta_tgt"]) - g["3_HFL_d_Th"] * dtheta)
  s_glu3_raw = trunk * (g["3_GLU_Th"] * (theta - g["theta_tgt"]) + g["3_GLU_d_Th"] * dtheta)
  s_glu3 = relu(s_glu3_raw)
  s_ham3 = relu(g["3_HAM_GLU_SG"] * s_glu3_raw)
  swing_c = swing[::-1]
  s_hfl4 = swing_c * (g["4_HFL_C_GLU_PG"] * caff[:, 1] + g["4_HFL_C_HAM_PG"] * caff[:, 2])
  s_glu4 = swing_c * (g["4_GLU_C_HFL_PG"] * caff[:, 0] + g["4_GLU_C_RF_PG"] * caff[:, 3])
  s_ham4 = swing_c * g["4_HAM_GLU_PG"] * s_glu4
  s_ta5 = relu(g["5_TA_PG"] * (phi_ankle - g["ankle_tgt"]))
  s_ta5_st = -stance * g["5_TA_SOL_FG"] * relu(F["SOL"])
  s_edl5 = relu(g["5_EDL_PG"] * (phi_mtp - g["mtp_tgt"]))
  s_edl5_st = -stance * g["5_EDL_FDL_FG"] * relu(F["FDL"])

  stim = {
    "HFL": s_hfl3 + s_hfl4 + s_hfl6 + s_hfl10,
    "GLU": s_glu1 + s_glu3 + s_glu4 + s_glu6 + s_glu10,
    "HAM": s_ham2 + s_ham3 + s_ham4 + s_ham9,
    "RF": s_rf8,
    "VAS": s_vas1 + s_vas2 + s_vas10,
    "BFSH": s_bfsh2 + s_bfsh7 + s_bfsh8 + s_bfsh9,
    "GAS": s_gas2 + s_gas9,
    "SOL": s_sol1,
    "TA": s_ta5 + s_ta5_st,
    "FDL": s_fdl1,
    "EDL": s_edl5 + s_edl5_st,
  }
  stim_new = jnp.clip(BASE_STIM + jnp.stack([stim[m] for m in MUSCLES], axis=1), BASE_STIM, 1.0)
  obuf = obuf.at[ptr, _O_STIM:_O_CAFF].set(f32(stim_new.reshape(-1)))
  cols = []
  for j, m in enumerate(MUSCLES):
    row = (ptr - config.steps(_STIM_DELAY[m])) % length
    cols.append(obuf[row, _O_STIM + np.array([j, len(MUSCLES) + j])])
  excitation = jnp.stack(cols, axis=1) * jnp.asarray(_muscle_mask(config))

  new_state = WalkerState(
    sensor_buffer=sbuf,
    output_buffer=obuf,
    ptr=(ptr + 1) % length,
    stance=f32(stance),
    swing=f32(swing),
    sw1=f32(sw1),
    sw2=f32(sw2),
    sw3=f32(sw3),
    sw4=f32(sw4),
    sw2_flag=f32(sw2_flag),
    in_contact=contact,
  )
  return new_state, excitation, Phases(stance, swing, st_sw0, load, load_c)


# ---- plain-NumPy reference ----------------------------------------------------------------
class NumpyReflexWalker:
  """The same equations, written leg by leg with Python branches and deques (for tests).

  Independent of ``step``'s branch-free form and ring-buffer indexing: delays are deques that
  hold the last ``d + 1`` values, phases are Python ``if`` statements, as in the published code.
  """

  def __init__(self, params: WalkerParams, sensors: WalkerSensors, config: WalkerConfig):
    self.config = config
    self.g = [
      dict(zip(REFLEX_NAMES, physical_gains(np.asarray(params.reflex[i], np.float64), np)))
      for i in range(2)
    ]
    raw = np.asarray(flatten_sensors(sensors, np), np.float64)
    self.hist = deque([raw] * config.buffer_length, maxlen=config.buffer_length)
    act = np.asarray(initial_activations(params, config, np), np.float64)
    g = self.g
    self.alpha_hist: list[deque[float]] = [deque(maxlen=config.buffer_length) for _ in range(2)]
    for i in range(2):
      c = 1 - i
      a0 = (
        g[i]["alpha_0"]
        - g[i]["C_d"] * (raw[_SB["pelvis_x"]] - raw[_SL["foot_x"] + c])
        - g[i]["C_v"] * (raw[_SB["pelvis_vx"]] - raw[_SL["foot_vx"] + c])
        - raw[_SB["trunk_pitch"]]
      )
      self.alpha_hist[i].extend([a0] * config.buffer_length)
    self.swing_hist = [
      deque([v] * config.buffer_length, maxlen=config.buffer_length) for v in (1.0, 0.0)
    ]
    self.stim_hist = [
      deque([act[i]] * config.buffer_length, maxlen=config.buffer_length) for i in range(2)
    ]
    self.caff_hist = [
      deque([np.full(4, BASE_STIM)] * config.buffer_length, maxlen=config.buffer_length)
      for _ in range(2)
    ]
    self.phase = [
      dict(st=0, sw=1, sw1=1, sw2=0, sw3=0, sw4=0, flag2=0, contact=0),
      dict(st=1, sw=0, sw1=0, sw2=0, sw3=0, sw4=0, flag2=0, contact=1),
    ]
    self.mask = _muscle_mask(config)

  def _d(self, delay):
    return self.config.steps(delay)

  def _s(self, name, i, delay):
    raw = self.hist[-1 - self._d(delay)]
    return raw[_SB[name]] if name in _SB else raw[_SL[name] + i]

  def step(self, sensors: WalkerSensors) -> np.ndarray:
    self.hist.append(np.asarray(flatten_sensors(sensors, np), np.float64))
    g, s, d = self.g, self._s, self._d
    # supraspinal
    alpha_tgt, supra_alpha, supra_contact = [0.0, 0.0], [0.0, 0.0], [False, False]
    for i in range(2):
      c = 1 - i
      new = (
        g[i]["alpha_0"]
        - g[i]["C_d"] * (s("pelvis_x", 0, SHORT) - s("foot_x", c, LONG + LONG_LOOP))
        - g[i]["C_v"] * (s("pelvis_vx", 0, SHORT) - s("foot_vx", c, LONG + LONG_LOOP))
        - s("trunk_pitch", 0, SHORT)
      )
      self.alpha_hist[i].append(new)
      alpha_tgt[i] = self.alpha_hist[i][-1 - d(LONG_LOOP)]
      supra_alpha[i] = (math.pi - s("hip", i, SHORT + LONG_LOOP)) - 0.5 * (
        math.pi + s("knee", i, MID + LONG_LOOP)
      )
      supra_contact[i] = s("load", i, MID + LONG_LOOP) > CONTACT_LOAD
    swing_init = [0.0, 0.0]
    if supra_contact[0] and supra_contact[1]:
      r_far = abs(supra_alpha[0] - alpha_tgt[0]) > abs(supra_alpha[1] - alpha_tgt[1])
      chosen = 0 if r_far else 1
      for i in range(2):
        self.swing_hist[i].append(1.0 if i == chosen else 0.0)
      swing_init[chosen] = self.swing_hist[chosen][-1 - d(LONG_LOOP)]
    else:
      for i in range(2):
        self.swing_hist[i].append(0.0)
        swing_init[i] = self.swing_hist[i][-1 - d(LONG_LOOP)]

    # phases
    sense = []
    for i in range(2):
      c = 1 - i
      ph = self.phase[i]
      gi = g[i]
      x = dict(
        phi_hip=math.pi - s("hip", i, SHORT),
        dphi_hip=-s("hip_vel", i, SHORT),
        phi_knee=math.pi + s("knee", i, MID),
        dphi_knee=s("knee_vel", i, MID),
        phi_ankle=0.5 * math.pi - s("ankle", i, LONG),
        phi_mtp=0.5 * math.pi - s("mtp", i, LONG),
        load=s("load", i, SHORT),
        load_c=s("load", c, SHORT),
        contact=s("load", i, MID) > CONTACT_LOAD,
      )
      x["alpha"] = x["phi_hip"] - 0.5 * x["phi_knee"]
      x["dalpha"] = x["dphi_hip"] - 0.5 * x["dphi_knee"]
      if not ph["contact"] and x["contact"]:
        ph.update(st=1, sw=0, sw1=0, sw2=0, sw3=0, sw4=0, flag2=0)
      if ph["contact"] and not x["contact"]:
        ph.update(st=0, sw=1, sw1=1)
      if ph["sw"]:
        if ph["sw1"]:
          if x["phi_knee"] <= gi["knee_sw_tgt"]:
            ph.update(sw1=0, sw2=1, flag2=1)
        else:
          if ph["sw2"] and x["alpha"] <= alpha_tgt[i]:
            ph["sw2"] = 0
          if x["alpha"] <= alpha_tgt[i] + gi["alpha_delta"]:
            ph["sw3"] = 1
          if x["dalpha"] >= 0 and ph["flag2"]:
            ph["sw4"] = 1
      ph["contact"] = int(x["contact"])
      sense.append(x)

    # swing modules and afferent copies
    sw_out = []
    for i in range(2):
      c = 1 - i
      ph, gi, x = self.phase[i], g[i], sense[i]
      st_sw0 = ph["st"] * swing_init[i]
      tr = st_sw0 * gi["Tr_Sw"] * x["load_c"]
      e = x["alpha"] - alpha_tgt[i]
      hip_tgt = alpha_tgt[i] + 0.5 * gi["knee_tgt"]
      o = dict(
        hfl6=(tr + ph["sw"]) * max(gi["6_HFL_RF_PG"] * e + gi["6_HFL_RF_VG"] * x["dalpha"], 0),
        glu6=(tr + ph["sw"]) * max(-gi["6_GLU_HAM_PG"] * e - gi["6_GLU_HAM_VG"] * x["dalpha"], 0),
        bfsh7=(ph["sw1"] + tr) * max(-gi["7_BFSH_RF_VG"] * x["dalpha"], 0),
        rf8=ph["sw2"] * max(-gi["8_RF_VG"] * x["dphi_knee"], 0),
        bfsh8=ph["sw2"] * max(gi["8_BFSH_VG"] * x["dphi_knee"], 0) * max(gi["8_BFSH_PG"] * e, 0),
      )
      o["ham9"] = ph["sw3"] * max(-gi["9_HAM_PG"] * (e - gi["alpha_delta"]), 0)
      o["bfsh9"] = ph["sw3"] * max(gi["9_BFSH_HAM_SG"] * (o["ham9"] - gi["9_BFSH_HAM_Thr"]), 0)
      o["gas9"] = ph["sw3"] * max(gi["9_GAS_HAM_SG"] * (o["ham9"] - gi["9_GAS_HAM_Thr"]), 0)
      o["hfl10"] = ph["sw4"] * max(gi["10_HFL_PG"] * (x["phi_hip"] - hip_tgt), 0)
      o["glu10"] = ph["sw4"] * max(-gi["10_GLU_PG"] * (x["phi_hip"] - hip_tgt), 0)
      o["vas10"] = ph["sw4"] * max(-gi["10_VAS_PG"] * (x["phi_knee"] - gi["knee_tgt"]), 0)
      caff = np.clip(
        [o["hfl6"] + o["hfl10"], o["glu6"] + o["glu10"], o["ham9"], o["rf8"]], BASE_STIM, 1.0
      )
      self.caff_hist[i].append(caff)
      sw_out.append(o)

    out = np.zeros((2, len(MUSCLES)))
    for i in range(2):
      c = 1 - i
      ph, gi, x, o = self.phase[i], g[i], sense[i], sw_out[i]
      st_sw0 = ph["st"] * swing_init[i]
      st_st = ph["st"] * (1 - st_sw0)
      sup = st_st + st_sw0 * min(max(1 - gi["Tr_St_sup"] * x["load_c"], 0), 1)
      F = {
        m: s(f"F_{m}", i, dl)
        for m, dl in (
          ("GLU", SHORT),
          ("HAM", SHORT),
          ("VAS", MID),
          ("GAS", LONG),
          ("SOL", LONG),
          ("FDL", LONG),
        )
      }
      th, dth = s("trunk_pitch", 0, SHORT + LONG_LOOP), s("trunk_pitch_vel", 0, SHORT + LONG_LOOP)
      glu3 = (
        ph["st"] * x["load"] * (gi["3_GLU_Th"] * (th - gi["theta_tgt"]) + gi["3_GLU_d_Th"] * dth)
      )
      caff_c = self.caff_hist[c][-1 - d(SHORT)]
      csw = self.phase[c]["sw"]
      glu4 = csw * (gi["4_GLU_C_HFL_PG"] * caff_c[0] + gi["4_GLU_C_RF_PG"] * caff_c[3])
      stim = dict(
        HFL=(
          ph["st"]
          * x["load"]
          * max(-gi["3_HFL_Th"] * (th - gi["theta_tgt"]) - gi["3_HFL_d_Th"] * dth, 0)
          + csw * (gi["4_HFL_C_GLU_PG"] * caff_c[1] + gi["4_HFL_C_HAM_PG"] * caff_c[2])
          + o["hfl6"]
          + o["hfl10"]
        ),
        GLU=sup * max(gi["1_GLU_FG"] * F["GLU"], 0) + max(glu3, 0) + glu4 + o["glu6"] + o["glu10"],
        HAM=(
          sup * max(gi["2_HAM_FG"] * F["HAM"], 0)
          + max(gi["3_HAM_GLU_SG"] * glu3, 0)
          + csw * gi["4_HAM_GLU_PG"] * glu4
          + o["ham9"]
        ),
        RF=o["rf8"],
        VAS=(
          sup * max(gi["1_VAS_FG"] * F["VAS"], 0)
          - sup * max(gi["2_VAS_BFSH_PG"] * (x["phi_knee"] - gi["knee_off_st"]), 0)
          + o["vas10"]
        ),
        BFSH=(
          sup * gi["2_BFSH_PG"] * max(x["phi_knee"] - gi["knee_off_st"], 0)
          + o["bfsh7"]
          + o["bfsh8"]
          + o["bfsh9"]
        ),
        GAS=ph["st"] * max(gi["2_GAS_FG"] * F["GAS"], 0) + o["gas9"],
        SOL=ph["st"] * max(gi["1_SOL_FG"] * F["SOL"], 0),
        TA=(
          max(gi["5_TA_PG"] * (x["phi_ankle"] - gi["ankle_tgt"]), 0)
          - ph["st"] * gi["5_TA_SOL_FG"] * max(F["SOL"], 0)
        ),
        FDL=ph["st"] * max(gi["1_FDL_FG"] * F["FDL"], 0),
        EDL=(
          max(gi["5_EDL_PG"] * (x["phi_mtp"] - gi["mtp_tgt"]), 0)
          - ph["st"] * gi["5_EDL_FDL_FG"] * max(F["FDL"], 0)
        ),
      )
      new = np.clip(BASE_STIM + np.array([stim[m] for m in MUSCLES]), BASE_STIM, 1.0)
      self.stim_hist[i].append(new)
      for j, m in enumerate(MUSCLES):
        out[i, j] = self.stim_hist[i][-1 - d(_STIM_DELAY[m])][j]
    return out * self.mask

  def phases(self) -> np.ndarray:
    """(2, 8): stance, swing, sw1..sw4, sw2_flag, in_contact per leg."""
    keys = ("st", "sw", "sw1", "sw2", "sw3", "sw4", "flag2", "contact")
    return np.array([[p[k] for k in keys] for p in self.phase], np.float64)


# ---- committed parameter sets ---------------------------------------------------------------
_DATA_DIR = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data")


def load_params(name: str) -> tuple[WalkerParams, dict]:
  """Load a committed parameter set ``mpipjax/data/walker_<name>.json``, or a set file the
  tuner wrote (``name`` a path ending in ``.json``, e.g. a 3D set under
  ``experiments/results/tune3d/``).

  Returns:
    (WalkerParams, metadata dict: model/walker configs, command, seed, MuJoCo version, results).
  """
  if name.endswith(".json"):
    path = name
    if not os.path.isfile(path):
      raise ValueError(f"name: no walker set file {path!r}")
  else:
    path = os.path.join(_DATA_DIR, f"walker_{name}.json")
  if not os.path.exists(path):
    available = (
      sorted(
        f[len("walker_") : -len(".json")]
        for f in os.listdir(_DATA_DIR)
        if f.startswith("walker_") and f.endswith(".json")
      )
      if os.path.isdir(_DATA_DIR)
      else []
    )
    raise ValueError(f"name: no walker parameter set {name!r}; available: {available}")
  with open(path) as f:
    obj = json.load(f)
  params = WalkerParams(
    jnp.asarray(np.asarray(obj["reflex"], np.float32)),
    jnp.asarray(np.asarray(obj["init"], np.float32)),
  )
  check_params(params)
  meta = {k: v for k, v in obj.items() if k not in ("reflex", "init")}
  return params, meta


def save_params(path: str, params: WalkerParams, **meta) -> None:
  """Write a parameter set as JSON with its provenance (``meta``: command, seed, versions...)."""
  check_params(params)
  obj = dict(meta)
  obj["reflex"] = np.asarray(params.reflex, np.float64).round(8).tolist()
  obj["init"] = np.asarray(params.init, np.float64).round(8).tolist()
  with open(path, "w") as f:
    json.dump(obj, f, indent=1)
    f.write("\n")
