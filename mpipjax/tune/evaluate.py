"""Scoring CMA-ES candidates: rollouts from nominal and perturbed starts, their summary, the cost.

A candidate is scored by ``rollouts`` rollouts: rollout 0 from the nominal start, the others
from starts with joint angles +- N(0, ``joint_sd``) and pelvis speed +- U(``speed_frac``), drawn
from the generation's seed (common random numbers: rollout k of every candidate sees the same
perturbation). In ``robust`` the odd rollouts wear the training prosthesis, the even ones the
passive one. The summary of each rollout (``cost.RolloutSummary``) is measured by the runner's
result and a ``LoadRecorder``; the candidate's cost is its rollouts' mean `cost.rollout_cost`.

The realism signals: q(.) is the ``load_percentile`` of a per-control-step signal over the
second half of the rollout (all of it after 1 s for a walker that falls before the half); L = the
sum of the tensions of the leg's knee-crossing muscles (HAM, RF, VAS, BFSH, GAS;
`continuation.knee_muscle_load`) in body weights, the muscle part of the bone-on-bone knee load;
G = that foot's load (heel + toe touch sensors) in body weights, which the intersegmental knee
reaction follows; A = 2 (s_p - s_o) / (s_p + s_o) the step-length asymmetry, s_p / s_o the mean
step length at prosthesis-side (right) / other heel strikes in the second half (heel-sphere x
distance, as the bar evaluation measures it); S = the sd of the leg's stride times (s, heel
strike to heel strike in the second half).
"""

from __future__ import annotations

import numpy as np

from mpipjax.biomech import strides as St
from mpipjax.sim import walker as W
from mpipjax.sim import world as world_lib
from mpipjax.tune import cost as cost_lib
from mpipjax.tune.config import TuneConfig
from mpipjax.tune.stages import Stage, decode

# How the tuner cuts strides: the walker's contact load held for 0.1 s, strikes >= 0.3 s apart
# (no toe taps or chatter; ``biomech.strides``' hold detector). The bar applies it to recorded
# loads (``tune.bar``); ``LoadRecorder`` applies the same rule online during the rollouts.
STRIDE_CUT = St.StrideCut(detector="hold", on=W.CONTACT_LOAD)


class LoadRecorder:
  """An ``on_step`` callback of a rollout runner: per control step, each walker's knee-crossing
  muscle load and foot load per leg (BW, NaN once fallen or before 1 s), and the step length and
  stride time at every heel strike of either leg in the second half (foot load rising above
  ``walker.CONTACT_LOAD`` and held for 0.1 s, >= 0.3 s after that leg's last strike)."""

  def __init__(self, tm: world_lib.World, n: int, t_half: float):
    self.idx, self.t_half = tm.sensors, t_half
    self.t: list[float] = []
    self.knee: list[np.ndarray] = []
    self.grf: list[np.ndarray] = []
    self.prev = np.ones((n, 2), bool)
    self.last = np.full((n, 2), -1.0)
    self.pending_t = np.full((n, 2), np.nan)  # a strike waiting for its 0.1 s hold
    self.pending_step = np.zeros((n, 2))
    self.step_sum = np.zeros((n, 2))
    self.step_n = np.zeros((n, 2))
    self.stride = np.zeros((3, n, 2))  # count, sum, sum of squares of second-half stride times

  def __call__(self, t, sd, state, ctrl, alive):
    idx = self.idx
    load = np.stack([sd[:, idx.heel[i]] + sd[:, idx.toe[i]] for i in range(2)], 1)
    load = load / idx.total_weight
    if t >= 1.0:
      keep = alive[:, None]
      self.t.append(t)
      self.knee.append(np.where(keep, world_lib.knee_muscle_load(sd, idx), np.nan))
      self.grf.append(np.where(keep, load, np.nan))
    contact = load > STRIDE_CUT.on
    pending = np.isfinite(self.pending_t)
    self.pending_t[pending & ~contact] = np.nan  # lifted before the hold: a toe tap
    done = pending & contact & (t - self.pending_t >= STRIDE_CUT.hold - 1e-9)
    if done.any():
      use = done & (self.last >= self.t_half) & alive[:, None]
      dt = np.where(use, self.pending_t - self.last, 0.0)
      self.stride += np.stack([use, dt, dt**2])
      self.last = np.where(done, self.pending_t, self.last)
      late = done & (self.pending_t >= self.t_half) & alive[:, None]
      self.step_sum += np.where(late, self.pending_step, 0.0)
      self.step_n += late
      self.pending_t[done] = np.nan
    rise = (
      contact
      & ~self.prev
      & (t - self.last >= STRIDE_CUT.min_gap)
      & alive[:, None]
      & ~np.isfinite(self.pending_t)
    )
    if rise.any():
      hx = np.stack([sd[:, idx.heel_x[i]] for i in range(2)], 1)
      self.pending_t = np.where(rise, t, self.pending_t)
      self.pending_step = np.where(rise, hx - hx[:, ::-1], self.pending_step)
    self.prev = contact

  def percentiles(self, q: float):
    """(n, 2) ``q``-th percentiles of the knee-muscle and foot loads: over the second half, or
    over everything after 1 s for walkers with fewer than 20 samples there (0 without any)."""
    t = np.asarray(self.t)
    out = []
    for x in (np.asarray(self.knee), np.asarray(self.grf)):
      if x.size == 0:
        out.append(np.zeros(self.step_n.shape))
        continue
      late = np.where((t >= self.t_half)[:, None, None], x, np.nan)
      few = (np.sum(np.isfinite(late[..., 0]), 0) < 20)[None, :, None]
      x = np.where(few, x, late)
      ok = np.isfinite(x).any(0)
      with np.errstate(all="ignore"):
        p = np.nanpercentile(np.where(ok[None], x, 0.0), q, axis=0)
      out.append(np.where(ok, p, 0.0))
    return out[0], out[1]

  def stride_sd(self) -> np.ndarray:
    """(n, 2) sd of each leg's stride times (s) in the second half; 0 with < 3 strides."""
    k, s1, s2 = self.stride
    var = s2 / np.maximum(k, 1) - (s1 / np.maximum(k, 1)) ** 2
    return np.where(k >= 3, np.sqrt(np.maximum(var, 0.0)), 0.0)

  def asymmetry(self) -> np.ndarray:
    """(n,) step-length asymmetry 2 (s_r - s_l) / (s_r + s_l); 0 with < 2 strikes of a leg."""
    s = self.step_sum / np.maximum(self.step_n, 1)
    ok = (self.step_n >= 2).all(1) & (np.abs(s.sum(1)) > 1e-3)
    return np.where(ok, 2 * (s[:, 0] - s[:, 1]) / np.where(ok, s.sum(1), 1.0), 0.0)


