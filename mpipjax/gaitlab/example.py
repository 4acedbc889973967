"""The README's worked example: a small synthetic gait-lab session written as C3D files, and the
forecast figure of an IP trained on it.

:func:`write_session` writes treadmill walking of a planar leg as a gait lab records it: markers
(hip, knee, ankle, heel, toe; mm), model-output joint angles (deg), one force plate under the
prosthetic (right) foot (1000 Hz analogs), the prosthesis's logged ankle offset (an analog
channel, rad) and "Foot Strike" events. Each stride has its own duration (1.0-1.2 s) and its
own constant-plus-sine offset, and the vertical GRF grows with the offset, so the knee load that
inverse dynamics finds depends on the control. ``configs/gaitlab_example.toml`` maps these
signals onto an IP's channels.

:func:`forecast_figure` filters the first part of a held-out stride (observed channels only)
with the EnBIP filter and draws the posterior of the latent channels over the whole stride
against what inverse dynamics gave, with the prior for comparison.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from mpipjax.gaitlab import c3d

__all__ = ["write_session", "forecast", "forecast_figure"]

_RATE = 100.0
_RATIO = 10  # analog samples per frame
_BODY_WEIGHT = 75.0 * 9.81
_THIGH, _SHANK = 0.42, 0.41  # m


def _bump(phi, centre, width):
  d = (phi - centre + 0.5) % 1.0 - 0.5
  return np.exp(-0.5 * (d / width) ** 2)


def _limb(phi, offset):
  """Points (m, z up, x forward; the hip above the origin), angles (rad) and the foot's GRF (N)
  and COP (m) at stride phases `phi` for per-sample control `offset`."""
  thigh = 0.35 * np.cos(2 * np.pi * phi) + 0.05
  knee_flexion = 0.08 + 0.55 * _bump(phi, 0.72, 0.09) + 0.2 * _bump(phi, 0.15, 0.06)
  ankle = 0.15 * np.sin(2 * np.pi * (phi - 0.1)) + 0.8 * offset
  shank = thigh - knee_flexion
  zero = 0 * phi
  hip = np.stack([zero, zero, 0.92 + 0.02 * np.cos(4 * np.pi * phi)], 1)
  knee = hip + _THIGH * np.stack([np.sin(thigh), zero, -np.cos(thigh)], 1)
  ank = knee + _SHANK * np.stack([np.sin(shank), zero, -np.cos(shank)], 1)
  pitch = shank - ankle  # the foot's angle to the floor
  along = np.stack([np.cos(pitch), zero, np.sin(pitch)], 1)
  down = np.stack([np.sin(pitch), zero, -np.cos(pitch)], 1)
  heel = ank - 0.05 * along + 0.07 * down
  toe = ank + 0.16 * along + 0.07 * down
  x = np.clip(phi / 0.62, 0.0, 1.0)
  stance = phi < 0.62
  amplitude = _BODY_WEIGHT * (1.0 + 2.0 * offset)
  vertical = np.where(stance, amplitude * (np.sin(np.pi * x) + 0.25 * np.sin(3 * np.pi * x)), 0)
  ap = np.where(stance, -0.2 * _BODY_WEIGHT * np.sin(2 * np.pi * x), 0.0)
  grf = np.stack([ap, zero, vertical], 1)
  cop_x = heel[:, 0] + x * (toe[:, 0] - heel[:, 0])
  cop = np.stack([cop_x, zero - 0.1, zero], 1)
  points = {"RHIP": hip, "RKNE": knee, "RANK": ank, "RHEE": heel, "RTOE": toe}
  angles = {"RThighAngles": thigh, "RKneeAngles": knee_flexion, "RAnkleAngles": ankle}
  return points, angles, grf, cop


def _trial(rng, strides: int):
  durations = rng.uniform(1.0, 1.2, strides)
  strikes = np.concatenate([[0.3], 0.3 + np.cumsum(durations)])
  end = strikes[-1] + 0.3
  n = int(round(end * _RATE))
  t = np.arange(n * _RATIO) / (_RATE * _RATIO)
  k = np.clip(np.searchsorted(strikes, t, side="right") - 1, 0, strides - 1)
  phi = np.clip((t - strikes[k]) / durations[k], 0.0, None)
  phi = np.where(t < strikes[0], 1.0 + (t - strikes[0]) / durations[0], phi) % 1.0
  level = rng.uniform(-0.05, 0.05, strides)
  offset = level[k] + 0.03 * np.sin(2 * np.pi * phi)
  points, angles, grf, cop = _limb(phi, offset)
  return t, strikes, points, angles, grf, cop, offset


def write_session(
  folder: str | os.PathLike, trials: int = 4, strides: int = 8, seed: int = 0
) -> list[str]:
  """Write `trials` C3D files of `strides` strides each into `folder`; returns their paths.

  Markers carry 0.5 mm and forces 5 N of Gaussian noise.
  """
  rng = np.random.default_rng(seed)
  os.makedirs(folder, exist_ok=True)
  paths = []
  for i in range(trials):
    t, strikes, points, angles, grf, cop, offset = _trial(rng, strides)
    frames = slice(None, None, _RATIO)
    markers = {k: 1000 * v[frames] + rng.normal(0, 0.5, v[frames].shape) for k, v in points.items()}
    angle_points = {
      k: np.stack([np.rad2deg(v[frames]), 0 * v[frames], 0 * v[frames]], 1)
      for k, v in angles.items()
    }
    grf = grf + rng.normal(0, 5.0, grf.shape) * (grf[:, 2:3] > 0)
    path = os.path.join(os.fspath(folder), f"walk_{i + 1:02d}.c3d")
    c3d.write(
      path,
      _RATE,
      markers,
      angles=angle_points,
      analogs={"ProsthesisOffset": (offset, "rad")},
      analog_ratio=_RATIO,
      plates=((grf, 1000 * cop),),
      events=tuple((float(s), "Right", "Foot Strike") for s in strikes),
    )
    paths.append(path)
  return paths


def forecast(model, stride: np.ndarray, observe_fraction: float, cfg=None, points: int = 101):
  """Filter the first `observe_fraction` of `stride` (``(T, D)``, the model's channels) seeing
  only the observed channels, from phase 0 (a stride starts at heel strike).

  Returns:
    ``(phase, mean, sd, seen)``: ``(points,)`` phases, the posterior mean and sd of every
    channel there ``(points, D)``, and the number of samples seen.
  """
  import jax
  import jax.numpy as jnp

  from mpipjax import config as config_lib
  from mpipjax import enkf

  cfg = cfg or config_lib.Config()
  filter_config, params = cfg.filter.build(model)
  seen = max(2, int(round(observe_fraction * stride.shape[0])))
  observed = np.array([g == "observed" for g in model.layout.groups])
  mask = np.broadcast_to(observed, (seen, stride.shape[1]))
  state0 = enkf.init(model, filter_config, params, jax.random.PRNGKey(cfg.filter.seed))
  state, _ = enkf.filter(
    model, params, state0, jnp.asarray(stride[:seen]), mask, method=filter_config.update
  )
  phase = np.linspace(0.0, 1.0, points)
  mean, var = enkf.forecast(model, state, jnp.asarray(phase), relative=False)
  return phase, np.asarray(mean), np.sqrt(np.asarray(var)), seen


def forecast_figure(
  model,
  stride: np.ndarray,
  path: str | os.PathLike,
  observe_fraction: float = 0.4,
  channels: Sequence[str] | None = None,
  cfg=None,
) -> dict[str, dict[str, float]]:
  """Draw the forecast of the latent `channels` (default: every latent one) of a held-out
  stride after `observe_fraction` of it was seen, and return per channel the RMSE over the
  unseen part of the forecast and of the prior mean (the demonstrations' mean stride)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  layout = model.layout
  names = list(channels or [n for n, g in zip(layout.names, layout.groups) if g == "latent"])
  phase, mean, sd, seen = forecast(model, stride, observe_fraction, cfg)
  prior = np.asarray(model.trajectory(model.weight_mean, phase))
  truth_phase = np.linspace(0.0, 1.0, stride.shape[0])
  fig, axes = plt.subplots(len(names), 1, figsize=(7, 3.2 * len(names)), squeeze=False)
  out = {}
  unseen = phase >= truth_phase[seen - 1]
  for ax, name in zip(axes[:, 0], names):
    d = layout.index(name)
    truth = np.interp(phase, truth_phase, stride[:, d])
    ax.plot(100 * truth_phase, stride[:, d], "k", lw=2, label="held-out stride (inverse dynamics)")
    ax.plot(100 * phase, prior[:, d], color="0.6", ls="--", label="prior mean (no observation)")
    ax.plot(100 * phase, mean[:, d], color="C0", label="forecast (posterior mean)")
    ax.fill_between(
      100 * phase,
      mean[:, d] - 2 * sd[:, d],
      mean[:, d] + 2 * sd[:, d],
      color="C0",
      alpha=0.2,
      label="± 2 sd of the ensemble",
    )
    ax.axvspan(0, 100 * truth_phase[seen - 1], color="C2", alpha=0.08, label="sensors seen")
    ax.set_xlabel("gait cycle (%), from prosthetic heel strike")
    ax.set_ylabel(f"{name} ({layout.units[d]})")
    ax.legend(fontsize=8, loc="best")
    out[name] = {
      "forecast_rmse": float(np.sqrt(np.mean((mean[unseen, d] - truth[unseen]) ** 2))),
      "prior_rmse": float(np.sqrt(np.mean((prior[unseen, d] - truth[unseen]) ** 2))),
    }
  fig.suptitle(
    f"Latent forecast after {100 * observe_fraction:.0f}% of a held-out stride (observed channels only)"
  )
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return out
