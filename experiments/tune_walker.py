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

    J = 100 (1 - t_alive / T) + 20 (1 - clip(x / (v_lo T), 0, 1)) + 10 ((|v - v_c| - w)_+ / 0.2)^2
        + 10 effort + 5 (strides/s - 1.05)_+
        + w_k sum_legs (q(L) - L_t)_+ + w_g sum_legs (q(G) - G_t)_+ + w_a (|A| - A_t)_+
        + w_s sum_legs (S - S_t)_+

with v = x / t_alive, the target band [v_lo, v_hi] = v_c -+ w and effort the mean squared
excitation. The last four are realism terms, off by default (weights 0: the cost above):
q(.) is the ``--load-percentile`` (98th: a per-stride-peak-like value) of a per-control-step
signal over the second half of the rollout (all of it after 1 s for a walker that falls before
the half); L = sum of the tensions of the leg's knee-crossing muscles (HAM, RF, VAS, BFSH, GAS;
``world.knee_muscle_load``) in body weights, the muscle part of the bone-on-bone knee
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
in threads with the JAX walker vmapped once per control step (``engines.MujocoEngine``, CPU);
``mjx`` runs them as one batched float64 MJX program (``engines.MjxEngine``, for a GPU;
the same cost, the random training offsets drawn by ``jax.random``). ``bench_tune_walker.py``
measures both side by side.

The library is ``mpipjax.tune`` (``TuneConfig``, the cost's named terms in ``mpipjax.tune.cost``,
the stages, the CMA-ES loop); this script maps its flags onto a ``TuneConfig`` and calls
``mpipjax.tune.run``. ``tune_walker.py evaluate --params FILE --model amputee ...`` scores a
walker against the issue's bars (``mpipjax.tune.bar.evaluate_bar``).

Resumable: the CMA-ES state, stage index and best solution are saved with orbax every
``--checkpoint-every`` generations under ``OUT/ckpt``; rerun with the same OUT to resume.
Best parameters per stage go to ``OUT/walker_<stage>.json`` (with command, seed, MuJoCo version).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys

import jax
import mujoco

from mpipjax import config as config_lib
from mpipjax import tune
from mpipjax.sim import model as M
from mpipjax.sim import world as world_lib
from mpipjax.sim.prosthesis import StrideOffsetPolicy
from mpipjax.tune import bar, stages
from mpipjax.tune.config import TuneConfig


def parser(D: TuneConfig = TuneConfig()) -> argparse.ArgumentParser:
  """The tuner's flags; their defaults are `D`'s (``TuneConfig()``, or a config's ``[tune]``)."""
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument(
    "--config",
    help="a config file whose [tune] section gives the defaults of the flags below",
  )
  ap.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="KEY=VALUE",
    help="override a config value, e.g. --set tune.population=32 (before the flags apply)",
  )
  ap.add_argument(
    "--start",
    required=not D.start,
    default=D.start or None,
    help="initial multipliers (.json or MyoAssist .txt)",
  )
  ap.add_argument(
    "--start-scale",
    default=D.start_scale,
    help="NAME=F[,NAME=F...]: multiply these reflex multipliers (both legs) of --start "
    "by F before the first stage, e.g. 1_VAS_FG=0.6",
  )
  ap.add_argument("--stages", default=",".join(D.stages))
  ap.add_argument("--out", required=not D.out_dir, default=D.out_dir or None)
  ap.add_argument("--popsize", type=int, default=D.population)
  ap.add_argument("--rollouts", type=int, default=D.rollouts)
  ap.add_argument("--sigma", type=float, default=D.sigma)
  ap.add_argument("--duration", type=float, default=D.duration)
  ap.add_argument("--max-generations", type=int, default=D.max_generations)
  ap.add_argument("--min-generations", type=int, default=D.min_generations)
  ap.add_argument(
    "--time-budget", type=float, default=D.time_budget, help="stop cleanly after this (s)"
  )
  ap.add_argument("--threads", type=int, default=D.threads)
  ap.add_argument(
    "--engine",
    choices=("mujoco", "mjx"),
    default=D.engine,
    help="candidate rollouts: plain MuJoCo threads (CPU) or one MJX program (GPU)",
  )
  ap.add_argument(
    "--chunk-seconds",
    type=float,
    default=D.chunk_seconds,
    help="--engine mjx: simulated seconds per jitted chunk",
  )
  ap.add_argument("--timestep", type=float, default=D.timestep)
  ap.add_argument("--control-dt", type=float, default=D.control_dt)
  ap.add_argument("--stiffness", type=float, default=D.stiffness)
  ap.add_argument("--v-lo", type=float, default=D.cost.v_lo)
  ap.add_argument("--v-hi", type=float, default=D.cost.v_hi)
  ap.add_argument("--joint-sd", type=float, default=D.joint_sd)
  ap.add_argument("--speed-frac", type=float, default=D.speed_frac)
  ap.add_argument("--qp-amplitude", type=float, default=D.qp_amplitude)
  ap.add_argument("--random-offset", type=float, default=D.random_offset)
  ap.add_argument(
    "--knee-weight",
    type=float,
    default=D.cost.weights.knee_load,
    help="w_k: cost per BW of knee-crossing muscle load above --knee-target per leg",
  )
  ap.add_argument("--knee-target", type=float, default=D.cost.knee_target, help="L_t (BW)")
  ap.add_argument(
    "--grf-weight",
    type=float,
    default=D.cost.weights.grf,
    help="w_g: cost per BW of foot load above --grf-target per leg",
  )
  ap.add_argument("--grf-target", type=float, default=D.cost.grf_target, help="G_t (BW)")
  ap.add_argument(
    "--load-percentile",
    type=float,
    default=D.cost.load_percentile,
    help="percentile of the per-step loads over the second half of a rollout",
  )
  ap.add_argument(
    "--asym-weight",
    type=float,
    default=D.cost.weights.asymmetry,
    help="w_a: cost per unit of |step-length asymmetry| above --asym-target",
  )
  ap.add_argument(
    "--asym-target", type=float, default=D.cost.asym_target, help="A_t (fraction, 0.2 = 20 %%)"
  )
  ap.add_argument(
    "--stride-sd-weight",
    type=float,
    default=D.cost.weights.stride_sd,
    help="w_s: cost per second of stride-time sd above --stride-sd-target per leg",
  )
  ap.add_argument("--stride-sd-target", type=float, default=D.cost.stride_sd_target, help="S_t (s)")
  ap.add_argument(
    "--keep-ok",
    action="store_true",
    default=D.keep_ok,
    help="the stage's best (and the final re-score's pick) only among candidates whose "
    "rollouts all pass, when any does (a load cost can otherwise favour a late fall)",
  )
  ap.add_argument("--seed", type=int, default=D.seed)
  ap.add_argument("--checkpoint-every", type=int, default=D.checkpoint_every)
  ap.add_argument(
    "--final-rollouts",
    type=int,
    default=D.final_rollouts,
    help="fresh starts to re-score the best sample and the CMA-ES mean at stage end",
  )
  return ap


