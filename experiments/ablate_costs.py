"""Cost-term ablation: the MPC's predicted knee and muscle load over a batch of cost weights.

For every held-out stride (observed up to several points of its stance) the filter posterior is
computed once; then the MPC is solved for a batch of cost-weight vectors in one vmapped call
(knee-force reduction weight cos(theta), muscle-force reduction weight sin(theta), theta over
[0, pi/2], plus the control-change term and a knee-force *increase* point). The predicted loads
under each solution, relative to the IP's own (mean) control, trace the Pareto front between knee
and muscle load. Optionally (--closed-loop N) N points of the front are also walked in closed loop
on the simulated amputee, which measures what the prediction promised: all N points in one
run (the cost weights are per-walker MPC state), on the same starts and filter draws.

    python experiments/ablate_costs.py --demos experiments/results/table1_sim/demos.npz
    python experiments/ablate_costs.py                  # synthetic strides (no simulator)

Writes experiments/results/ablate_costs/{ablation.csv, pareto.png, config.json}.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import costs, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.data import Demonstrations, select_channels
from mpipjax.paper.table1 import DEFAULT_CHANNELS
from mpipjax.primitives import FitConfig, fit


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--demos", default="", help="demonstrations NPZ (default: synthetic strides)")
  ap.add_argument("--points", type=int, default=16, help="weight vectors on the front")
  ap.add_argument(
    "--test-strides",
    type=int,
    default=32,
    help="held-out strides the front is predicted on (each solved at every --at; "
    "the whole quarter of the CPU table's ~1600 strides did not compile in 24 GB)",
  )
  ap.add_argument("--control-change", type=float, default=0.1)
  ap.add_argument("--horizon", type=float, default=0.3)
  ap.add_argument(
    "--at",
    type=float,
    nargs="+",
    default=[0.05, 0.15, 0.3, 0.45],
    help="stride fractions observed before each solve",
  )
  ap.add_argument("--out", default="experiments/results/ablate_costs")
  ap.add_argument(
    "--closed-loop",
    type=int,
    default=0,
    help="also walk this many front points in closed loop (simulated amputee)",
  )
  ap.add_argument(
    "--walkers",
    type=int,
    default=0,
    help="closed loop: walkers per point (default: the CPU table's eval.walkers)",
  )
  ap.add_argument(
    "--duration",
    type=float,
    default=0.0,
    help="closed loop: seconds walked (default: the CPU table's eval.duration)",
  )
  args = ap.parse_args(argv)
  for name in ("points", "test_strides"):
    if getattr(args, name) < 1:
      ap.error(f"--{name.replace('_', '-')}: expected at least 1, got {getattr(args, name)}")
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "config.json"), "w") as f:
    json.dump(vars(args), f, indent=1)

  if args.demos:
    demos = select_channels(Demonstrations.load_npz(args.demos), DEFAULT_CHANNELS)
    knee, muscle, control = "knee_contact_vertical_r", "muscle_groups_r", "prosthesis_offset"
  else:
    demos = synthetic.cyclic_demos(40, seed=0)
    knee, muscle, control = "knee_force", "muscle_force", "ankle_offset"
  n_test = max(2, len(demos) // 4)  # the last quarter is held out ...
  train = Demonstrations(demos.schema, demos.trajectories[:-n_test], demos.sample_rate)
  test = demos.trajectories[-n_test:][: args.test_strides]  # ... and up to --test-strides solved
  model = fit(train, FitConfig(basis=BasisConfig("vonmises", 10)))
  cost_cfg = costs.CostConfig(
    knee_channels=(knee,), muscle_channels=(muscle,), prosthesis_ankle=None, control=(control,)
  )
  mcfg = mpc.MPCConfig(cost=cost_cfg, n_candidates=8, iterations=60)
  names = cost_cfg.term_names
  theta = np.linspace(0, np.pi / 2, args.points)
  weights = np.zeros((args.points + 1, len(names)))
  weights[:-1, names.index(costs.KNEE_FORCE_REDUCTION)] = np.cos(theta)
  weights[:-1, names.index(costs.MUSCLE_FORCE_REDUCTION)] = np.sin(theta)
  weights[-1, names.index(costs.KNEE_FORCE_INCREASE)] = 1.0  # the paper's "MPIP increase"
  weights[:, names.index(costs.CONTROL_CHANGE)] = args.control_change
  base = mpc.default_params(model, mcfg, signal_horizon=args.horizon, control_horizon=args.horizon)
  fparams = enkf.default_params(model)
  observed = np.array([g == "observed" for g in model.layout.groups])

  # Posterior states at the chosen points of every held-out stride (host loop: few states).
  states = []
  for s in test:
    for a in args.at:
      n = max(2, int(a * (len(s) - 1)))
      obs = np.where(observed, s[:n], np.nan)
      s0 = enkf.init(model, enkf.FilterConfig(update="sqrt"), fparams, jax.random.PRNGKey(0))
      st, _ = enkf.filter(model, fparams, s0, jnp.asarray(obs, jnp.float32), None, method="sqrt")
      states.append(st)
  states = jax.tree.map(lambda *x: jnp.stack(x), *states)
  k_term, m_term = (
    names.index(costs.KNEE_FORCE_REDUCTION),
    names.index(costs.MUSCLE_FORCE_REDUCTION),
  )

  def one(w, state):
    p = base._replace(cost_weights=jnp.asarray(w, base.cost_weights.dtype))
    res = mpc.solve(model, state, mcfg, p, jax.random.PRNGKey(1))
    problem = mpc.prepare(model, state, mcfg, p)
    ip_vals = mpc.term_values(problem, mcfg, problem.control_mean)
    return res.term_values[k_term] / ip_vals[k_term], res.term_values[m_term] / ip_vals[m_term]

  batch = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None)))
  knee_rel, muscle_rel = (np.asarray(x) for x in batch(jnp.asarray(weights), states))
  rows = []
  for i, w in enumerate(weights):
    rows.append(
      {
        **{f"w_{n}": float(w[j]) for j, n in enumerate(names)},
        "predicted_knee_rel": float(knee_rel[i].mean()),
        "predicted_knee_rel_sd": float(knee_rel[i].std()),
        "predicted_muscle_rel": float(muscle_rel[i].mean()),
        "predicted_muscle_rel_sd": float(muscle_rel[i].std()),
        "n_states": int(knee_rel.shape[1]),
      }
    )
  path = os.path.join(args.out, "ablation.csv")
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
  print("predicted load under the MPC solution / under the IP mean control (∫F² over the horizon)")
  print(" w_knee  w_muscle  w_increase | knee    muscle")
  for r in rows:
    print(
      f" {r['w_knee_force_reduction']:6.2f}  {r['w_muscle_force_reduction']:8.2f}  "
      f"{r['w_knee_force_increase']:10.2f} | {r['predicted_knee_rel']:.3f}  "
      f"{r['predicted_muscle_rel']:.3f}"
    )
  try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.plot(
      [r["predicted_knee_rel"] for r in rows[:-1]],
      [r["predicted_muscle_rel"] for r in rows[:-1]],
      "o-",
      label="knee/muscle weights",
    )
    ax.plot(
      [rows[-1]["predicted_knee_rel"]],
      [rows[-1]["predicted_muscle_rel"]],
      "s",
      label="knee increase",
    )
    ax.axvline(1, color="0.7", lw=0.8)
    ax.axhline(1, color="0.7", lw=0.8)
    ax.set_xlabel("predicted knee load / IP mean control")
    ax.set_ylabel("predicted muscle load / IP mean control")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "pareto.png"), dpi=120)
  except ImportError as e:
    print("plot skipped:", e, file=sys.stderr)

  if args.closed_loop and args.demos:
    from mpipjax import controllers
    from mpipjax.eval import closed_loop
    from mpipjax.eval import results as results_lib
    from mpipjax.paper import table1

    cfg = table1.load_config("configs/table1_sim.toml")
    n_w = args.walkers or cfg.eval.walkers
    cl_cfg = dataclasses.replace(
      closed_loop.config_for(cfg), walkers=n_w, duration=args.duration or cfg.eval.duration
    )
    walkers = closed_loop.make_walkers(cl_cfg)
    rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
    # Every front point walks the same starts with the same filter draws, all in one run of one
    # program: the cost weights are per-walker state (walker i + j W walks point j as walker i).
    points = np.linspace(0, args.points - 1, args.closed_loop).round().astype(int)
    per_walker = jax.tree.map(
      lambda x: jnp.repeat(jnp.asarray(x)[None], n_w * len(points), 0), base
    )
    per_walker = per_walker._replace(
      cost_weights=jnp.asarray(np.repeat(weights[points], n_w, 0), base.cost_weights.dtype)
    )
    ctrl = controllers.mpip(
      model,
      mcfg,
      base,
      *cfg.filter.build(model),
      controllers.ControllerConfig(control_rate=rate),
    )
    r = closed_loop.run(
      f"{len(points)} front points",
      ctrl,
      closed_loop.tile_walkers(walkers, len(points)),
      cl_cfg,
      model=model,
      mpc_params=per_walker,
    )
    m, nm, vals = results_lib.run_metrics(r)
    kn = results_lib.stride_integral(vals, nm, knee, r.strides, r.dt)
    valid, muscle_imp = np.asarray(m.valid), np.asarray(m.muscle_impulse_r)
    out = []
    for j, i in enumerate(points):
      rows = slice(j * n_w, (j + 1) * n_w)
      ok = valid[rows]
      out.append(
        (
          float(theta[i]),
          float(kn[rows][ok].mean()),
          float(muscle_imp[rows][ok].mean()),
          int(ok.sum()),
        )
      )
      print(
        f"closed loop theta={theta[i]:.2f}: knee impulse {out[-1][1]:.0f} N·s, muscle "
        f"impulse {out[-1][2]:.0f} N·s over {out[-1][3]} strides"
      )
    with open(os.path.join(args.out, "closed_loop.csv"), "w") as f:
      f.write("theta,knee_impulse,muscle_impulse,strides\n")
      f.writelines(",".join(map(str, o)) + "\n" for o in out)
  print("wrote", path)


if __name__ == "__main__":
  main()
