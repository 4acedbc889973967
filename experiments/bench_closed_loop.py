"""Closed-loop strides per second with the MPIP controller (filter + MPC every control tick).

Side by side in one run, on the simulated amputee (``mpipjax.closed_loop``, the committed walker):

* baseline: one walker, plain MuJoCo on one CPU thread, the MPIP controller called per tick;
* batched: `--walkers` walkers, MuJoCo stepped in `--threads` threads, the controller vmapped.

Counts only strides the metrics count (after the start-up strides). Writes
experiments/results/bench_closed_loop_<backend>.json.

    python experiments/bench_closed_loop.py --walkers 8 --threads 2 --duration 10
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from mpipjax import closed_loop, table1
from mpipjax.data import Demonstrations


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--demos", default="experiments/results/table1_sim/demos.npz")
  ap.add_argument("--walkers", type=int, default=8)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--duration", type=float, default=10.0)
  ap.add_argument("--out", default=None)
  args = ap.parse_args(argv)
  cfg = table1.load_config("configs/table1_sim.toml" if os.path.exists("configs/table1_sim.toml")
                           else None)
  demos = table1.ip_demonstrations(Demonstrations.load_npz(args.demos), cfg.ip.channels)
  from mpipjax.primitives import FitConfig, fit
  from mpipjax.basis import BasisConfig
  model = fit(demos, FitConfig(basis=BasisConfig(cfg.ip.basis, cfg.ip.n_basis)))
  rows = {}
  for label, n, threads in (("one walker, 1 MuJoCo thread", 1, 1),
                            (f"{args.walkers} walkers, batched", args.walkers, args.threads)):
    cl = closed_loop.ClosedLoopConfig(walkers=n, duration=args.duration, threads=threads,
                                      prosthesis_every=cfg.eval.prosthesis_every, seed=1)
    walkers = closed_loop.make_walkers(cl)
    rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
    ctrl = table1.build_controllers(model, cfg, rate, walkers.tm.sensors.total_weight)["mpip_knee"]
    closed_loop.run("warm-up", ctrl, walkers, closed_loop.ClosedLoopConfig(
        walkers=n, duration=0.5, threads=threads, prosthesis_every=cfg.eval.prosthesis_every),
                    model=model, progress=False)
    r = closed_loop.run(label, ctrl, walkers, cl, model=model, progress=False)
    strides = int(np.asarray(r.strides.valid).sum())
    rows[label] = dict(walkers=n, threads=threads, strides=strides, wall_s=r.wall_s,
                       strides_per_s=strides / r.wall_s,
                       sim_seconds_per_s=n * args.duration / r.wall_s)
  base = rows["one walker, 1 MuJoCo thread"]["strides_per_s"]
  print(f"backend {jax.default_backend()}; MPIP knee controller at {rate:.0f} Hz, "
        f"{args.duration:.0f} s per walker")
  for label, r in rows.items():
    print(f"  {label:30s}: {r['strides_per_s']:6.2f} strides/s ({r['strides']} strides in "
          f"{r['wall_s']:.1f} s; {r['sim_seconds_per_s']:.2f} sim-s/s) "
          f"{r['strides_per_s'] / base:5.1f}x")
  out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                 f"bench_closed_loop_{jax.default_backend()}.json")
  with open(out, "w") as f:
    json.dump(dict(backend=jax.default_backend(), rows=rows), f, indent=1)
  print("wrote", out)


if __name__ == "__main__":
  main()
