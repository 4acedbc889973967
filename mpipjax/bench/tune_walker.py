"""Walker-tuning candidate evaluations per second: plain-MuJoCo threads vs one MJX program.

One CMA-ES generation of the walker tuner (``--popsize`` candidates x ``--rollouts`` starts,
``--duration`` s each, the cost of ``mpipjax.tune.evaluate``) around the committed amputee walker,
scored side by side in one run by:

* ``mujoco``, 1 thread: ``engines.MujocoEngine`` (the baseline);
* ``mujoco``, ``--threads`` threads;
* ``mjx``: ``engines.MjxEngine`` (float64) on the default JAX backend (a GPU where there
  is one); the first call compiles and is reported apart, the second is timed.

Prints evaluations/s, physics steps/s and the ratios to the 1-thread baseline, and how far the two
engines' costs agree on the same candidates (the engines differ by the random offsets' draws in
``robust`` and by MJX's float64 arithmetic). Writes
``experiments/results/bench_tune_walker_<stage>_<backend>.json`` (under the current directory)
or ``--out``.

    mpipjax bench tune_walker -- --popsize 8 --rollouts 2 --duration 2                 # CPU
    python experiments/bench_tune_walker.py --popsize 8 --rollouts 2 --duration 2        # the same
    python experiments/bench_tune_walker.py --popsize 512 --cpu-popsize 16 --rollouts 4 \
        --duration 5 --threads 16                                                     # GPU
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import time

import jax
import mujoco
import numpy as np

from mpipjax.bench import result_path
from mpipjax.sim import walker as W
from mpipjax.sim import walker_frontal as WF
from mpipjax.tune import stages
from mpipjax.tune.config import TuneConfig, parse_stage
from mpipjax.tune.evaluate import evaluate

# the committed amputee walker (package data)
START = os.path.join(
  os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "walker_amputee.json"
)


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench tune_walker",
    description=__doc__,
    formatter_class=argparse.RawTextHelpFormatter,
  )
  ap.add_argument("--start", default=START)
  ap.add_argument(
    "--stage",
    default="amputee",
    help="a tuner stage (amputee, robust, intact, cont:<a>, frontal:<r>: the 3D world; give "
    "--start a 3D set, e.g. experiments/results/tune3d/walker_frontal_1_torsion.json)",
  )
  ap.add_argument("--popsize", type=int, default=8)
  ap.add_argument(
    "--cpu-popsize",
    type=int,
    default=None,
    help="candidates of the MuJoCo rows (default --popsize; rates are per evaluation)",
  )
  ap.add_argument("--rollouts", type=int, default=2)
  ap.add_argument("--duration", type=float, default=2.0)
  ap.add_argument("--sigma", type=float, default=0.02, help="spread of the candidates")
  ap.add_argument("--threads", type=int, default=os.cpu_count())
  ap.add_argument("--chunk-seconds", type=float, default=2.0)
  ap.add_argument(
    "--skip-cpu", action="store_true", help="only the MJX row (and no baseline ratio)"
  )
  ap.add_argument("--out", default=None)
  return ap


def main(argv=None):
  a = parser().parse_args(argv)
  if a.cpu_popsize is not None and not 1 <= a.cpu_popsize <= a.popsize:
    raise ValueError(
      f"--cpu-popsize: needs 1 <= it <= --popsize ({a.popsize}), got {a.cpu_popsize}"
    )
  for name in ("popsize", "rollouts"):
    if getattr(a, name) < 1:
      raise ValueError(f"--{name}: needs >= 1, got {getattr(a, name)}")
  if not a.duration > 0:
    raise ValueError(f"--duration: needs > 0 s, got {a.duration}")
  frontal = parse_stage(a.stage)[0] == "frontal"  # a bad stage name fails here, before any rollout
  base = TuneConfig(
    start=a.start,
    out_dir="/tmp/unused",
    population=max(a.popsize, 4),
    rollouts=a.rollouts,
    duration=a.duration,
    chunk_seconds=a.chunk_seconds,
    final_rollouts=0,
  )
  start = stages.load_start(a.start)
  width = np.shape(start.reflex)[-1]
  if frontal != (width == W.N_REFLEX + WF.N_FRONTAL):
    raise ValueError(
      f"--start: {a.start!r} is a {'3D' if width > W.N_REFLEX else 'planar'} set ({width} "
      f"multipliers per leg); --stage {a.stage!r} walks a {'3D' if frontal else 'planar'} world "
      "(give a frontal stage a 3D set, e.g. experiments/results/tune3d/walker_frontal_1_torsion.json)"
    )
  rows, costs = [], {}
  plan = [] if a.skip_cpu else [("mujoco", 1), ("mujoco", a.threads)]
  plan.append(("mjx", None))
  for engine, threads in plan:
    cfg = dataclasses.replace(base, engine=engine, threads=threads)
    stage = stages.make_stage(a.stage, cfg)
    x0 = stages.encode(start, stage.symmetric)
    P = a.popsize if engine == "mjx" else (a.cpu_popsize or a.popsize)
    # the same candidates for every engine (the MuJoCo rows may take the first P of them)
    xs = x0 + a.sigma * np.random.default_rng(0).standard_normal((a.popsize, x0.size)).astype(
      np.float32
    )
    xs[0] = x0
    xs = xs[:P]
    first = None
    if engine == "mjx":
      t0 = time.perf_counter()
      evaluate(stage, xs, cfg, gen_seed=1)
      first = time.perf_counter() - t0
    # The MuJoCo rows keep their vmapped walker step on the host CPU, as tune_walker.py does
    # (a default_device context changes jit's cache key, so the MJX row runs without one).
    ctx = (
      jax.default_device(jax.devices("cpu")[0]) if engine == "mujoco" else contextlib.nullcontext()
    )
    with ctx:
      t0 = time.perf_counter()
      cost, info = evaluate(stage, xs, cfg, gen_seed=1)
      wall = time.perf_counter() - t0
    evals = P * a.rollouts
    row = dict(
      engine=engine,
      threads=threads,
      backend=jax.default_backend() if engine == "mjx" else "cpu",
      evaluations=evals,
      wall_s=round(wall, 3),
      evals_per_s=evals / wall,
      steps_per_s=info["steps"] / wall,
      compile_and_first_s=first,
      alive_fraction=float(np.mean(info["alive"] >= a.duration - 1e-6)),
      cost=np.round(cost, 4).tolist(),
      alive_s=np.round(info["alive"], 2).tolist(),
    )
    costs[engine if engine == "mjx" else f"mujoco_{threads}"] = cost
    rows.append(row)
    print(
      f"{engine:6s} threads {str(threads):>4s}: {evals} evaluations x {a.duration:g} s in "
      f"{wall:7.2f} s = {row['evals_per_s']:8.2f} evals/s, {row['steps_per_s'] / 1e3:8.1f}k "
      f"steps/s" + (f" (compile + first call {first:.1f} s)" if first else ""),
      flush=True,
    )
  if not a.skip_cpu:
    b = rows[0]["evals_per_s"]
    for r in rows:
      r["ratio_vs_1_thread"] = r["evals_per_s"] / b
      print(
        f"  {r['engine']:6s} {str(r['threads']):>4s}: x{r['ratio_vs_1_thread']:.2f} vs 1 MuJoCo thread"
      )
    c1 = costs["mujoco_1"]
    d = np.abs(costs["mjx"][: len(c1)] - c1)
    agreement = dict(
      max_abs_cost_difference=float(d.max()),
      median_abs_cost_difference=float(np.median(d)),
      mean_cost=float(np.mean(c1)),
      candidates=len(c1),
    )
    print(
      f"  cost agreement mjx vs mujoco on the same candidates: max |dJ| = {d.max():.3g}, "
      f"median {np.median(d):.3g} (mean J {np.mean(c1):.3g})"
    )
  else:
    agreement = None
  dev = jax.devices()[0]
  out = result_path(
    a.out, f"bench_tune_walker_{a.stage.replace(':', '_')}_{jax.default_backend()}.json"
  )
  with open(out, "w") as f:
    json.dump(
      dict(
        device=getattr(dev, "device_kind", str(dev)),
        backend=jax.default_backend(),
        cpu_count=os.cpu_count(),
        mujoco=mujoco.__version__,
        jax=jax.__version__,
        stage=a.stage,
        start=a.start,
        popsize=a.popsize,
        cpu_popsize=a.cpu_popsize or a.popsize,
        rollouts=a.rollouts,
        duration=a.duration,
        rows=rows,
        agreement=agreement,
        command=" ".join(sys.argv),
      ),
      f,
      indent=2,
    )
  print(f"wrote {out}")
