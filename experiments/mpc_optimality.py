"""How close each MPC solver comes to the exact optimum on Table 1's own MPC problems.

Filter states along demonstration strides (the Table-1 IP and filter, the observed channels fed
in) give the box QPs of the MPIP rows (each row's term, control change and control Mahalanobis,
the configured horizons); each is solved by the configured solver (Table 1: Adam, 8 candidates x
50 iterations), by FISTA at the same K and T, by FISTA with one start, and exactly (SciPy's
BVLS, float64). Reported per row and solver: the cost gap `J - J*` relative to the improvement
available over the reactive IP's control weights (`J(v_ip) - J*`: 1 = no better than the IP,
0 = the optimum), and the command gap `|u(v) - u(v*)|` in rad at the tick's phase.

    python experiments/mpc_optimality.py --run runs/table1_sim   # demos.npz + parts/ip.npz there

Writes experiments/results/mpc_optimality.json (or --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import data as data_lib
from mpipjax import enkf, mpc
from mpipjax.bench import mpc as bench_mpc
from mpipjax.bench import result_path
from mpipjax.eval import store
from mpipjax.paper import table1
from mpipjax.primitives import fit


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--config", default="configs/table1_sim.toml")
  ap.add_argument("--run", default="runs/table1_sim", help="a Table-1 run: demos.npz, parts/ip.npz")
  ap.add_argument("--rows", default="mpip_knee,mpip_muscle,mpip_intact_knee,mpip_symmetry")
  ap.add_argument("--strides", type=int, default=16, help="demonstration strides filtered")
  ap.add_argument("--every", type=int, default=5, help="samples between the states kept")
  ap.add_argument(
    "--fista-iterations",
    default="",
    help="comma-separated extra iteration counts of FISTA with one start, e.g. 5,10,20",
  )
  ap.add_argument("--out", default=None, help="default experiments/results/mpc_optimality.json")
  return ap


def filter_states(model, cfg, strides, every: int):
  """Ensembles after every `every`-th sample of each stride (filtered from the prior)."""
  fcfg, fparams = cfg.filter.build(model)
  state0 = enkf.init(model, fcfg, fparams, jax.random.PRNGKey(0))
  observed = np.array([g == "observed" for g in model.layout.groups])

  @jax.jit
  def walk(obs, mask):
    def body(s, inp):
      s, _ = enkf.step(model, fparams, s, inp[0], inp[1], jax.random.PRNGKey(0), method=fcfg.update)
      return s, s.ensemble

    return jax.lax.scan(body, state0, (obs, mask))[1]

  out = []
  for s in strides:
    mask = np.isfinite(s) & observed
    ens = np.asarray(walk(jnp.asarray(np.nan_to_num(s)), jnp.asarray(mask)))
    out.append(ens[every::every])
  return np.concatenate(out), state0.prior_weights


def row_problems(model, mcfg, mp, ens, prior):
  """`(H, g, c, lo, hi, v_ip, phase)` of each state's box QP (float64)."""

  @jax.jit
  def build(e):
    prob = mpc.prepare(model, enkf.FilterState(e, prior), mcfg, mp)
    h, g, c = mpc.weighted_quadratic(prob, mp)
    return h, g, c, prob.lower, prob.upper, prob.control_mean, prob.phase

  return [np.asarray(x, np.float64) for x in jax.vmap(build)(jnp.asarray(ens))]


