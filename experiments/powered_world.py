"""The powered-prosthesis world (``configs/table1_sim_powered.toml``): does the tuned walker walk,
and how much push-off does the quasi-passive curve give?

The world: spring 450 N·m/rad, torque limit 150 N·m, offset bounds [-0.25, 0.15] rad; the
committed walker (tuned at 225 N·m/rad, not re-tuned), the CPU-default Table 1's starts (seed
100, 8 walkers x 20 s, plain MuJoCo engine, no walker noise). The prosthesis: zero offset, then
the quasi-passive curve at each amplitude A, run two ways:

* ``controller`` (default): Table 1's ``quasi_passive`` row, ``controllers.quasi_passive`` at
  25 Hz (``eval.prosthesis_every = 4``) from the foot-load channels, through
  ``closed_loop.run``;
* ``policy``: the demonstrations' training prosthesis without its random offsets,
  ``StrideOffsetPolicy(quasi_passive=A, random=0)`` at 100 Hz from the engine's heel strikes.

Per stride (``closed_loop.stride_cut``): the peak plantarflexion torque (N·m, N·m/kg) and the net
and positive ankle work (``mpipjax.sim.variability.ankle_work``).

    python experiments/powered_world.py                  # amplitudes 0, 0.1, 0.2, 0.3
    python experiments/powered_world.py --amplitude 0.25 --prosthesis policy

Writes experiments/results/powered_world.json.
"""

from __future__ import annotations

import argparse
import json
import os

import mujoco
import numpy as np
from walker_variability import walk  # experiments/ (the script's directory)

from mpipjax import controllers
from mpipjax.config import WorldConfig
from mpipjax.eval import closed_loop
from mpipjax.sim import variability

AMPLITUDES = (0.0, 0.1, 0.2, 0.3)
WORLD = WorldConfig(spring_stiffness=450.0, offset_bounds=(-0.25, 0.15), torque_limit=150.0)
OUT = os.path.join(os.path.dirname(__file__), "results", "powered_world.json")


def walk_controller(
  amplitude: float,
  walkers: int = 8,
  duration: float = 20.0,
  threads: int | None = None,
  walker: str = "amputee",
) -> dict:
  """Table 1's quasi-passive controller (A = 0: the passive row at zero offset) in ``WORLD``."""
  cfg = closed_loop.ClosedLoopConfig(
    walkers=walkers,
    duration=duration,
    prosthesis_every=4,
    seed=100,
    threads=threads,
    world=WORLD,
    walker=walker,
  )
  pop = closed_loop.make_walkers(cfg)
  layout = closed_loop.sensor_layout(1.0 / pop.control_dt)  # the observed sensors + control
  ctrl_cfg = controllers.ControllerConfig(
    control=("prosthesis_offset",), control_rate=1.0 / (pop.control_dt * cfg.prosthesis_every)
  )
  weight = float(pop.tm.sensors.total_weight)
  if amplitude > 0:
    qp = controllers.QuasiPassiveConfig(
      amplitude=amplitude, load_channels=("heel_force_r", "toe_force_r")
    )
    ctrl = controllers.quasi_passive(layout, qp, weight, ctrl_cfg)
  else:
    ctrl = controllers.passive(layout, 0.0, ctrl_cfg)
  r = closed_loop.run(f"A={amplitude}", ctrl, pop, cfg, progress=False)
  cv = variability.stride_cv(r.values, r.channels, r.strides, r.dt)
  work = variability.ankle_work(r.values, r.channels, r.strides, r.dt, r.body_mass)
  return dict(
    quasi_passive=amplitude,
    falls=int(np.sum(r.fell)),
    time_alive=np.round(r.time_alive, 2).tolist(),
    body_mass=r.body_mass,
    wall_s=round(r.wall_s, 1),
    **cv,
    ankle=work,
  )


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--amplitude", action="append", type=float, default=[])
  ap.add_argument("--walkers", type=int, default=8)
  ap.add_argument("--duration", type=float, default=20.0)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--prosthesis", choices=("controller", "policy"), default="controller")
  ap.add_argument(
    "--walker",
    default="amputee",
    help="committed walker set (amputee: tuned at 225 N·m/rad; amputee_powered: re-tuned here)",
  )
  ap.add_argument("--out", default=OUT)
  args = ap.parse_args(argv)
  rows = []
  for amp in args.amplitude or AMPLITUDES:
    if args.prosthesis == "controller":
      r = walk_controller(amp, args.walkers, args.duration, args.threads, args.walker)
    else:
      r = walk(
        world=WORLD,
        quasi_passive=amp,
        walkers=args.walkers,
        duration=args.duration,
        threads=args.threads,
      )
    rows.append(r)
    a = r["ankle"]
    print(
      f"A = {amp:.2f} rad: falls {r['falls']}/{args.walkers}, peak PF torque "
      f"{a['peak_pf_torque']:.1f} N·m ({a['peak_pf_torque_per_kg']:.2f} N·m/kg), net work "
      f"{a['net_work']:+.2f} J (+{a['positive_work']:.2f} / {a['negative_work']:.2f}) per stride, "
      f"stride {r['stride_time_mean']:.3f} s, knee impulse {r['knee_impulse_mean']:.0f} N·s, "
      f"{a['strides']} strides, {r['wall_s']:.0f} s",
      flush=True,
    )
  out = dict(
    setup=dict(
      world=dict(
        spring_stiffness=WORLD.spring_stiffness,
        spring_damping=WORLD.spring_damping,
        offset_bounds=list(WORLD.offset_bounds),
        torque_limit=WORLD.torque_limit,
      ),
      walker=args.walker
      + (" (tuned at 225 N·m/rad; not re-tuned)" if args.walker == "amputee" else ""),
      engine="mujoco",
      walkers=args.walkers,
      duration=args.duration,
      starts_seed=100,
      prosthesis=(
        "controllers.quasi_passive(A) at 25 Hz via closed_loop.run (Table 1's row), A = 0: "
        "controllers.passive(0)"
        if args.prosthesis == "controller"
        else "StrideOffsetPolicy(quasi_passive=A, random=0) at 100 Hz, A = 0: zero offset"
      ),
      strides="closed_loop.stride_cut (hysteresis, skip 2, 0.6-2.0 s)",
      torque="prosthesis_torque (actuator force after the torque limit), plantarflexion = -tau",
      work="trapezoid integral of tau * prosthesis_ankle_velocity over each stride",
      mujoco=mujoco.__version__,
    ),
    amplitudes=rows,
  )
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(out, f, indent=1)
    f.write("\n")
  print("wrote", args.out)


if __name__ == "__main__":
  main()