def start_states(stage: Stage, params: W.WalkerParams, cfg: TuneConfig, n: int, k: int, seed):
  """(n * k, nstate) start states of ``n`` candidates x ``k`` rollouts, candidate-major.

  ``params`` are batched (n * k, candidate-major). Rollout 0 starts from the nominal state, rollout
  j > 0 from one perturbed by ``np.random.default_rng([seed, j])``, the same for every candidate.
  """
  states = []
  for j in range(k):
    sub = W.WalkerParams(params.reflex[j::k], params.init[j::k])
    rng = np.random.default_rng([seed, j]) if j > 0 else None
    states.append(
      world_lib.initial_states(
        stage.tm,
        sub,
        rng,
        n,
        joint_sd=cfg.joint_sd if j else 0.0,
        speed_frac=cfg.speed_frac if j else 0.0,
      )
    )
  return np.stack(states, 1).reshape(n * k, -1)


def evaluate(
  stage: Stage, xs: np.ndarray, cfg: TuneConfig, gen_seed: int, rollouts: int | None = None
):
  """The cost of each candidate over ``rollouts`` starts (default ``cfg.rollouts``).

  Args:
    stage: the stage (model, runner, prosthesis).
    xs: (P, D) search vectors.
    cfg: the tuner's settings (cost, perturbations, duration).
    gen_seed: seed of the perturbed starts and the random prosthesis offsets.
    rollouts: starts per candidate; ``None`` is ``cfg.rollouts``.

  Returns:
    ``(cost, info)``: the (P,) mean cost over each candidate's rollouts, and a dict of (P, K)
    per-rollout arrays (``alive``, ``speed``, ``ok``, ``strides``, ``effort``, ``asym``), (P, K, 2)
    per-leg ones (``knee_load``, ``grf``, ``stride_sd``), (P, K, len(cost.TERM_NAMES))
    ``terms`` (unweighted term values) and ``steps`` (physics steps simulated, a float).
  """
  P = xs.shape[0]
  K = cfg.rollouts if rollouts is None else rollouts
  params = decode(np.repeat(xs, K, axis=0), stage.symmetric, stage.width)
  states = start_states(stage, params, cfg, P, K, gen_seed)
  offsets = None
  if stage.offset_policy:
    # Odd rollouts see the training prosthesis, even ones the passive one (offset 0).
    offsets = stage.offset_policy(gen_seed, (np.arange(P * K) % K) % 2 == 1)
  T = cfg.duration
  qx = 1 + stage.tm.layout.root_x_qpos
  x_half = states[:, qx].copy()

  loads = LoadRecorder(stage.tm, P * K, 0.5 * T)

  def at_half(t, sd, state, ctrl, alive):
    if abs(t - 0.5 * T) < 0.5 * cfg.control_dt:
      x_half[:] = state[:, qx]
    loads(t, sd, state, ctrl, alive)

  r = stage.runner.run(params, states, prosthesis=offsets, on_step=at_half)
  # Speed: steady state (the second half) for walkers that survive, average before a fall
  # otherwise, so the start-up momentum does not count.
  v = np.where(
    r.time_alive >= T - 1e-6,
    (states[:, qx] + r.distance - x_half) / (0.5 * T),
    r.distance / np.maximum(r.time_alive, 0.5),
  )
  knee, grf = loads.percentiles(cfg.cost.load_percentile)
  summary = cost_lib.RolloutSummary(
    duration=T,
    time_alive=r.time_alive,
    distance=r.distance,
    speed=v,
    effort=r.effort,
    strides_per_s=r.strikes / np.maximum(r.time_alive, 0.5),
    knee_load=knee,
    grf=grf,
    asymmetry=loads.asymmetry(),
    stride_sd=loads.stride_sd(),
  )
  values = cost_lib.terms(summary, cfg.cost)
  cost = cost_lib.total(values, cfg.cost.weights).reshape(P, K)
  ok = cost_lib.passes(summary, cfg.cost).reshape(P, K)
  info = dict(
    alive=r.time_alive.reshape(P, K),
    speed=v.reshape(P, K),
    ok=ok,
    strides=r.strikes.reshape(P, K),
    effort=r.effort.reshape(P, K),
    knee_load=knee.reshape(P, K, 2),
    grf=grf.reshape(P, K, 2),
    asym=summary.asymmetry.reshape(P, K),
    stride_sd=summary.stride_sd.reshape(P, K, 2),
    terms=np.stack([values[n] for n in cost_lib.TERM_NAMES], -1).reshape(P, K, -1),
    steps=float(np.sum(r.time_alive)) / stage.tm.model.opt.timestep,
  )
  return cost.mean(1), info