def main(argv=None) -> int:
  args = parser().parse_args(argv)
  jax.config.update("jax_enable_x64", True)  # the closed loop's precision
  cfg = table1.load_config(args.config)
  demos = data_lib.Demonstrations.load_npz(os.path.join(args.run, "demos.npz"))
  ip_path = os.path.join(args.run, "parts", "ip.npz")
  ipd = data_lib.select_channels(demos, cfg.ip.channels)
  model = None
  for given in (None, demos):  # the run simulated its demonstrations, or was given them
    try:
      model, _ = store.load_ip(ip_path, store.ip_fingerprint(cfg, given))
      break
    except (OSError, ValueError):
      continue
  if model is None:
    print(f"{ip_path}: not this config's IP; fitting it", file=sys.stderr)
    model = fit(ipd, cfg.ip.fit)
  strides = [np.asarray(s, np.float64) for s in ipd.trajectories[-args.strides :]]
  t0 = time.perf_counter()
  ens, prior = filter_states(model, cfg, strides, args.every)
  print(f"{len(ens)} filter states from {len(strides)} strides", file=sys.stderr, flush=True)
  key = jax.random.PRNGKey(0)
  out = {
    "what": __doc__.split("\n\n")[0],
    "config": args.config,
    "run": args.run,
    "states": int(len(ens)),
    "rows": {},
  }
  for row in args.rows.split(","):
    mcfg, mp = table1.mpc_setup(model, cfg, row)
    h, g, c, lo, hi, v_ip, phase = row_problems(model, mcfg, mp, ens, prior)
    v_star = np.stack([bench_mpc.exact(h[i], g[i], c[i], lo[i], hi[i]) for i in range(len(c))])
    j = lambda v: np.array([bench_mpc.cost(h[i], g[i], c[i], v[i]) for i in range(len(c))])
    j_star, j_ip = j(v_star), j(v_ip)
    room = np.maximum(j_ip - j_star, 1e-12 * np.maximum(np.abs(j_star), 1.0))
    u_star = np.asarray(jax.vmap(lambda v, p: mpc.command(model, mcfg, v, p))(v_star, phase))
    solvers = {
      f"{mcfg.optimizer}_k{mcfg.n_candidates}_t{mcfg.iterations} (configured)": mcfg,
      f"fista_k{mcfg.n_candidates}_t{mcfg.iterations}": dataclasses.replace(
        mcfg, optimizer="fista"
      ),
      f"fista_k1_t{mcfg.iterations}": dataclasses.replace(mcfg, optimizer="fista", n_candidates=1),
    }
    for t in (int(x) for x in args.fista_iterations.split(",") if x):
      solvers[f"fista_k1_t{t}"] = dataclasses.replace(
        mcfg, optimizer="fista", n_candidates=1, iterations=t
      )
    res = {"improvement_over_ip_median": float(np.median(j_ip - j_star))}
    for name, scfg in solvers.items():

      @jax.jit
      def solve(e, scfg=scfg):
        r = mpc.solve(model, enkf.FilterState(e, prior), scfg, mp, key)
        return r.control_weights, r.command

      v, u = (np.asarray(x, np.float64) for x in jax.vmap(solve)(jnp.asarray(ens)))
      missed = (j(v) - j_star) / room
      du = np.abs(u - u_star).max(axis=1)
      res[name] = {
        "missed_fraction_median": float(np.median(missed)),
        "missed_fraction_p90": float(np.quantile(missed, 0.9)),
        "missed_fraction_max": float(np.max(missed)),
        "frac_missed_le_1e-3": float(np.mean(missed <= 1e-3)),
        "command_gap_rad_median": float(np.median(du)),
        "command_gap_rad_p90": float(np.quantile(du, 0.9)),
        "command_gap_rad_max": float(np.max(du)),
        "command_mean_rad": float(np.mean(u)),
      }
      print(
        f"{row:18s} {name:34s} missed of the improvement: median {np.median(missed):.2e}, "
        f"p90 {np.quantile(missed, 0.9):.2e}; command gap median {np.median(du):.2e} rad, "
        f"p90 {np.quantile(du, 0.9):.2e}; mean command {np.mean(u):+.4f} "
        f"(exact {np.mean(u_star):+.4f})",
        flush=True,
      )
    res["exact_command_mean_rad"] = float(np.mean(u_star))
    out["rows"][row] = res
  out["wall_s"] = time.perf_counter() - t0
  path = result_path(args.out, "mpc_optimality.json")
  with open(path, "w") as fh:
    json.dump(out, fh, indent=1)
    fh.write("\n")
  print(f"-> {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
