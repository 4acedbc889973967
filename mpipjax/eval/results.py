"""One controller's stride-level numbers from its closed-loop run (what Table 1 and its figures use).

Per-stride impulses, peaks, speed and symmetry (``biomech.metrics``), the knee-cost impulse, the
stride-mean offset command, each walker's local dynamic stability (Rosenstein exponent over its
first ``eval.lds_strides`` counted strides), the knee force over the gait cycle (Fig. 5) and the
observations of the tick Fig. 4 shows.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import config as config_lib
from mpipjax import data as data_lib
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.biomech import stability
from mpipjax.eval import closed_loop
from mpipjax.eval.store import ControllerResult
from mpipjax.primitives import IPModel

LDS_CHANNELS = (
  "thigh_angle_r",
  "thigh_angle_l",
  "thigh_velocity_r",
  "thigh_velocity_l",
  "prosthesis_ankle_angle",
  "prosthesis_ankle_velocity",
)


def knee_channel(cfg: config_lib.Config) -> str:
  """The knee channel of the knee cost and of the main knee impulse column."""
  return cfg.mpc.cost.knee_channels[0]


def derived_values(run: closed_loop.ClosedLoopRun) -> tuple[tuple[str, ...], np.ndarray]:
  """The run's channels plus ``muscle_groups_{r,l}``."""
  return data_lib.with_derived_channels(run.channels, run.values)


# One compiled program for every controller's run (dt and body mass are traced, not baked in).
_batched_stride_metrics = jax.jit(jax.vmap(metrics_lib.stride_metrics, in_axes=(0, 0, None, None)))


def knee_adduction_channels(names) -> tuple[str, ...] | None:
  """A 3D model's external knee adduction moment channels (r, l), None for a planar model."""
  kam = tuple(f"knee_adduction_moment_{s}" for s in ("r", "l"))
  return kam if all(c in names for c in kam) else None


def run_metrics(run: closed_loop.ClosedLoopRun):
  names, values = derived_values(run)
  kam = knee_adduction_channels(names)  # fills the medial knee impulse of a 3D world
  signals = jax.vmap(lambda v: metrics_lib.gait_signals(v, names, knee_adduction_channels=kam))(
    jnp.asarray(values)
  )
  strides = jax.tree.map(jnp.asarray, run.strides)
  return _batched_stride_metrics(signals, strides, run.dt, run.body_mass), names, values


def stride_integral(values, names, channel, strides, dt, positive=True):
  col = jnp.asarray(values[..., list(names).index(channel)])
  col = jnp.maximum(col, 0.0) if positive else col
  return np.asarray(
    jax.vmap(lambda x, w: metrics_lib.stride_integral(x, w, dt))(
      col, jax.tree.map(jnp.asarray, strides)
    )
  )


def stride_mean(signal, strides, dt):
  """Per-stride time average of a (n, T) signal."""
  s = jnp.asarray(signal)
  integral = jax.vmap(lambda x, w: metrics_lib.stride_integral(x, w, dt))(
    s, jax.tree.map(jnp.asarray, strides)
  )
  duration = (np.asarray(strides.stop) - np.asarray(strides.start)) * dt
  return np.where(np.asarray(strides.valid), np.asarray(integral) / np.maximum(duration, dt), 0.0)


@functools.partial(jax.jit, static_argnames=("k",))
def _lyapunov_walkers(state, strides, k: int):
  cfg = stability.LyapunovConfig()

  def one(args):
    x, w = args
    r = stability.stride_lyapunov(x, w, cfg, k)
    return jnp.where(r.ok & (jnp.sum(w.valid) >= k), r.exponent, jnp.nan)

  return jax.lax.map(one, (state, strides), batch_size=32)  # each walker: a (k*100)^2 matrix


def lyapunov(values, names, strides, k: int) -> np.ndarray:
  """Per-walker exponent (1/stride) of the ``LDS_CHANNELS`` state over the first `k` counted
  strides; NaN for a walker with fewer (one compiled program for every controller)."""
  n = values.shape[0]
  lc = stability.LyapunovConfig()
  valid = np.asarray(strides.valid)
  if k * lc.samples_per_stride < lc.min_points() or valid.shape[1] < k:
    return np.full(n, np.nan)
  # each walker's first k counted strides only: a (k*100)^2 distance matrix, not (S*100)^2
  first = np.argsort(~valid, axis=1, kind="stable")[:, :k]
  sub = type(strides)(*(jnp.asarray(np.take_along_axis(np.asarray(x), first, 1)) for x in strides))
  idx = [list(names).index(c) for c in LDS_CHANNELS]
  return np.asarray(_lyapunov_walkers(jnp.asarray(values[..., idx]), sub, k), np.float64)


KNEE_CURVE_POINTS = 101


