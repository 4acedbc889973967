"""Synthetic cyclic gait-like demonstrations with known phase and a known control effect.

Used by tests, the CLI's tiny configs and the foundation demo. Each stride `n` has length
`T_n` (speed varies), per-stride amplitudes, and a prosthesis control

    u_n(phi) = u_0(phi) + s_n,     s_n ~ U(-offset, offset)   (low-frequency random offset)

The latent channel depends linearly on the control (so an MPC has something to exploit):

    knee_n(phi) = a_n k(phi) + gain * g(phi) u_n(phi)

with `k`, `g` smooth periodic profiles; the observed channels (heel and toe force, thigh angle,
ankle angle) are periodic profiles with per-stride amplitudes, the ankle following the control.
"""

from __future__ import annotations

import numpy as np

from mpipjax.data import Channel, Demonstrations, Schema

SCHEMA = Schema(
  (
    Channel("heel_force", "observed", "N"),
    Channel("toe_force", "observed", "N"),
    Channel("thigh_angle", "observed", "rad"),
    Channel("ankle_angle", "observed", "rad"),
    Channel("knee_force", "latent", "N"),
    Channel("muscle_force", "latent", "N"),
    Channel("ankle_offset", "control", "rad"),
  )
)


def _bump(phi, center, width):
  d = (phi - center + 0.5) % 1.0 - 0.5
  return np.exp(-0.5 * (d / width) ** 2)


def profiles(phi, amp, offset, knee_gain=300.0, muscle_gain=-150.0):
  """All channels at phases `phi` for per-stride amplitudes `amp` (4,) and control offset."""
  control = 0.05 * np.sin(2 * np.pi * phi) - 0.02 + offset
  heel = 700 * amp[0] * _bump(phi, 0.08, 0.06)
  toe = 800 * amp[1] * _bump(phi, 0.45, 0.08)
  thigh = 0.35 * amp[2] * np.cos(2 * np.pi * phi) + 0.05
  ankle = 0.15 * np.sin(2 * np.pi * (phi - 0.1)) + 0.8 * control
  effect = _bump(phi, 0.3, 0.12) + 0.5 * _bump(phi, 0.6, 0.1)
  knee = (
    1000 * amp[3] * (_bump(phi, 0.12, 0.06) + 0.8 * _bump(phi, 0.45, 0.08))
    + knee_gain * effect * control * 10
  )
  muscle = 600 * amp[3] * _bump(phi, 0.2, 0.1) + muscle_gain * effect * control * 10
  return np.stack([heel, toe, thigh, ankle, knee, muscle, control], axis=-1)


def cyclic_demos(
  n_demos: int = 20,
  seed: int = 0,
  mean_length: int = 100,
  offset: float = 0.05,
  noise: float = 0.01,
) -> Demonstrations:
  """`n_demos` synthetic strides at 100 Hz with random length, amplitude and control offset."""
  rng = np.random.default_rng(seed)
  trajs = []
  for _ in range(n_demos):
    t = int(rng.integers(int(mean_length * 0.9), int(mean_length * 1.1) + 1))
    phi = np.linspace(0.0, 1.0, t)
    y = profiles(phi, 1.0 + 0.1 * rng.standard_normal(4), rng.uniform(-offset, offset))
    scale = np.abs(y).max(axis=0) + 1e-9
    trajs.append(y + noise * scale * rng.standard_normal(y.shape))
  return Demonstrations(SCHEMA, tuple(trajs), 100.0)


def stream(
  n_cycles: int = 3, seed: int = 1, length: int = 100, offset: float = 0.0, noise: float = 0.01
):
  """A continuous walk of `n_cycles` strides: `(observations (T, D), true_phase (T,))`."""
  rng = np.random.default_rng(seed)
  amp = 1.0 + 0.1 * rng.standard_normal(4)
  t = np.arange(n_cycles * length)
  phase = (t / (length - 1)) % 1.0
  y = profiles(phase, amp, offset)
  scale = np.abs(y).max(axis=0) + 1e-9
  return y + noise * scale * rng.standard_normal(y.shape), phase
