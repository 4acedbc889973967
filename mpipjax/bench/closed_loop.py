"""Closed-loop strides per second with the MPIP controller (filter + MPC every control tick).

Side by side in one run, on the simulated amputee (``mpipjax.eval.closed_loop``, the committed walker):

* baseline: one walker, plain MuJoCo on one CPU thread, the MPIP controller called per tick;
* batched: `--walkers` walkers, MuJoCo stepped in `--threads` threads, the controller vmapped;
* MJX (`--mjx-walkers B ...`): the ``"mjx"`` engine, physics + walker + controller in one float64
  jitted program per chunk on the default JAX backend (a GPU where there is one), for the
  passive prosthesis and for MPIP. Rates are steady state: the chunks after the first (which
  compiles) are timed; compile + first chunk is reported apart.

Counts only strides the metrics count (after the start-up strides). Writes
experiments/results/bench_closed_loop_<backend>.json (under the current directory) or --out.

    mpipjax bench closed_loop -- --walkers 8 --threads 2 --duration 10
    python experiments/bench_closed_loop.py --walkers 8 --threads 2 --duration 10   # the same
    python experiments/bench_closed_loop.py --walkers 16 --mjx-walkers 2048 --duration 6   # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import jax
import numpy as np

from mpipjax import xla_flags
from mpipjax.bench import result_path
from mpipjax.data import Demonstrations, select_channels
from mpipjax.eval import closed_loop
from mpipjax.paper import table1


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench closed_loop",
    description=__doc__,
    formatter_class=argparse.RawTextHelpFormatter,
  )
  ap.add_argument(
    "--demos",
    default="experiments/results/table1_sim/demos.npz",
    help="training strides for the IP; simulated as configs/table1_sim.toml's "
    "[demos] (and written there) when the file is missing",
  )
  ap.add_argument("--walkers", type=int, default=8)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--duration", type=float, default=10.0)
  ap.add_argument("--mjx-walkers", type=int, nargs="*", default=[])
  ap.add_argument("--mjx-controllers", nargs="*", default=["passive", "mpip_knee"])
  ap.add_argument("--chunk-seconds", type=float, default=2.0)
  ap.add_argument("--skip-cpu", action="store_true", help="only the MJX rows")
  ap.add_argument("--out", default=None)
  return ap


def main(argv=None):
  args = parser().parse_args(argv)
  xla_flags.configure()  # before JAX starts: the MJX engine's CPU scheduler flag
  cfg = table1.load_config(
    "configs/table1_sim.toml" if os.path.exists("configs/table1_sim.toml") else None
  )
  if os.path.exists(args.demos):
    raw = Demonstrations.load_npz(args.demos)
  else:  # e.g. a fresh GPU machine: the demonstrations are generated, not carried
    from mpipjax import demonstrations

    print(
      f"{args.demos} missing: simulating {cfg.demos.walkers} walkers x "
      f"{cfg.demos.duration:g} s of training strides",
      flush=True,
    )
    os.makedirs(os.path.dirname(os.path.abspath(args.demos)), exist_ok=True)
    raw = demonstrations.from_config(dataclasses.replace(cfg, threads=args.threads), out=args.demos)
  demos = select_channels(raw, cfg.ip.channels)
  from mpipjax.primitives import fit

  model = fit(demos, cfg.ip.fit)
  rows = {}
  cpu_rows = (
    ()
    if args.skip_cpu
    else (
      ("one walker, 1 MuJoCo thread", 1, 1),
      (f"{args.walkers} walkers, batched", args.walkers, args.threads),
    )
  )
  for label, n, threads in cpu_rows:
    cl = closed_loop.ClosedLoopConfig(
      walkers=n,
      duration=args.duration,
      threads=threads,
      prosthesis_every=cfg.eval.prosthesis_every,
      seed=1,
    )
    walkers = closed_loop.make_walkers(cl)
    rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
    ctrl = table1.build_controllers(
      model, cfg, rate, walkers.tm.sensors.total_weight, names=["mpip_knee"]
    )["mpip_knee"]
    closed_loop.run(
      "warm-up",
      ctrl,
      walkers,
      closed_loop.ClosedLoopConfig(
        walkers=n, duration=0.5, threads=threads, prosthesis_every=cfg.eval.prosthesis_every
      ),
      model=model,
      progress=False,
    )
    r = closed_loop.run(label, ctrl, walkers, cl, model=model, progress=False)
    strides = int(np.asarray(r.strides.valid).sum())
    rows[label] = dict(
      walkers=n,
      threads=threads,
      strides=strides,
      wall_s=r.wall_s,
      strides_per_s=strides / r.wall_s,
      sim_seconds_per_s=n * args.duration / r.wall_s,
    )
    _report(rows, args, rate)
  for n in args.mjx_walkers:
    cl = closed_loop.ClosedLoopConfig(
      walkers=n,
      duration=args.duration,
      engine="mjx",
      chunk_seconds=args.chunk_seconds,
      prosthesis_every=cfg.eval.prosthesis_every,
      seed=1,
    )
    walkers = closed_loop.make_walkers(cl)
    rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
    built = table1.build_controllers(
      model, cfg, rate, walkers.tm.sensors.total_weight, names=args.mjx_controllers
    )
    for name in args.mjx_controllers:
      r = closed_loop.run(name, built[name], walkers, cl, model=model, progress=True)
      strides = int(np.asarray(r.strides.valid).sum())
      steady = float(sum(r.chunk_s[1:]))
      sim_s = n * args.chunk_seconds * (len(r.chunk_s) - 1)
      per_sim_s = strides / (n * args.duration)  # counted strides per walker-second
      rows[f"MJX {n} walkers, {name}"] = dict(
        walkers=n,
        engine="mjx",
        controller=name,
        strides=strides,
        wall_s=r.wall_s,
        compile_and_first_chunk_s=float(r.chunk_s[0]),
        steady_s=steady,
        sim_seconds_per_s=sim_s / steady,
        strides_per_s=per_sim_s * sim_s / steady,
        physics_steps_per_s=sim_s / steady / 0.002,
        falls=int(np.sum(r.fell)),
        seconds_for_10k_strides=10_000 / (per_sim_s * sim_s / steady) if strides else None,
      )
      _report(rows, args, rate)


def _report(rows, args, rate):
  """Prints the rows measured so far and (re)writes the result file, so a run cut short by a
  time limit still leaves what it measured."""
  base = rows.get("one walker, 1 MuJoCo thread", {}).get("strides_per_s", float("nan"))
  print(
    f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}); MPIP knee "
    f"controller at {rate:.0f} Hz, {args.duration:.0f} s per walker"
  )
  for label, r in rows.items():
    print(
      f"  {label:30s}: {r['strides_per_s']:6.2f} strides/s ({r['strides']} strides in "
      f"{r['wall_s']:.1f} s; {r['sim_seconds_per_s']:.2f} sim-s/s) "
      + (
        f"{r['strides_per_s'] / base:5.1f}x vs 1 walker/1 thread"
        if base > 0
        else "(no baseline stride counted: run longer)"
      ),
      flush=True,
    )
  out = result_path(args.out, f"bench_closed_loop_{jax.default_backend()}.json")
  with open(out, "w") as f:
    json.dump(
      dict(
        backend=jax.default_backend(),
        device=jax.devices()[0].device_kind,
        cpu_count=os.cpu_count(),
        rows=rows,
      ),
      f,
      indent=1,
    )
  print("wrote", out, flush=True)
