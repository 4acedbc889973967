"""Best-fixed-curve search evaluations/s: MuJoCo threads vs one MJX program, side by side.

One CMA-ES generation of the yardstick search (``mpipjax.eval.best_curve``): ``--population``
random curves of the search box, each walking ``--walkers`` training walkers for ``--duration``
s in closed loop (the CPU-default Table 1's ``[yardstick]`` otherwise), scored by

* ``mujoco``, 1 thread (the baseline), and ``--threads`` threads: ``engines.MujocoEngine``;
* ``mjx`` (with ``--mjx``, or by default where JAX's backend is a GPU): ``engines.MjxEngine``
  (float64), ``--mjx-population`` curves; its first call compiles and is reported apart, the
  second is timed.

Each row: evaluations (curves) per second, walker-seconds simulated per second, and the ratio to
the 1-thread baseline; the two engines' costs on the same curves (they agree where the engines'
walks do). Then demonstration strides/s: the training prosthesis on ``--demo-walkers`` walkers
for ``--demo-duration`` s (``sim.demos.simulate``), on the engines it supports. Writes
``experiments/results/bench_yardstick_<backend>.json`` (under the current directory) or ``--out``.

    mpipjax bench yardstick -- --population 4 --walkers 2 --duration 4          # CPU, quick
    python experiments/bench_yardstick.py --threads 16 --mjx --mjx-population 64 # a GPU machine
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

from mpipjax.bench import result_path


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench yardstick",
    description=__doc__,
    formatter_class=argparse.RawTextHelpFormatter,
  )
  ap.add_argument("--population", type=int, default=8, help="curves of the MuJoCo rows")
  ap.add_argument("--walkers", type=int, default=None, help="training walkers per curve")
  ap.add_argument("--duration", type=float, default=None, help="seconds per training walk")
  ap.add_argument("--threads", type=int, default=os.cpu_count())
  ap.add_argument("--mjx", action="store_true", help="also the MJX row (default: on a GPU)")
  ap.add_argument("--mjx-population", type=int, default=None, help="curves of the MJX row")
  ap.add_argument("--demo-walkers", type=int, default=8)
  ap.add_argument("--demo-duration", type=float, default=10.0)
  ap.add_argument("--skip-demos", action="store_true")
  ap.add_argument(
    "--mjx-demo-walkers", type=int, default=None, help="walkers of the MJX demonstrations row"
  )
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--out", default=None)
  return ap


def _curves(n: int, seed: int, bounds) -> np.ndarray:
  from mpipjax.eval import best_curve as bc

  rng = np.random.default_rng(seed)
  return np.stack([bc.curve(bc.decode(x), bounds) for x in rng.normal(scale=0.5, size=(n, 5))])


def _row(label, engine, threads, curves, cfg, log) -> tuple[dict, np.ndarray]:
  from mpipjax.eval import best_curve as bc

  c = dataclasses.replace(
    cfg, threads=threads, yardstick=dataclasses.replace(cfg.yardstick, engine=engine)
  )
  t0 = time.perf_counter()
  tw = bc.TrainingWalkers(c)
  m = tw.measure(curves)
  first = time.perf_counter() - t0
  t1 = time.perf_counter()
  m = tw.measure(curves, reuse=False)  # walked again (not the first walk's numbers)
  wall = time.perf_counter() - t1
  ys = c.yardstick
  cost = np.nanmean(np.where(m["strides"] > 0, m["knee"]["stride"], np.nan), axis=1)
  row = dict(
    label=label,
    engine=engine,
    threads=threads,
    evaluations=len(curves),
    walkers_per_evaluation=ys.walkers,
    duration=ys.duration,
    first_call_s=first,
    wall_s=wall,
    evaluations_per_s=len(curves) / wall,
    walker_seconds_per_s=len(curves) * ys.walkers * ys.duration / wall,
    falls=int(m["fell"].sum()),
    knee_per_stride=[float(x) for x in cost],
  )
  log(
    f"{label:28s} {row['evaluations_per_s']:8.3f} evaluations/s  "
    f"{row['walker_seconds_per_s']:8.1f} walker-s/s  (first call {first:.1f} s)"
  )
  return row, cost


def main(argv=None) -> int:
  """Run the benchmark (module docstring); write its JSON; return 0."""
  a = parser().parse_args(argv)
  jax.config.update("jax_enable_x64", True)
  from mpipjax.paper import table1
  from mpipjax.sim import demos as demos_lib

  say = lambda msg: print(msg, flush=True)
  cfg = table1.default_config()
  ys = dataclasses.replace(
    cfg.yardstick,
    walkers=a.walkers or cfg.yardstick.walkers,
    duration=a.duration or cfg.yardstick.duration,
  )
  cfg = dataclasses.replace(cfg, yardstick=ys)
  backend = jax.default_backend()
  mjx = a.mjx or backend == "gpu"
  bounds = tuple(cfg.world.offset_bounds)
  curves = _curves(a.population, a.seed, bounds)
  say(
    f"yardstick search: {a.population} curves x {ys.walkers} walkers x {ys.duration:g} s "
    f"(backend {backend}, {os.cpu_count()} cores)"
  )
  rows = []
  base, base_cost = _row("mujoco, 1 thread", "mujoco", 1, curves, cfg, say)
  rows.append(base)
  if a.threads and a.threads > 1:
    r, _ = _row(f"mujoco, {a.threads} threads", "mujoco", a.threads, curves, cfg, say)
    rows.append(r)
  if mjx:
    n = a.mjx_population or a.population
    mc = _curves(n, a.seed, bounds)  # the first a.population curves are the MuJoCo rows'
    r, cost = _row(f"mjx, {n} curves", "mjx", None, mc, cfg, say)
    k = min(len(cost), len(base_cost))
    r["knee_vs_mujoco_percent"] = [
      float(100 * (x / y - 1)) for x, y in zip(cost[:k], base_cost[:k])
    ]
    rows.append(r)
  for r in rows:
    r["ratio_vs_mujoco_1thread"] = r["evaluations_per_s"] / base["evaluations_per_s"]
    say(f"  {r['label']:28s} x{r['ratio_vs_mujoco_1thread']:.2f} vs 1 MuJoCo thread")
  demos = []
  if not a.skip_demos:
    runs = [("mujoco", t, a.demo_walkers) for t in sorted({1, a.threads or 1})]
    if mjx:
      runs.append(("mjx", None, a.mjx_demo_walkers or a.demo_walkers))
    for engine, threads, walkers in runs:
      t0 = time.perf_counter()
      d = demos_lib.simulate(
        demos_lib.SimulateConfig(
          walkers=walkers,
          duration=a.demo_duration,
          threads=threads,
          seed=a.seed,
          excitation=cfg.demos.excitation,
          engine=engine,
        )
      )
      wall = time.perf_counter() - t0
      demos.append(
        dict(
          engine=engine,
          threads=threads,
          walkers=walkers,
          duration=a.demo_duration,
          strides=len(d),
          wall_s=wall,
          strides_per_s=len(d) / wall,
        )
      )
      say(f"demonstrations, {engine} ({threads or 'GPU'}): {len(d) / wall:.2f} strides/s")
    for r in demos:
      r["ratio_vs_mujoco_1thread"] = r["strides_per_s"] / demos[0]["strides_per_s"]
  out = dict(
    meta=dict(
      backend=backend,
      device=str(jax.devices()[0].device_kind),
      cpu_count=os.cpu_count(),
      jax=jax.__version__,
      argv=list(sys.argv[1:] if argv is None else argv),
      time=time.strftime("%Y-%m-%d %H:%M:%S"),
    ),
    search=rows,
    demonstrations=demos,
  )
  path = result_path(a.out, f"bench_yardstick_{backend}.json")
  with open(path, "w") as f:
    json.dump(out, f, indent=1)
  say(f"-> {path}")
  return 0
