"""Stride-to-stride variability of the reflex walker under motor and sensory noise.

The committed walker (``amputee``) on the CPU-default Table 1's evaluation starts (seed 100,
8 walkers x 20 s, plain MuJoCo engine) with the zero-offset (passive) prosthesis, at noise 0
and a few levels of ``[walker] motor_noise`` / ``sensory_noise`` (``mpipjax.sim.walker.WalkerNoise``).
Strides are cut as the closed-loop evaluation cuts them (``closed_loop.stride_cut``); the CVs
are within each walker, averaged over walkers (``mpipjax.sim.variability.stride_cv``).

    python experiments/walker_variability.py                       # the levels below
    python experiments/walker_variability.py --level 0.1,0.0,0.05  # motor, sensory, tau

Writes experiments/results/walker_variability.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import mujoco
import numpy as np

from mpipjax.biomech import strides as strides_lib
from mpipjax.biomech.metrics import StrideWindows
from mpipjax.config import WorldConfig
from mpipjax.eval import closed_loop
from mpipjax.sim import engines, variability
from mpipjax.sim import walker as walker_lib
from mpipjax.sim.prosthesis import StrideOffsetPolicy
from mpipjax.sim.step import RolloutConfig

# (motor, sensory, tau): noise 0 first.
LEVELS = ((0.0, 0.0, 0.0), (0.1, 0.0, 0.05), (0.2, 0.0, 0.05), (0.1, 0.01, 0.05))
OUT = os.path.join(os.path.dirname(__file__), "results", "walker_variability.json")


def walk(
  world: WorldConfig = WorldConfig(),
  noise: walker_lib.WalkerNoise = walker_lib.WalkerNoise(),
  quasi_passive: float = 0.0,
  walkers: int = 8,
  duration: float = 20.0,
  seed: int = 100,
  threads: int | None = None,
) -> dict:
  """One population's walk (zero offset, or the quasi-passive curve of amplitude
  ``quasi_passive`` without random offsets): falls, stride CVs and the prosthesis' work."""
  cfg = closed_loop.ClosedLoopConfig(walkers=walkers, duration=duration, seed=seed, world=world)
  pop = closed_loop.make_walkers(cfg)
  tm = pop.tm
  rc = RolloutConfig(duration=duration, control_dt=pop.control_dt, noise=noise)
  prosthesis = None
  if quasi_passive > 0:
    prosthesis = StrideOffsetPolicy(
      quasi_passive=quasi_passive,
      random=0.0,
      bounds=tm.model_config.offset_bounds,
      control_dt=pop.control_dt,
    )
  tic = time.perf_counter()
  res = engines.MujocoEngine(tm, rc, nthread=threads).run(
    pop.params, pop.states, prosthesis=prosthesis, channels=True
  )
  wall = time.perf_counter() - tic
  assert res.channels is not None
  names = list(res.channel_names)
  side = tm.model_config.prosthesis_side
  foot = res.channels[:, :, names.index(f"heel_force_{side}")]
  foot = foot + res.channels[:, :, names.index(f"toe_force_{side}")]
  cut = closed_loop.stride_cut(cfg)
  weight = float(tm.sensors.total_weight)
  wins = [
    strides_lib.stride_windows(
      *strides_lib.cut_strides(
        foot[w], pop.control_dt, cut, res.time_alive[w], duration, body_weight=weight
      ),
      cfg.max_strides,
    )
    for w in range(walkers)
  ]
  strides = StrideWindows(*(np.stack([w[i] for w in wins]) for i in range(3)))
  mass = weight / 9.81
  cv = variability.stride_cv(res.channels, names, strides, pop.control_dt)
  work = variability.ankle_work(res.channels, names, strides, pop.control_dt, mass)
  return dict(
    noise=dict(motor=noise.motor, sensory=noise.sensory, tau=noise.tau, seed=noise.seed),
    quasi_passive=quasi_passive,
    falls=int(np.sum(res.fell)),
    time_alive=np.round(res.time_alive, 2).tolist(),
    body_mass=mass,
    wall_s=round(wall, 1),
    **cv,
    ankle=work,
  )


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--level", action="append", default=[], help="motor,sensory,tau (repeatable)")
  ap.add_argument("--walkers", type=int, default=8)
  ap.add_argument("--duration", type=float, default=20.0)
  ap.add_argument("--seed", type=int, default=0, help="noise seed")
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--out", default=OUT)
  args = ap.parse_args(argv)
  levels = [tuple(float(x) for x in s.split(",")) for s in args.level] or list(LEVELS)
  rows = []
  for motor, sensory, tau in levels:
    noise = walker_lib.WalkerNoise(motor=motor, sensory=sensory, tau=tau, seed=args.seed)
    r = walk(noise=noise, walkers=args.walkers, duration=args.duration, threads=args.threads)
    rows.append(r)
    print(
      f"motor {motor:.3f} sensory {sensory:.3f} tau {tau:.3f}: falls {r['falls']}/"
      f"{args.walkers}, stride time {r['stride_time_mean']:.3f} s CV "
      f"{100 * r['stride_time_cv']:.2f} %, knee impulse {r['knee_impulse_mean']:.0f} N·s CV "
      f"{100 * r['knee_impulse_cv']:.2f} % (pooled {100 * r['stride_time_cv_pooled']:.2f} / "
      f"{100 * r['knee_impulse_cv_pooled']:.2f} %), strides {sum(r['strides'])}, "
      f"{r['wall_s']:.0f} s",
      flush=True,
    )
  out = dict(
    setup=dict(
      walker="amputee",
      engine="mujoco",
      walkers=args.walkers,
      duration=args.duration,
      starts_seed=100,
      prosthesis="zero offset",
      strides="closed_loop.stride_cut (hysteresis, skip 2, 0.6-2.0 s)",
      cv="within each walker (ddof 1), averaged over walkers; pooled: over every stride",
      knee_channel="knee_contact_vertical_r",
      mujoco=mujoco.__version__,
    ),
    levels=rows,
  )
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(out, f, indent=1)
    f.write("\n")
  print("wrote", args.out)


if __name__ == "__main__":
  main()