def ankle_asymmetry(values, names, strides, prosthetic="prosthesis_ankle_angle", intact=None):
  """Per-stride ankle-angle asymmetry (deg), ``(n, S)``, 0 at uncounted strides: the RMS over
  the stride of ``a_p(phi) - a_i((phi + 1/2) mod 1)``, both resampled at 101 phases of the
  stride (the prosthetic ankle against the intact one half a cycle later: the quantity the
  ``ankle_symmetry`` cost penalises). ``intact``: the other side's ``ankle_angle_*``."""
  names = list(names)
  if intact is None:
    intact = "ankle_angle_l" if "ankle_angle_l" in names else "ankle_angle_r"
  p, i = names.index(prosthetic), names.index(intact)
  grid = np.linspace(0.0, 1.0, KNEE_CURVE_POINTS)
  start, stop, valid = (np.asarray(x) for x in strides)
  out = np.zeros(valid.shape)
  for w, s in zip(*np.nonzero(valid)):
    a, b = int(start[w, s]), int(stop[w, s])
    t = np.linspace(0.0, 1.0, b - a + 1)
    ap = np.interp(grid, t, values[w, a : b + 1, p])
    ai = np.interp((grid + 0.5) % 1.0, t, values[w, a : b + 1, i])
    out[w, s] = np.degrees(np.sqrt(np.mean((ap - ai) ** 2)))
  return out


def knee_curve(values, names, strides, channel, body_mass) -> tuple[np.ndarray, int]:
  """Mean and sd ``(2, 101)`` of `channel` (body weights) over the gait cycle of the counted
  strides (the paper's Fig. 5), and how many strides."""
  col = list(names).index(channel)
  grid = np.linspace(0, 100, KNEE_CURVE_POINTS)
  curves = []
  for w in range(values.shape[0]):
    for a, b, ok in zip(*(np.asarray(x[w]) for x in strides)):
      if ok:
        y = values[w, a : b + 1, col]
        curves.append(np.interp(grid, np.linspace(0, 100, len(y)), y))
  if not curves:
    return np.full((2, KNEE_CURVE_POINTS), np.nan), 0
  c = np.stack(curves) / (body_mass * 9.81)
  return np.stack([c.mean(0), c.std(0)]), len(c)


def fig4_observations(
  cfg: config_lib.Config, model: IPModel, run: closed_loop.ClosedLoopRun, names, values
) -> np.ndarray | None:
  """The filter's observations (NaN: not observed) of the first walker with a counted stride,
  up to early stance of that stride: the tick Fig. 4 shows. None without a counted stride."""
  every = cfg.eval.prosthesis_every
  obs_idx = [
    list(names).index(n) if g == "observed" else -1
    for n, g in zip(model.layout.names, model.layout.groups)
  ]
  with_stride = np.nonzero(np.asarray(run.strides.valid).any(1))[0]
  if not len(with_stride):
    return None
  w = int(with_stride[0])
  valid = np.asarray(run.strides.valid[w])
  a = int(np.asarray(run.strides.start[w])[valid][0])
  b = int(np.asarray(run.strides.stop[w])[valid][0])
  seq = values[w, : int(a + 0.15 * (b - a)) : every]
  return np.stack([seq[:, i] if i >= 0 else np.full(len(seq), np.nan) for i in obs_idx], 1)


def controller_result(
  cfg: config_lib.Config, model: IPModel, name: str, run: closed_loop.ClosedLoopRun
) -> ControllerResult:
  """The stride-level numbers of one controller's run (what the table and figures use)."""
  m, names, values = run_metrics(run)
  knee = knee_channel(cfg)
  extra = {
    "knee_cost_impulse": stride_integral(values, names, knee, run.strides, run.dt),
    "knee_contact_impulse_l": stride_integral(
      values, names, "knee_contact_vertical_l", run.strides, run.dt
    ),
    "offset_command": stride_mean(run.commands, run.strides, run.dt),
    "ankle_asymmetry": ankle_asymmetry(
      values,
      names,
      run.strides,
      intact=cfg.mpc.cost.intact_ankle if cfg.mpc.cost.intact_ankle in names else None,
    ),
  }
  curve, count = knee_curve(values, names, run.strides, knee, run.body_mass)
  return ControllerResult(
    name=name,
    metrics=jax.tree.map(np.asarray, m),
    extra=extra,
    fell=np.asarray(run.fell, bool),
    lds=lyapunov(values, names, run.strides, cfg.eval.lds_strides),
    forecast=closed_loop.forecast_nrmse(run, 1.0, names, values) if run.forecasts else None,
    knee_curve=curve,
    knee_strides=count,
    fig4_observations=fig4_observations(cfg, model, run, names, values)
    if name == "mpip_knee"
    else None,
    body_mass=float(run.body_mass),
  )
