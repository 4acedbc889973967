"""Tune the reflex walker by CMA-ES (evosax) in stages, each from the last good solution.

Stages (``--stages``, run in order):
  intact        the intact planar model, symmetric reflex multipliers (51 + 26 dims), from a
                published MyoAssist 2D set or a committed file (validates the port);
  cont:<a>      the intact model with the prosthesis-side ankle blended to the spring by ``a``
                (muscle force x (1 - a), spring a k, masses blended; ``continuation.py``),
                asymmetric reflex multipliers (2 x 51 + 26 dims);
  amputee       the transtibial amputee model (``model.py``), passive prosthesis (offset 0);
  robust        the amputee with the training prosthesis (quasi-passive curve + random offsets
                resampled per stride) and perturbed starts.

Cost per rollout (mean over ``--rollouts`` per candidate: rollout 0 from the nominal start, the
others from starts with joint angles +- N(0, 0.02 rad) and pelvis speed +-5 %):

    J = 100 (1 - t_alive / T) + 20 (1 - min(1, x / (v_lo T))) + 10 ((|v - v_c| - w)_+ / 0.2)^2
        + 10 effort + 5 (strides/s - 1.05)_+
        + w_k sum_legs (q(L) - L_t)_+ + w_g sum_legs (q(G) - G_t)_+ + w_a (|A| - A_t)_+
        + w_s sum_legs (S - S_t)_+

with v = x / t_alive, the target band [v_lo, v_hi] = v_c -+ w and effort the mean squared
excitation. The last four are realism terms, off by default (weights 0: the cost above):
q(.) is the ``--load-percentile`` (98th: a per-stride-peak-like value) of a per-control-step
signal over the second half of the rollout (all of it after 1 s for a walker that falls before
the half); L = sum of the tensions of the leg's knee-crossing muscles (HAM, RF, VAS, BFSH, GAS;
``continuation.knee_muscle_load``) in body weights, the muscle part of the bone-on-bone knee
load, ``--knee-weight`` w_k per BW over ``--knee-target`` L_t; G = that foot's load (heel + toe
touch sensors) in body weights, which the intersegmental knee reaction follows,
``--grf-weight`` w_g over ``--grf-target`` G_t; A = 2 (s_p - s_o) / (s_p + s_o) the step-length
asymmetry, s_p / s_o the mean step length at prosthesis-side (right) / other heel strikes in the
second half (heel-sphere x distance, as the bar evaluation measures it), ``--asym-weight`` w_a
over ``--asym-target`` A_t; S = the sd of the leg's stride times (s, heel strike to heel strike
in the second half), a gait that wanders from stride to stride being one that falls later than
T, ``--stride-sd-weight`` w_s per second over ``--stride-sd-target`` S_t.

A stage ends when its best candidate's rollouts all survive T at v >= v_lo (or after
``--max-generations``); ``--min-generations`` forces refinement. ``--keep-ok`` ranks a candidate
whose rollouts all pass above any that does not (for the stage's best and the final re-score),
so that the realism terms cannot buy a late fall. ``--start-scale`` scales named reflex
multipliers of the start set (a hand-made first step, e.g. ``1_VAS_FG=0.6``).

Engines (``--engine``): ``mujoco`` steps every candidate's rollouts as plain-MuJoCo ``MjData``
in threads with the JAX walker vmapped once per control step (``continuation.BatchRunner``, CPU);
``mjx`` runs them as one batched float64 MJX program (``continuation.MjxBatchRunner``, for a GPU;
the same cost, the random training offsets drawn by ``jax.random``). ``bench_tune_walker.py``
measures both side by side.

Resumable: the CMA-ES state, stage index and best solution are saved with orbax every
``--checkpoint-every`` generations under ``OUT/ckpt``; rerun with the same OUT to resume.
Best parameters per stage go to ``OUT/walker_<stage>.json`` (with command, seed, MuJoCo version).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from mpipjax.sim import continuation as C  # noqa: E402
from mpipjax.sim import model as M  # noqa: E402
from mpipjax.sim import walker as W  # noqa: E402


def load_start(path: str) -> W.WalkerParams:
  """A committed JSON set, or a published MyoAssist 2D text file (first 77 multipliers)."""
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
  """``spec`` "NAME=F,..." multiplies the named reflex multipliers of both legs by F."""
  reflex = np.array(params.reflex, np.float32)
  for item in filter(None, spec.split(",")):
    name, _, f = item.partition("=")
    if name not in W.REFLEX_NAMES:
      raise ValueError(f"--start-scale: unknown reflex parameter {name!r}; see walker.REFLEX_NAMES")
    reflex[..., W.REFLEX_NAMES.index(name)] *= float(f)
  return W.WalkerParams(reflex, params.init)


def encode(params: W.WalkerParams, symmetric: bool) -> np.ndarray:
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


class Stage:
  def __init__(self, name: str, args):
    self.name = name
    self.offsets = None
    if name == "intact":
      self.tm = C.tuning_model(
        M.ModelConfig(variant="intact", visual_meshes=False, timestep=args.timestep)
      )
      self.symmetric = True
    elif name.startswith("cont:"):
      a = float(name.split(":")[1])
      cfg = M.ModelConfig(
        variant="intact",
        visual_meshes=False,
        timestep=args.timestep,
        ankle_stiffness=args.stiffness,
      )
      self.tm = C.tuning_model(cfg, continuation_side="r")
      base = C.tuning_model(cfg, continuation_side="r").model
      C.set_continuation(self.tm, a, base)
      self.symmetric = False
    elif name in ("amputee", "robust"):
      self.tm = C.tuning_model(
        M.ModelConfig(
          variant="amputee",
          visual_meshes=False,
          timestep=args.timestep,
          ankle_stiffness=args.stiffness,
        )
      )
      self.symmetric = False
      if name == "robust":
        self.offsets = lambda seed, mask: C.StrideOffsetPolicy(
          quasi_passive=args.qp_amplitude,
          random=args.random_offset,
          seed=seed,
          control_dt=args.control_dt,
          mask=mask,
        )
    else:
      raise ValueError(f"--stages: unknown stage {name!r}")
    rc = C.RolloutConfig(duration=args.duration, control_dt=args.control_dt)
    if args.engine == "mjx":  # after set_continuation: the MJX model copies the blended one
      # one compiled program for the generations, the start and the re-score
      batch = max(args.popsize * args.rollouts, 2 * args.final_rollouts)
      self.runner = C.MjxBatchRunner(
        self.tm, rc, chunk_seconds=args.chunk_seconds, batch_size=batch
      )
    else:
      self.runner = C.BatchRunner(self.tm, rc, nthread=args.threads)


class LoadRecorder:
  """An ``on_step`` callback for ``evaluate``: per control step, each walker's knee-crossing
  muscle load and foot load per leg (BW, NaN once fallen or before 1 s), and the step length and
  stride time at every heel strike of either leg in the second half (as ``GaitRecorder``: foot
  load rising above ``CONTACT_LOAD`` and held for 0.1 s, >= 0.3 s after that leg's last strike)."""

  def __init__(self, tm: C.TuningModel, n: int, t_half: float):
    self.idx, self.t_half = tm.sensors, t_half
    self.t, self.knee, self.grf = [], [], []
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
      self.knee.append(np.where(keep, C.knee_muscle_load(sd, idx), np.nan))
      self.grf.append(np.where(keep, load, np.nan))
    contact = load > W.CONTACT_LOAD
    pending = np.isfinite(self.pending_t)
    self.pending_t[pending & ~contact] = np.nan  # lifted before the hold: a toe tap
    done = pending & contact & (t - self.pending_t >= 0.1 - 1e-9)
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
      contact & ~self.prev & (t - self.last >= 0.3) & alive[:, None] & ~np.isfinite(self.pending_t)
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


def evaluate(stage: Stage, xs: np.ndarray, args, gen_seed: int):
  """Cost of each candidate (P, D) over ``args.rollouts`` starts; returns (cost, info)."""
  P, K = xs.shape[0], args.rollouts
  params = decode(np.repeat(xs, K, axis=0), stage.symmetric)
  states = []
  for k in range(K):
    # Common random numbers: rollout k of every candidate sees the same perturbation.
    sub = W.WalkerParams(params.reflex[k::K], params.init[k::K])
    rng = np.random.default_rng([gen_seed, k]) if k > 0 else None
    states.append(
      C.initial_states(
        stage.tm,
        sub,
        rng,
        P,
        joint_sd=args.joint_sd if k else 0.0,
        speed_frac=args.speed_frac if k else 0.0,
      )
    )
  states = np.stack(states, 1).reshape(P * K, -1)
  offsets = None
  if stage.offsets:
    # Odd rollouts see the training prosthesis, even ones the passive one (offset 0).
    offsets = stage.offsets(gen_seed, (np.arange(P * K) % K) % 2 == 1)
  T = args.duration
  qx = 1 + stage.tm.layout.root_x_qpos
  x_half = states[:, qx].copy()

  loads = LoadRecorder(stage.tm, P * K, 0.5 * T)

  def at_half(t, sd, state, ctrl, alive):
    if abs(t - 0.5 * T) < 0.5 * args.control_dt:
      x_half[:] = state[:, qx]
    loads(t, sd, state, ctrl, alive)

  r = stage.runner.run(params, states, offsets=offsets, on_step=at_half)
  # Speed: steady state (the second half) for walkers that survive, average before a fall
  # otherwise, so the start-up momentum does not count.
  v = np.where(
    r.time_alive >= T - 1e-6,
    (states[:, qx] + r.distance - x_half) / (0.5 * T),
    r.distance / np.maximum(r.time_alive, 0.5),
  )
  vc, w = 0.5 * (args.v_lo + args.v_hi), 0.5 * (args.v_hi - args.v_lo)
  strides_per_s = r.strikes / np.maximum(r.time_alive, 0.5)
  cost = (
    100 * (1 - r.time_alive / T)
    + 20 * (1 - np.clip(r.distance / (args.v_lo * T), 0, 1))
    + 10 * (np.maximum(np.abs(v - vc) - w, 0) / 0.2) ** 2
    + 10 * r.effort
    + 5 * np.maximum(strides_per_s - 1.05, 0)
  )
  knee, grf = loads.percentiles(args.load_percentile)
  asym = loads.asymmetry()
  stride_sd = loads.stride_sd()
  cost = (
    cost
    + args.knee_weight * np.sum(np.maximum(knee - args.knee_target, 0), 1)
    + args.grf_weight * np.sum(np.maximum(grf - args.grf_target, 0), 1)
    + args.asym_weight * np.maximum(np.abs(asym) - args.asym_target, 0)
    + args.stride_sd_weight * np.sum(np.maximum(stride_sd - args.stride_sd_target, 0), 1)
  )
  cost = cost.reshape(P, K)
  ok = ((r.time_alive >= T - 1e-6) & (v >= args.v_lo - 0.1)).reshape(P, K)
  info = dict(
    alive=r.time_alive.reshape(P, K),
    speed=v.reshape(P, K),
    ok=ok,
    strides=r.strikes.reshape(P, K),
    effort=r.effort.reshape(P, K),
    knee_load=knee.reshape(P, K, 2),
    grf=grf.reshape(P, K, 2),
    asym=asym.reshape(P, K),
    stride_sd=stride_sd.reshape(P, K, 2),
    steps=float(np.sum(r.time_alive)) / stage.tm.model.opt.timestep,
  )
  return cost.mean(1), info


def _rank(cost, ok, keep_ok: bool):
  """Sort key of a candidate: with ``keep_ok``, candidates whose rollouts all pass come first."""
  return (0 if (not keep_ok or bool(np.all(ok))) else 1, float(cost))


def _pick(cost, ok, keep_ok: bool) -> int:
  """Index of the best candidate of (P,) costs with (P, K) rollout passes under ``_rank``."""
  return min(range(len(cost)), key=lambda i: _rank(cost[i], ok[i], keep_ok))


def provenance(args, stage_name, seed, extra):
  return dict(
    name=stage_name,
    command=" ".join(shlex.quote(a) for a in sys.argv),
    seed=seed,
    mujoco=mujoco.__version__,
    jax=jax.__version__,
    timestep=args.timestep,
    control_dt=args.control_dt,
    delayed=False,
    ankle_stiffness=args.stiffness,
    model=("intact" if stage_name == "intact" or stage_name.startswith("cont:") else "amputee"),
    prosthesis_side="r",
    **extra,
  )


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--start", required=True, help="initial multipliers (.json or MyoAssist .txt)")
  ap.add_argument(
    "--start-scale",
    default="",
    help="NAME=F[,NAME=F...]: multiply these reflex multipliers (both legs) of --start "
    "by F before the first stage, e.g. 1_VAS_FG=0.6",
  )
  ap.add_argument("--stages", default="intact,cont:0.25,cont:0.5,cont:0.75,cont:1.0,amputee")
  ap.add_argument("--out", required=True)
  ap.add_argument("--popsize", type=int, default=32)
  ap.add_argument("--rollouts", type=int, default=3)
  ap.add_argument("--sigma", type=float, default=0.07)
  ap.add_argument("--duration", type=float, default=10.0)
  ap.add_argument("--max-generations", type=int, default=60)
  ap.add_argument("--min-generations", type=int, default=1)
  ap.add_argument("--time-budget", type=float, default=1e9, help="stop cleanly after this (s)")
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument(
    "--engine",
    choices=("mujoco", "mjx"),
    default="mujoco",
    help="candidate rollouts: plain MuJoCo threads (CPU) or one MJX program (GPU)",
  )
  ap.add_argument(
    "--chunk-seconds",
    type=float,
    default=2.0,
    help="--engine mjx: simulated seconds per jitted chunk",
  )
  ap.add_argument("--timestep", type=float, default=0.002)
  ap.add_argument("--control-dt", type=float, default=0.01)
  ap.add_argument("--stiffness", type=float, default=225.0)
  ap.add_argument("--v-lo", type=float, default=1.0)
  ap.add_argument("--v-hi", type=float, default=1.4)
  ap.add_argument("--joint-sd", type=float, default=0.02)
  ap.add_argument("--speed-frac", type=float, default=0.05)
  ap.add_argument("--qp-amplitude", type=float, default=0.1)
  ap.add_argument("--random-offset", type=float, default=0.05)
  ap.add_argument(
    "--knee-weight",
    type=float,
    default=0.0,
    help="w_k: cost per BW of knee-crossing muscle load above --knee-target per leg",
  )
  ap.add_argument("--knee-target", type=float, default=4.0, help="L_t (BW)")
  ap.add_argument(
    "--grf-weight",
    type=float,
    default=0.0,
    help="w_g: cost per BW of foot load above --grf-target per leg",
  )
  ap.add_argument("--grf-target", type=float, default=1.3, help="G_t (BW)")
  ap.add_argument(
    "--load-percentile",
    type=float,
    default=98.0,
    help="percentile of the per-step loads over the second half of a rollout",
  )
  ap.add_argument(
    "--asym-weight",
    type=float,
    default=0.0,
    help="w_a: cost per unit of |step-length asymmetry| above --asym-target",
  )
  ap.add_argument("--asym-target", type=float, default=0.2, help="A_t (fraction, 0.2 = 20 %%)")
  ap.add_argument(
    "--stride-sd-weight",
    type=float,
    default=0.0,
    help="w_s: cost per second of stride-time sd above --stride-sd-target per leg",
  )
  ap.add_argument("--stride-sd-target", type=float, default=0.01, help="S_t (s)")
  ap.add_argument(
    "--keep-ok",
    action="store_true",
    help="the stage's best (and the final re-score's pick) only among candidates whose "
    "rollouts all pass, when any does (a load cost can otherwise favour a late fall)",
  )
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--checkpoint-every", type=int, default=5)
  ap.add_argument(
    "--final-rollouts",
    type=int,
    default=8,
    help="fresh starts to re-score the best sample and the CMA-ES mean at stage end",
  )
  return ap


def main(argv=None):
  args = parser().parse_args(argv)
  if args.popsize < 4:
    raise ValueError(f"--popsize: needs >= 4, got {args.popsize}")
  if args.rollouts < 1:
    raise ValueError(f"--rollouts: needs >= 1, got {args.rollouts}")
  if args.engine == "mujoco":
    jax.config.update("jax_platforms", "cpu")
  import orbax.checkpoint as ocp
  from evosax.algorithms import CMA_ES

  os.makedirs(args.out, exist_ok=True)
  t_start = time.time()
  stages = args.stages.split(",")
  best = scale_start(load_start(args.start), args.start_scale)
  ckpt_dir = os.path.abspath(os.path.join(args.out, "ckpt"))
  mgr = ocp.CheckpointManager(ckpt_dir, options=ocp.CheckpointManagerOptions(max_to_keep=2))
  resume = None
  meta_path = os.path.join(args.out, "resume.json")
  if os.path.exists(meta_path):
    with open(meta_path) as f:
      resume = json.load(f)
    best = W.WalkerParams(
      np.asarray(resume["best_reflex"], np.float32), np.asarray(resume["best_init"], np.float32)
    )
    print(f"resuming at stage {resume['stage']} generation {resume['generation']}", flush=True)
  log = open(os.path.join(args.out, "progress.tsv"), "a")
  log.write(
    "stage\tgen\tbest_cost\tmean_cost\tok_frac_best\tspeed_best\tsigma\tevals_per_s"
    "\tsteps_per_s\twall\tknee_load_r_best\tknee_load_l_best\tasym_best\n"
  )
  summary = []
  gen_total = 0
  for si, name in enumerate(stages):
    if resume is not None and si < resume["stage"]:
      continue
    stage = Stage(name, args)
    x0 = encode(best, stage.symmetric)
    es = CMA_ES(population_size=args.popsize, solution=jnp.zeros(x0.shape[0]))
    es_params = es.default_params.replace(std_init=args.sigma)
    ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    state = es.init(jax.random.key(args.seed + si), jnp.asarray(x0), es_params)
    gen0 = 0
    if (
      resume is not None
      and si == resume["stage"]
      and resume["generation"] >= 0
      and mgr.latest_step() is not None
    ):
      state = mgr.restore(mgr.latest_step(), args=ocp.args.StandardRestore(state))
      gen0 = resume["generation"] + 1
    resume = None
    # Score the starting point once so a stage never returns something worse.
    c0, i0 = evaluate(stage, x0[None], args, gen_seed=10_000 * si)
    best_x, best_c, best_info = (
      x0,
      float(c0[0]),
      {k: (v[0] if np.ndim(v) else v) for k, v in i0.items()},
    )
    print(
      f"[{name}] start cost {best_c:.2f} alive {best_info['alive']} speed "
      f"{np.round(best_info['speed'], 2)} knee load "
      f"{np.round(np.mean(best_info['knee_load'], 0), 2)} BW foot load "
      f"{np.round(np.mean(best_info['grf'], 0), 2)} BW asym "
      f"{float(np.mean(best_info['asym'])):.2f} stride sd "
      f"{np.round(np.mean(best_info['stride_sd'], 0), 3)} s",
      flush=True,
    )
    t_stage = time.time()
    done = bool(np.all(best_info["ok"])) and args.min_generations <= 0
    g = gen0
    gens_run = 0
    while not done and g < args.max_generations:
      if time.time() - t_start > args.time_budget:
        break
      t0 = time.time()
      key = jax.random.key(args.seed * 1_000_003 + 7919 * si + g)
      xs, state = ask(key, state, es_params)
      xs_np = np.asarray(xs)
      cost, info = evaluate(stage, xs_np, args, gen_seed=10_000 * si + g)
      state, _ = tell(key, xs, jnp.asarray(cost, jnp.float32), state, es_params)
      j = int(np.argmin(cost))
      jb = _pick(cost, info["ok"], args.keep_ok)
      if _rank(cost[jb], info["ok"][jb], args.keep_ok) < _rank(
        best_c, best_info["ok"], args.keep_ok
      ):
        best_c, best_x = float(cost[jb]), xs_np[jb]
        best_info = {k: (v[jb] if np.ndim(v) else v) for k, v in info.items()}
      dt = time.time() - t0
      evals = xs_np.shape[0] * args.rollouts
      sigma = float(state.std)
      kl = np.mean(best_info["knee_load"], 0)
      log.write(
        f"{name}\t{g}\t{best_c:.3f}\t{float(np.mean(cost)):.3f}\t"
        f"{float(np.mean(best_info['ok'])):.2f}\t{float(np.mean(best_info['speed'])):.3f}\t"
        f"{sigma:.4f}\t{evals / dt:.1f}\t{info['steps'] / dt:.0f}\t{time.time() - t_start:.1f}\t"
        f"{kl[0]:.2f}\t{kl[1]:.2f}\t{float(np.mean(best_info['asym'])):.3f}\n"
      )
      log.flush()
      print(
        f"[{name}] gen {g} best {best_c:.2f} (gen min {cost[j]:.2f}, mean {np.mean(cost):.1f}) "
        f"ok {np.sum(best_info['ok'])}/{args.rollouts} speed {np.round(best_info['speed'], 2)} "
        f"alive {np.round(best_info['alive'], 1)} knee load {np.round(kl, 2)} BW asym "
        f"{float(np.mean(best_info['asym'])):.2f} stride sd "
        f"{np.round(np.mean(best_info['stride_sd'], 0), 3)} sigma {sigma:.3f} "
        f"{evals / dt:.1f} evals/s "
        f"{info['steps'] / dt / 1e3:.0f}k steps/s",
        flush=True,
      )
      gens_run += 1
      if (g + 1) % args.checkpoint_every == 0:
        mgr.save(gen_total + g, args=ocp.args.StandardSave(state))
        mgr.wait_until_finished()
        b = decode(best_x, stage.symmetric)
        with open(os.path.join(args.out, "resume.json"), "w") as f:
          json.dump(
            dict(
              stage=si,
              generation=g,
              best_reflex=np.asarray(b.reflex).tolist(),
              best_init=np.asarray(b.init).tolist(),
            ),
            f,
          )
      g += 1
      done = bool(np.all(best_info["ok"])) and gens_run >= args.min_generations
    gen_total += g
    reached = bool(np.all(best_info["ok"]))
    rescore = None
    if gens_run > 0 and args.final_rollouts > 0:
      # The best sample was scored on one draw of starts; re-score it and the CMA-ES mean on
      # fresh starts and keep the better (the mean is often the more robust walker).
      import copy

      a2 = copy.copy(args)
      a2.rollouts = args.final_rollouts
      cand = np.stack([best_x, np.asarray(state.mean)])
      cf, inf = evaluate(stage, cand, a2, gen_seed=10_000 * si + 9_999)
      j = _pick(cf, inf["ok"], args.keep_ok)
      print(
        f"[{name}] final re-score on {a2.rollouts} fresh starts: best sample {cf[0]:.2f} "
        f"(ok {int(inf['ok'][0].sum())}), CMA mean {cf[1]:.2f} (ok {int(inf['ok'][1].sum())}); "
        f"keeping the {'mean' if j else 'best sample'}",
        flush=True,
      )
      best_x, best_c = cand[j], float(cf[j])
      best_info = {k: (v[j] if np.ndim(v) else v) for k, v in inf.items()}
      rescore = dict(
        kept="mean" if j else "best_sample",
        ok_fraction=float(np.mean(best_info["ok"])),
        rollouts=a2.rollouts,
      )
    best = decode(best_x, stage.symmetric)
    wall = time.time() - t_stage
    rec = dict(
      stage=name,
      generations=gens_run,
      best_cost=best_c,
      reached=reached,
      rescore=rescore,
      speed=np.asarray(best_info["speed"]).round(3).tolist(),
      alive=np.asarray(best_info["alive"]).round(2).tolist(),
      knee_load_bw=np.mean(best_info["knee_load"], 0).round(2).tolist(),
      foot_load_bw=np.mean(best_info["grf"], 0).round(2).tolist(),
      step_asymmetry=round(float(np.mean(best_info["asym"])), 3),
      stride_sd_s=np.mean(best_info["stride_sd"], 0).round(4).tolist(),
      wall_s=round(wall, 1),
      popsize=args.popsize,
      rollouts=args.rollouts,
      duration=args.duration,
      engine=args.engine,
      backend=jax.default_backend(),
      evaluations=gens_run * args.popsize * args.rollouts,
      load_cost=dict(
        knee_weight=args.knee_weight,
        knee_target=args.knee_target,
        grf_weight=args.grf_weight,
        grf_target=args.grf_target,
        percentile=args.load_percentile,
        asym_weight=args.asym_weight,
        asym_target=args.asym_target,
        stride_sd_weight=args.stride_sd_weight,
        stride_sd_target=args.stride_sd_target,
      ),
    )
    summary.append(rec)
    print(f"[{name}] done: {json.dumps(rec)}", flush=True)
    W.save_params(
      os.path.join(args.out, f"walker_{name.replace(':', '_')}.json"),
      best,
      **provenance(args, name, args.seed, dict(tuning=rec)),
    )
    b = best
    with open(os.path.join(args.out, "resume.json"), "w") as f:
      # An unfinished stage restarts (CMA-ES from its best) on resume; a finished one is skipped.
      json.dump(
        dict(
          stage=si + 1 if rec["reached"] else si,
          generation=-1,
          best_reflex=np.asarray(b.reflex).tolist(),
          best_init=np.asarray(b.init).tolist(),
        ),
        f,
      )
    if not rec["reached"]:
      print(f"[{name}] did not reach its bar; stopping here", flush=True)
      break
    if time.time() - t_start > args.time_budget:
      print("time budget spent", flush=True)
      break
  with open(os.path.join(args.out, "summary.json"), "a") as f:
    f.write(json.dumps(summary) + "\n")
  print("summary", json.dumps(summary), flush=True)


# ---- evaluation against the bars -----------------------------------------------------
class GaitRecorder:
  """Per-walker foot loads and foot positions of both legs at every control step; heel strikes
  (load > 0.1 BW held for 0.1 s, >= 0.3 s apart: no toe taps or chatter) and toe-offs after."""

  def __init__(self, tm: C.TuningModel, n: int, control_dt: float):
    self.idx, self.n, self.dt = tm.sensors, n, control_dt
    self.load, self.fx = [], []

  def __call__(self, t, sd, state, ctrl, alive):
    idx = self.idx
    self.load.append(
      np.stack([(sd[:, idx.heel[i]] + sd[:, idx.toe[i]]) / idx.total_weight for i in range(2)], 1)
    )
    self.fx.append(np.stack([sd[:, idx.heel_x[i]] for i in range(2)], 1))  # heel sphere x

  def strikes(self, w: int, leg: int, t_alive: float) -> np.ndarray:
    from mpipjax.biomech import strides as St

    load = np.array(self.load)[: int(t_alive / self.dt), w, leg]
    return St.heel_strikes(load, self.dt, St.StrideCut(detector="hold", on=W.CONTACT_LOAD))

  def metrics(self, w: int, t_alive: float, skip: int = 3):
    """Stride time, stance fraction and step length per leg for walker w."""
    load = np.array(self.load)[:, w]
    fx = np.array(self.fx)[:, w]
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
    return out


def evaluate_bar(
  tm: C.TuningModel,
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
):
  """``n`` walkers from perturbed starts (joint angles sd 0.02 rad, pelvis speed +-5 %): how many
  walk ``strides`` strides (spring-side / right heel strikes) without falling, and gait metrics."""
  rng = np.random.default_rng(seed)
  states = C.initial_states(tm, params, rng, n, joint_sd=0.02, speed_frac=0.05)
  batched = W.WalkerParams(
    np.broadcast_to(np.asarray(params.reflex), (n, 2, W.N_REFLEX)),
    np.broadcast_to(np.asarray(params.init), (n, W.N_INIT)),
  )
  rc = C.RolloutConfig(duration=duration, control_dt=control_dt)
  runner = C.MjxBatchRunner(tm, rc) if engine == "mjx" else C.BatchRunner(tm, rc, nthread=threads)
  rec = GaitRecorder(tm, n, control_dt)
  t0 = time.time()
  r = runner.run(batched, states, offsets=offsets, on_step=rec)
  wall = time.time() - t0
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
  res = dict(
    walkers=n,
    strides_required=strides,
    walked_fraction=float(np.mean(walked_ok)),
    fell_fraction=float(np.mean(r.fell)),
    median_strides=float(np.median(n_strides)),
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
  # Knee reaction peaks (BW) and offset-load relation on a few walkers, from sensors.read_mujoco.
  k = min(knee_walkers, n)
  if k > 0:
    runner_k = C.BatchRunner(
      tm, C.RolloutConfig(duration=min(duration, 20.0), control_dt=control_dt), nthread=threads
    )
    sub = W.WalkerParams(batched.reflex[:k], batched.init[:k])
    rk = runner_k.run(sub, states[:k], offsets=offsets, log=True)
    from mpipjax.biomech import strides as St
    from mpipjax.sim import demos as D

    bw = tm.sensors.total_weight
    peaks = {0: [], 1: [], 2: [], 3: []}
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
      strikes = list(
        St.heel_strikes(load, control_dt, St.StrideCut(detector="hold", on=W.CONTACT_LOAD))
      )
      for a, b in zip(strikes[1:-1], strikes[2:]):
        for s in range(4):
          peaks[s].append(kr[a:b, s].max() / bw)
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
  return res


def model_sides():
  return M.SIDES


def evaluate_main(argv):
  ap = argparse.ArgumentParser(description="evaluate a walker against the issue's bars")
  ap.add_argument("--params", required=True)
  ap.add_argument("--model", choices=("intact", "amputee"), required=True)
  ap.add_argument("--offsets", choices=("none", "training"), default="none")
  ap.add_argument("--walkers", type=int, default=256)
  ap.add_argument("--strides", type=int, default=60)
  ap.add_argument("--duration", type=float, default=80.0)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--timestep", type=float, default=0.002)
  ap.add_argument("--control-dt", type=float, default=0.01)
  ap.add_argument("--stiffness", type=float, default=225.0)
  ap.add_argument("--qp-amplitude", type=float, default=0.1)
  ap.add_argument("--random-offset", type=float, default=0.05)
  ap.add_argument("--knee-walkers", type=int, default=4)
  ap.add_argument("--seed", type=int, default=123)
  ap.add_argument(
    "--engine",
    choices=("mujoco", "mjx"),
    default="mujoco",
    help="the bar's rollouts (the knee peaks of --knee-walkers use MuJoCo logs)",
  )
  ap.add_argument("--out", default=None)
  args = ap.parse_args(argv)
  if args.engine == "mujoco":
    jax.config.update("jax_platforms", "cpu")
  params = load_start(args.params)
  tm = C.tuning_model(
    M.ModelConfig(
      variant=args.model,
      visual_meshes=False,
      timestep=args.timestep,
      ankle_stiffness=args.stiffness,
    )
  )
  offsets = None
  if args.offsets == "training":
    offsets = C.StrideOffsetPolicy(
      quasi_passive=args.qp_amplitude,
      random=args.random_offset,
      seed=args.seed,
      control_dt=args.control_dt,
    )
  res = evaluate_bar(
    tm,
    params,
    args.walkers,
    args.strides,
    args.duration,
    offsets,
    args.seed,
    args.threads,
    args.control_dt,
    args.knee_walkers,
    engine=args.engine,
  )
  res.update(
    params=args.params,
    model=args.model,
    offsets=args.offsets,
    mujoco=mujoco.__version__,
    engine=args.engine,
    backend=jax.default_backend(),
    command=" ".join(shlex.quote(a) for a in sys.argv),
  )
  print(json.dumps(res), flush=True)
  if args.out:
    with open(args.out, "a") as f:
      f.write(json.dumps(res) + "\n")
  return res


if __name__ == "__main__":
  if len(sys.argv) > 1 and sys.argv[1] == "evaluate":
    evaluate_main(sys.argv[2:])
  else:
    main()
