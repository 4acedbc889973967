"""The tuned walker against the issue's bars: many walkers from perturbed starts.

`evaluate_bar` walks ``n`` copies of a walker from perturbed starts (joint angles sd 0.02 rad,
pelvis speed +-5 %) and reports how many walk the required strides without falling, their speed,
stride times, stance fractions, step lengths and asymmetry, and, from the logged sensors of a few
of them, the knee reaction and contact peaks per stride (BW); and the falls per 100 strides
walked with their exact Poisson interval, with the fraction that rate projects to walk the
required strides under a constant hazard (``exp(-rate x strides)``): a walker far from the bar
is measured more finely by its fall rate over many strides than by a pass count.
``experiments/tune_walker.py evaluate`` is its command line.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mpipjax.biomech import stats as stats_lib
from mpipjax.biomech import strides as St
from mpipjax.sim import demos as D
from mpipjax.sim import engines
from mpipjax.sim import model as M
from mpipjax.sim import walker as W
from mpipjax.sim import world as world_lib
from mpipjax.sim.step import RolloutConfig
from mpipjax.tune.evaluate import STRIDE_CUT

# The standing height (m) the knee adduction moment is normalised by (%BW x height): the
# subject of OpenSim's gait2392 (1.80 m, 75.16 kg), from which MyoLeg26's legs descend.
MODEL_HEIGHT = 1.80


class GaitRecorder:
  """Per-walker foot loads and foot positions of both legs at every control step; heel strikes
  (:data:`STRIDE_CUT`) and toe-offs after. Call :meth:`stack` once the rollouts end, before
  :meth:`strikes` and :meth:`metrics`."""

  def __init__(self, tm: world_lib.World, n: int, control_dt: float):
    self.idx, self.n, self.dt = tm.sensors, n, control_dt
    self.three_d = tm.sensors.pelvis_quat >= 0  # heel y too: step widths
    self._load_steps: list[np.ndarray] = []
    self._fx_steps: list[np.ndarray] = []
    self._fy_steps: list[np.ndarray] = []
    self.load = self.fx = self.fy = np.zeros((0, n, 2))  # (T, n, 2) once stacked

  def __call__(self, t, sd, state, ctrl, alive):
    idx = self.idx
    self._load_steps.append(
      np.stack([(sd[:, idx.heel[i]] + sd[:, idx.toe[i]]) / idx.total_weight for i in range(2)], 1)
    )
    self._fx_steps.append(np.stack([sd[:, idx.heel_x[i]] for i in range(2)], 1))  # heel x
    if self.three_d:  # the heel position sensor's y (world +y: the model's left)
      self._fy_steps.append(np.stack([sd[:, idx.heel_x[i] + 1] for i in range(2)], 1))

  def stack(self) -> None:
    """The recorded steps as ``(T, n, 2)`` arrays (once: each walker and leg reads them)."""
    self.load, self.fx = np.array(self._load_steps), np.array(self._fx_steps)
    if self.three_d:
      self.fy = np.array(self._fy_steps)

  def strikes(self, w: int, leg: int, t_alive: float) -> np.ndarray:
    load = self.load[: int(t_alive / self.dt), w, leg]
    return St.heel_strikes(load, self.dt, STRIDE_CUT)

  def metrics(self, w: int, t_alive: float, skip: int = 3):
    """Stride time, stance fraction and step length per leg for walker w (a 3D world: and the
    step width, the heels' mediolateral distance at each heel strike)."""
    load = self.load[:, w]
    fx = self.fx[:, w]
    out = {}
    for i in range(2):
      hs = self.strikes(w, i, t_alive)[skip:]
      on = load[:, i] > W.CONTACT_LOAD
      stance = []
      for a, b in zip(hs[:-1], hs[1:]):
        off = np.nonzero(~on[a:b])[0]
        if len(off):
          stance.append(off[0] / (b - a))
      out[f"stride_{i}"] = np.diff(hs) * self.dt
      out[f"stance_{i}"] = np.array(stance)
      out[f"step_{i}"] = fx[hs, i] - fx[hs, 1 - i]
      if self.three_d:
        out[f"width_{i}"] = np.abs(self.fy[hs, w, i] - self.fy[hs, w, 1 - i])
    return out


def evaluate_bar(
  tm: world_lib.World,
  params: W.WalkerParams,
  n: int,
  strides: int,
  duration: float,
  offsets,
  seed: int,
  threads,
  control_dt: float,
  knee_walkers: int = 4,
  engine: str = "mujoco",
  frontal_assist: float = 0.0,
):
  """``n`` walkers from perturbed starts (joint angles sd 0.02 rad, pelvis speed +-5 %): how many
  walk ``strides`` strides (spring-side / right heel strikes) without falling, and gait metrics.

  Args:
    tm: the tuning model to walk.
    params: one walker (unbatched).
    n: walkers.
    strides: strides a walker must walk to pass.
    duration: simulated seconds per walker.
    offsets: the prosthesis offsets (None, or a ``prosthesis.StrideOffsetPolicy``).
    seed: seed of the perturbed starts.
    threads: MuJoCo threads (None: one per core).
    control_dt: walker control period (s).
    knee_walkers: walkers (of the first) whose knee reaction and contact peaks are measured from
      logged plain-MuJoCo rollouts of at most 20 s.
    engine: ``"mujoco"`` or ``"mjx"`` for the bar's rollouts.
    frontal_assist: a 3D world's pelvis assist (``RolloutConfig.frontal_assist``; 0 for a bar).

  Returns:
    A JSON-able dict of the results.
  """
  rng = np.random.default_rng(seed)
  states = world_lib.initial_states(tm, params, rng, n, joint_sd=0.02, speed_frac=0.05)
  batched = W.tile_params(params, n)
  rc = RolloutConfig(duration=duration, control_dt=control_dt, frontal_assist=frontal_assist)
  runner = engines.make(engine, tm, rc, nthread=threads)
  rec = GaitRecorder(tm, n, control_dt)
  t0 = time.time()
  r = runner.run(batched, states, prosthesis=offsets, on_step=rec)
  wall = time.time() - t0
  rec.stack()
  leg = tm.spring_side if tm.spring_side >= 0 else 0
  n_strides = np.array([max(len(rec.strikes(w, leg, r.time_alive[w])) - 1, 0) for w in range(n)])
  walked_ok = n_strides >= strides
  ms = [rec.metrics(w, r.time_alive[w]) for w in range(n)]
  cat = lambda k: (
    np.concatenate([m[k] for m in ms if len(m[k])]) if any(len(m[k]) for m in ms) else np.zeros(0)
  )
  speed = r.distance / np.maximum(r.time_alive, 1e-3)
  step_p, step_o = cat(f"step_{leg}"), cat(f"step_{1 - leg}")
  sl_p, sl_o = (
    float(np.mean(step_p)) if len(step_p) else float("nan"),
    float(np.mean(step_o)) if len(step_o) else float("nan"),
  )
  # falls per stride walked (the counted leg's complete strides, before a fall or the end)
  falls = int(np.sum(r.fell))
  exposure = int(np.sum(n_strides))
  rate = stats_lib.rate_ci(falls, exposure) if exposure > 0 else None
  res = dict(
    walkers=n,
    strides_required=strides,
    walked_fraction=float(np.mean(walked_ok)),
    fell_fraction=float(np.mean(r.fell)),
    median_strides=float(np.median(n_strides)),
    strides_walked=exposure,
    falls_per_100_strides=(
      [100 * rate.rate, 100 * rate.ci_low, 100 * rate.ci_high] if rate is not None else None
    ),
    projected_walked_fraction=(
      [math.exp(-x * strides) for x in (rate.rate, rate.ci_high, rate.ci_low)]
      if rate is not None
      else None
    ),
    fall_time_median_s=float(np.median(r.time_alive[r.fell])) if falls else None,
    speed_mean=float(np.mean(speed[walked_ok])) if walked_ok.any() else float(np.mean(speed)),
    speed_sd=float(np.std(speed[walked_ok])) if walked_ok.any() else float(np.std(speed)),
    speed_in_band_fraction=float(np.mean(walked_ok & (speed >= 0.9) & (speed <= 1.4))),
    stride_time_mean=[
      float(np.mean(cat(f"stride_{i}"))) if len(cat(f"stride_{i}")) else None for i in range(2)
    ],
    stride_time_sd=[
      float(np.std(cat(f"stride_{i}"))) if len(cat(f"stride_{i}")) else None for i in range(2)
    ],
    stance_fraction=[
      float(np.mean(cat(f"stance_{i}"))) if len(cat(f"stance_{i}")) else None for i in range(2)
    ],
    step_length=[sl_p, sl_o],
    step_length_asymmetry_pct=float(200 * (sl_p - sl_o) / (sl_p + sl_o)),
    legs_order="[spring/right side, other side]" if leg == 0 else "[left, right]",
    wall_s=round(wall, 1),
    physics_steps_per_s=float(np.sum(r.time_alive) / tm.model.opt.timestep / wall),
  )
  if rec.three_d:
    width = np.concatenate([cat("width_0"), cat("width_1")])
    res["step_width_m"] = float(np.mean(width)) if len(width) else None
    res["step_width_sd_m"] = float(np.std(width)) if len(width) else None
  # Knee reaction peaks (BW) and offset-load relation on a few walkers, from sensors.read_mujoco.
  k = min(knee_walkers, n)
  if k > 0:
    runner_k = engines.MujocoEngine(
      tm,
      RolloutConfig(
        duration=min(duration, 20.0), control_dt=control_dt, frontal_assist=frontal_assist
      ),
      nthread=threads,
    )
    sub = W.WalkerParams(batched.reflex[:k], batched.init[:k])
    rk = runner_k.run(sub, states[:k], prosthesis=offsets, log=True)
    assert rk.log is not None  # log=True
    bw = tm.sensors.total_weight
    peaks: dict[int, list[float]] = {0: [], 1: [], 2: [], 3: []}
    kam_peaks: list[list[float]] = [[], []]  # a 3D world's, %BW x height, per leg
    for w in range(k):
      T = int(rk.time_alive[w] / control_dt)
      ch, chans = D.channel_samples(tm, rk.log["state"][w, :T], rk.log["ctrl"][w, :T])
      names = [c[0] for c in chans]
      kr = np.stack(
        [ch[:, names.index(f"knee_reaction_vertical_{s}")] for s in M.SIDES]
        + [ch[:, names.index(f"knee_contact_vertical_{s}")] for s in M.SIDES],
        1,
      )
      idx = tm.sensors
      load = (
        rk.log["sensordata"][w, :T, idx.heel[leg]] + rk.log["sensordata"][w, :T, idx.toe[leg]]
      ) / idx.total_weight
      strikes = list(St.heel_strikes(load, control_dt, STRIDE_CUT))
      kam = [names.index(f"knee_adduction_moment_{s}") for s in M.SIDES if rec.three_d]
      for a, b in zip(strikes[1:-1], strikes[2:]):
        for s in range(4):
          peaks[s].append(kr[a:b, s].max() / bw)
        for s, c in enumerate(kam):
          kam_peaks[s].append(100.0 * ch[a:b, c].max() / (bw * MODEL_HEIGHT))
    res["knee_reaction_peak_bw"] = [
      float(np.mean(peaks[0])) if peaks[0] else None,
      float(np.mean(peaks[1])) if peaks[1] else None,
    ]
    res["knee_contact_peak_bw"] = [
      float(np.mean(peaks[2])) if peaks[2] else None,
      float(np.mean(peaks[3])) if peaks[3] else None,
    ]
    res["knee_peak_strides"] = len(peaks[0])
    res["knee_reaction_legs"] = "[r, l]"
    if rec.three_d:  # healthy walking: peaks of about 2.5-3.5 %BW x height
      res["knee_adduction_peak_pct_bw_ht"] = [float(np.mean(p)) if p else None for p in kam_peaks]
  return res
