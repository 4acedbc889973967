"""Tune the reflex walker by CMA-ES (evosax) in stages, each from the last good solution.

Stages (``--stages``, run in order):
  intact        the intact planar model, symmetric reflex multipliers (51 + 26 dims), from a
                published MyoAssist 2D set or a committed file (validates the port);
  cont:<a>      the intact model with the prosthesis-side ankle blended to the spring by ``a``
                (muscle force x (1 - a), spring a k, masses blended; ``continuation.py``),
                asymmetric reflex multipliers (2 x 51 + 26 dims);
  amputee       the transtibial amputee model (``model.py``), passive prosthesis (offset 0);
  robust        the amputee with the training prosthesis (quasi-passive curve + random offsets
                resampled per stride) and perturbed starts;
  frontal:<r>   the 3D amputee (free root, hip flexion + adduction, capsule feet), reflex
                multipliers 2 x (51 + 9) (the frontal layer: walker_frontal.py), its frontal
                plane held by hip-adduction springs and a pelvis roll/yaw assist at (1 - r) of
                full strength (tune/stages.py): from a planar set (r = 0) to a free 3D walker.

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
from typing import Any

import jax
import mujoco

from mpipjax import config as config_lib
from mpipjax import tune
from mpipjax.sim import model as M
from mpipjax.sim import walker as W
from mpipjax.sim import world as world_lib
from mpipjax.tune import bar, stages
from mpipjax.tune.config import TuneConfig


def _bounds(text: str) -> tuple[float, float]:
  """``--offset-bounds LO,HI`` as a pair of floats."""
  try:
    lo, hi = (float(x) for x in text.split(","))
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected LO,HI (two numbers), got {text!r}") from None
  return lo, hi


# The tuner's flags, each onto one TuneConfig field (a dotted path into its sections): the
# flag's default is the field's value in the defaults given (``TuneConfig()``, or a config's
# ``[tune]``), and its value goes back to that field.
FLAGS: tuple[tuple[str, str, dict[str, Any]], ...] = (
  ("--start", "start", dict(help="initial multipliers (.json or MyoAssist .txt)")),
  (
    "--start-scale",
    "start_scale",
    dict(
      help="NAME=F[,NAME=F...]: multiply these reflex multipliers (both legs) of --start "
      "by F before the first stage, e.g. 1_VAS_FG=0.6"
    ),
  ),
  ("--stages", "stages", {}),
  ("--out", "out_dir", {}),
  ("--popsize", "population", dict(type=int)),
  ("--rollouts", "rollouts", dict(type=int)),
  ("--sigma", "sigma", dict(type=float)),
  ("--duration", "duration", dict(type=float)),
  ("--max-generations", "max_generations", dict(type=int)),
  ("--min-generations", "min_generations", dict(type=int)),
  ("--time-budget", "time_budget", dict(type=float, help="stop cleanly after this (s)")),
  ("--threads", "threads", dict(type=int)),
  (
    "--engine",
    "engine",
    dict(
      choices=("mujoco", "mjx"),
      help="candidate rollouts: plain MuJoCo threads (CPU) or one MJX program (GPU)",
    ),
  ),
  (
    "--chunk-seconds",
    "chunk_seconds",
    dict(type=float, help="--engine mjx: simulated seconds per jitted chunk"),
  ),
  ("--timestep", "timestep", dict(type=float)),
  ("--control-dt", "control_dt", dict(type=float)),
  ("--stiffness", "stiffness", dict(type=float)),
  ("--v-lo", "cost.v_lo", dict(type=float)),
  ("--v-hi", "cost.v_hi", dict(type=float)),
  ("--joint-sd", "joint_sd", dict(type=float)),
  ("--speed-frac", "speed_frac", dict(type=float)),
  ("--qp-amplitude", "qp_amplitude", dict(type=float)),
  ("--random-offset", "random_offset", dict(type=float)),
  (
    "--excitation",
    "excitation",
    dict(
      choices=("offset", "shape"), help="robust: the training prosthesis' per-stride randomness"
    ),
  ),
  ("--shape-amplitude", "shape_amplitude", dict(type=float)),
  (
    "--offset-bounds",
    "offset_bounds",
    dict(type=_bounds, metavar="LO,HI", help="the prosthesis offset's bounds (rad)"),
  ),
  (
    "--torque-limit",
    "torque_limit",
    dict(type=float, help="the prosthesis actuator's peak torque (N·m; default unlimited)"),
  ),
  (
    "--impratio",
    "impratio",
    dict(
      type=float,
      help="3D stages: frictional-to-normal contact impedance ratio (1: MuJoCo's default, "
      "loaded feet creep; larger: harder friction)",
    ),
  ),
  (
    "--knee-weight",
    "cost.weights.knee_load",
    dict(
      type=float,
      help="w_k: cost per BW of knee-crossing muscle load above --knee-target per leg",
    ),
  ),
  ("--knee-target", "cost.knee_target", dict(type=float, help="L_t (BW)")),
  (
    "--grf-weight",
    "cost.weights.grf",
    dict(type=float, help="w_g: cost per BW of foot load above --grf-target per leg"),
  ),
  ("--grf-target", "cost.grf_target", dict(type=float, help="G_t (BW)")),
  (
    "--load-percentile",
    "cost.load_percentile",
    dict(type=float, help="percentile of the per-step loads over the second half of a rollout"),
  ),
  (
    "--asym-weight",
    "cost.weights.asymmetry",
    dict(type=float, help="w_a: cost per unit of |step-length asymmetry| above --asym-target"),
  ),
  ("--asym-target", "cost.asym_target", dict(type=float, help="A_t (fraction, 0.2 = 20 %%)")),
  (
    "--stride-sd-weight",
    "cost.weights.stride_sd",
    dict(
      type=float,
      help="w_s: cost per second of stride-time sd above --stride-sd-target per leg",
    ),
  ),
  ("--stride-sd-target", "cost.stride_sd_target", dict(type=float, help="S_t (s)")),
  (
    "--keep-ok",
    "keep_ok",
    dict(
      action="store_true",
      help="the stage's best (and the final re-score's pick) only among candidates whose "
      "rollouts all pass, when any does (a load cost can otherwise favour a late fall)",
    ),
  ),
  ("--seed", "seed", dict(type=int)),
  ("--checkpoint-every", "checkpoint_every", dict(type=int)),
  (
    "--final-rollouts",
    "final_rollouts",
    dict(
      type=int,
      help="fresh starts to re-score the best sample and the CMA-ES mean at stage end",
    ),
  ),
)
# Fields without a default: their flag is required unless the defaults given set them.
REQUIRED = ("start", "out_dir")


def _dest(flag: str) -> str:
  return flag.lstrip("-").replace("-", "_")


def _field(cfg, path: str):
  for part in path.split("."):
    cfg = getattr(cfg, part)
  return cfg


def _to_flag(path: str, value):
  """A field's value as its flag's default (stages: comma-separated; unset required: None)."""
  if path == "stages":
    return ",".join(value)
  if path in REQUIRED:
    return value or None
  return value


def _replaced(cfg, values: dict[str, Any]):
  """`cfg` with `values` (dotted field path -> value), one ``dataclasses.replace`` per section
  (innermost first), so that checks across fields see the new values together."""
  own, inner = {}, {}
  for path, v in values.items():
    head, _, rest = path.partition(".")
    if rest:
      inner.setdefault(head, {})[rest] = v
    else:
      own[head] = v
  own.update({k: _replaced(getattr(cfg, k), v) for k, v in inner.items()})
  return dataclasses.replace(cfg, **own)


def parser(D: TuneConfig = TuneConfig()) -> argparse.ArgumentParser:
  """The tuner's flags (:data:`FLAGS`); their defaults are `D`'s (``TuneConfig()``, or a
  config's ``[tune]``)."""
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
  for flag, path, kwargs in FLAGS:
    default = _to_flag(path, _field(D, path))
    extra = dict(required=default is None) if path in REQUIRED else {}
    ap.add_argument(flag, default=default, **extra, **kwargs)
  return ap


def config_from_args(args: argparse.Namespace, D: TuneConfig = TuneConfig()) -> TuneConfig:
  """The ``TuneConfig`` of parsed ``parser(D)`` flags (`D`'s values where no flag exists)."""
  values = {path: getattr(args, _dest(flag)) for flag, path, _ in FLAGS}
  values["stages"] = tuple(values["stages"].split(","))
  return _replaced(D, values)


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


def _set_impratio(path: str) -> float:
  """The contact impedance ratio a walker set (.json) was tuned at (1: sets before it was
  recorded, and MyoAssist .txt starts)."""
  if not path.endswith(".json"):
    return 1.0
  return float(W.load_params(path)[1].get("impratio", 1.0))


def _world(args: argparse.Namespace) -> world_lib.World:
  """The world ``--model`` names (a 3D one: the frontal stages' world, released: no spring, no
  assist, the set's own contact impedance ratio unless ``--impratio`` overrides it)."""
  if args.model.endswith("_3d"):
    return world_lib.make_world(
      stages.frontal_world(
        TuneConfig(
          stages=("frontal:1",),  # the released 3D world (its variant below)
          timestep=args.timestep,
          stiffness=args.stiffness,
          torque_limit=args.torque_limit,
          impratio=args.impratio if args.impratio is not None else _set_impratio(args.params),
        ),
        args.model[: -len("_3d")],
      )
    )
  return world_lib.make_world(
    M.ModelConfig(
      variant=args.model,
      visual_meshes=False,
      timestep=args.timestep,
      ankle_stiffness=args.stiffness,
      torque_limit=args.torque_limit,
    )
  )


def _world_args(ap: argparse.ArgumentParser) -> None:
  """The flags `_world` reads."""
  ap.add_argument("--params", required=True)
  ap.add_argument(
    "--model", choices=("intact", "amputee", "amputee_3d", "intact_3d"), required=True
  )
  ap.add_argument("--timestep", type=float, default=0.002)
  ap.add_argument("--stiffness", type=float, default=225.0)
  ap.add_argument("--torque-limit", type=float, default=None)
  ap.add_argument(
    "--impratio",
    type=float,
    default=None,
    help="3D: the contact impedance ratio (default: the set's own, 1 for sets without one)",
  )


def evaluate_main(argv=None):
  """``tune_walker.py evaluate``: a walker against the issue's bars (`bar.evaluate_bar`)."""
  ap = argparse.ArgumentParser(description="evaluate a walker against the issue's bars")
  _world_args(ap)
  ap.add_argument("--offsets", choices=("none", "training"), default="none")
  ap.add_argument("--walkers", type=int, default=256)
  ap.add_argument("--strides", type=int, default=60)
  ap.add_argument("--duration", type=float, default=80.0)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--control-dt", type=float, default=0.01)
  ap.add_argument("--qp-amplitude", type=float, default=0.1)
  ap.add_argument("--random-offset", type=float, default=0.05)
  ap.add_argument("--excitation", choices=("offset", "shape"), default="offset")
  ap.add_argument("--shape-amplitude", type=float, default=0.05)
  ap.add_argument("--offset-bounds", type=_bounds, default=(-0.2, 0.2), metavar="LO,HI")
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
  tm = _world(args)
  offsets = None
  if args.offsets == "training":
    offsets = stages.training_prosthesis(
      TuneConfig(
        qp_amplitude=args.qp_amplitude,
        random_offset=args.random_offset,
        excitation=args.excitation,
        shape_amplitude=args.shape_amplitude,
        offset_bounds=args.offset_bounds,
        control_dt=args.control_dt,
        timestep=args.timestep,
      ),
      args.seed,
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
    impratio=float(tm.model.opt.impratio),
    engine=args.engine,
    backend=jax.default_backend(),
    command=" ".join(shlex.quote(a) for a in sys.argv),
  )
  print(json.dumps(res), flush=True)
  if args.out:
    with open(args.out, "a") as f:
      f.write(json.dumps(res) + "\n")
  return res


def screen_main(argv=None):
  """``tune_walker.py screen``: the falls of a set's one-at-a-time variants (`screen.screen`)."""
  from mpipjax.tune import screen

  ap = argparse.ArgumentParser(
    description="the falls of a walker set and of its one-at-a-time multiplier variants on "
    "common perturbed starts (exact McNemar tests, Holm-adjusted)"
  )
  _world_args(ap)
  ap.add_argument(
    "--names",
    default="all",
    help="comma-separated multiplier names (walker.REFLEX_NAMES; f_<name> for the frontal "
    "layer) or groups all, sagittal, frontal",
  )
  ap.add_argument("--deltas", default="-0.1,0.1", help="comma-separated steps (multiplier units)")
  ap.add_argument("--legs", default="r,l")
  ap.add_argument("--walkers", type=int, default=32)
  ap.add_argument("--duration", type=float, default=8.0)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--control-dt", type=float, default=0.01)
  ap.add_argument("--seed", type=int, default=101)
  ap.add_argument("--out", default=None)
  args = ap.parse_args(argv)
  jax.config.update("jax_platforms", "cpu")
  try:
    deltas = [float(x) for x in args.deltas.split(",")]
  except ValueError:
    ap.error(f"--deltas: expected comma-separated numbers, got {args.deltas!r}")
  params = stages.load_start(args.params)
  res = screen.screen(
    _world(args),
    params,
    args.names.split(","),
    deltas,
    args.walkers,
    args.duration,
    args.seed,
    args.threads,
    args.control_dt,
    legs=args.legs.split(","),
  )
  res.update(
    params=args.params,
    model=args.model,
    mujoco=mujoco.__version__,
    command=" ".join(shlex.quote(a) for a in sys.argv),
  )
  top = sorted(res["variants"], key=lambda r: (r["falls"], r["p"]))
  print(
    f"set: {res['falls']} of {res['starts']} starts fell; {res['summary']}; {res['wall_s']} s",
    flush=True,
  )
  for r in top[:10] + [None] + top[-10:]:
    if r is None:
      print("  ...")
      continue
    print(
      f"  {r['leg']} {r['name']:>16} {r['delta']:+.3f}: falls {r['falls']:3d} "
      f"(worse {r['worse']}, better {r['better']}, p {r['p']:.3f}, Holm {r['p_holm']:.3f})"
    )
  if args.out:
    with open(args.out, "w") as f:
      json.dump(res, f, indent=1)
  return res


if __name__ == "__main__":
  if len(sys.argv) > 1 and sys.argv[1] == "evaluate":
    evaluate_main(sys.argv[2:])
  elif len(sys.argv) > 1 and sys.argv[1] == "screen":
    screen_main(sys.argv[2:])
  else:
    main()