def config_from_args(args: argparse.Namespace, D: TuneConfig = TuneConfig()) -> TuneConfig:
  """The ``TuneConfig`` of parsed ``parser(D)`` flags (`D`'s values where no flag exists)."""
  return dataclasses.replace(
    D,
    start=args.start,
    start_scale=args.start_scale,
    stages=tuple(args.stages.split(",")),
    out_dir=args.out,
    population=args.popsize,
    rollouts=args.rollouts,
    sigma=args.sigma,
    duration=args.duration,
    max_generations=args.max_generations,
    min_generations=args.min_generations,
    time_budget=args.time_budget,
    threads=args.threads,
    engine=args.engine,
    chunk_seconds=args.chunk_seconds,
    timestep=args.timestep,
    control_dt=args.control_dt,
    stiffness=args.stiffness,
    joint_sd=args.joint_sd,
    speed_frac=args.speed_frac,
    qp_amplitude=args.qp_amplitude,
    random_offset=args.random_offset,
    cost=dataclasses.replace(
      D.cost,
      weights=dataclasses.replace(
        D.cost.weights,
        knee_load=args.knee_weight,
        grf=args.grf_weight,
        asymmetry=args.asym_weight,
        stride_sd=args.stride_sd_weight,
      ),
      v_lo=args.v_lo,
      v_hi=args.v_hi,
      knee_target=args.knee_target,
      grf_target=args.grf_target,
      asym_target=args.asym_target,
      stride_sd_target=args.stride_sd_target,
      load_percentile=args.load_percentile,
    ),
    keep_ok=args.keep_ok,
    seed=args.seed,
    checkpoint_every=args.checkpoint_every,
    final_rollouts=args.final_rollouts,
  )


def main(argv=None):
  pre = argparse.ArgumentParser(add_help=False)
  pre.add_argument("--config")
  pre.add_argument("--set", action="append", default=[])
  known, _ = pre.parse_known_args(argv)
  defaults = TuneConfig()
  if known.config or known.set:
    defaults = config_lib.load(known.config, known.set).tune
  cfg = config_from_args(parser(defaults).parse_args(argv), defaults)
  if cfg.engine == "mujoco":
    jax.config.update("jax_platforms", "cpu")  # the walker's per-step update stays on the host
  return tune.run(cfg)


def evaluate_main(argv=None):
  """``tune_walker.py evaluate``: a walker against the issue's bars (`bar.evaluate_bar`)."""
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
  params = stages.load_start(args.params)
  tm = world_lib.make_world(
    M.ModelConfig(
      variant=args.model,
      visual_meshes=False,
      timestep=args.timestep,
      ankle_stiffness=args.stiffness,
    )
  )
  offsets = None
  if args.offsets == "training":
    offsets = StrideOffsetPolicy(
      quasi_passive=args.qp_amplitude,
      random=args.random_offset,
      seed=args.seed,
      control_dt=args.control_dt,
    )
  res = bar.evaluate_bar(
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
