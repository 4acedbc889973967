"""Does the IP know what the control does? Predicted vs causal effect of the prosthesis offset.

MPIP can only lower a load if the learned model predicts how the load responds to the control.
This compares, per latent channel, the stride impulse's sensitivity to a uniform offset shift:

* predicted: the IP's Gaussian conditional `E[w_x | w_u = mu_u + delta]` (the MPC's model), from
  the prior (no observation), as d(impulse)/d(offset) by central differences in `delta`;
* across training strides: the regression slope of each stride's impulse on its mean offset
  (what the demonstrations show, confounded by everything else that varies between strides);
* causal: closed-loop walks with constant offsets `-a, 0, +a` on the same walkers (the walker
  reacts through its reflexes), slope of the mean stride impulse on the offset.

    python experiments/diagnose_control_effect.py --demos experiments/results/table1_sim/demos.npz

Writes experiments/results/diagnose_control_effect.json.
"""

from __future__ import annotations

import argparse
import json
import os

import jax.numpy as jnp
import numpy as np

from mpipjax import controllers, mpc
from mpipjax.basis import BasisConfig
from mpipjax.data import Demonstrations, select_channels
from mpipjax.eval import closed_loop
from mpipjax.eval import results as results_lib
from mpipjax.paper import table1
from mpipjax.primitives import FitConfig, fit


def predicted_sensitivity(model, channels, delta=0.01, grid=400):
  """d(∫ channel over a stride, N·s)/d(offset, rad) under the prior conditional."""
  ctrl = model.layout.index("prosthesis_offset")
  iu = model.layout.weight_indices((ctrl,))
  offset, gain = mpc.predictive_map(model.weight_mean, model.weight_cov, iu, "conditional")
  mu_u = model.weight_mean[iu]
  phases = jnp.linspace(0, 1, grid)
  # a uniform offset shift: weights such that Phi^T v shifts by delta everywhere (least squares)
  feats = np.asarray(model.basis(phases))
  ones = np.linalg.lstsq(feats, np.ones(grid), rcond=None)[0]
  stride_s = 1.0 / (float(model.phase_velocity_mean) * model.layout.sample_rate)
  out = {}
  for c in channels:
    j = model.layout.index(c)
    vals = []
    for s in (-delta, delta):
      w = offset + gain @ (mu_u + s * jnp.asarray(ones, mu_u.dtype))
      y = model.trajectory(w, phases)[:, j]
      vals.append(float(jnp.mean(jnp.maximum(y, 0.0))) * stride_s)
    out[c] = (vals[1] - vals[0]) / (2 * delta)
  return out


def demo_slopes(demos, channels):
  names = demos.schema.names
  off = np.array([a[:, names.index("prosthesis_offset")].mean() for a in demos.trajectories])
  out = {}
  for c in channels:
    imp = np.array(
      [np.maximum(a[:, names.index(c)], 0).sum() / demos.sample_rate for a in demos.trajectories]
    )
    out[c] = float(np.polyfit(off, imp, 1)[0])
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--demos", required=True)
  ap.add_argument("--amplitude", type=float, default=0.05, help="constant offsets -a, 0, +a (rad)")
  ap.add_argument("--walkers", type=int, default=8)
  ap.add_argument("--duration", type=float, default=20.0)
  ap.add_argument("--out", default="experiments/results/diagnose_control_effect.json")
  args = ap.parse_args(argv)
  channels = (
    "knee_contact_vertical_r",
    "knee_contact_vertical_l",
    "knee_reaction_vertical_r",
    "knee_reaction_vertical_l",
    "muscle_groups_r",
  )
  chans = table1.DEFAULT_CHANNELS[:-1] + (
    "knee_reaction_vertical_r",
    "knee_reaction_vertical_l",
    "prosthesis_offset",
  )
  demos = select_channels(Demonstrations.load_npz(args.demos), chans)
  model = fit(demos, FitConfig(basis=BasisConfig("vonmises", 10)))
  pred = predicted_sensitivity(model, channels)
  across = demo_slopes(demos, channels)
  cfg = closed_loop.ClosedLoopConfig(walkers=args.walkers, duration=args.duration)
  walkers = closed_loop.make_walkers(cfg)
  causal_pts = {c: [] for c in channels}
  offsets = (-args.amplitude, 0.0, args.amplitude)
  for a in offsets:
    r = closed_loop.run(
      f"offset {a:+.3f}",
      controllers.passive(model.layout, a, model=None),
      walkers,
      cfg,
      model=model,
    )
    names, values = results_lib.derived_values(r)
    valid = np.asarray(r.strides.valid)
    for c in channels:
      imp = results_lib.stride_integral(values, names, c, r.strides, r.dt)
      causal_pts[c].append(float(imp[valid].mean()))
  causal = {c: float(np.polyfit(offsets, causal_pts[c], 1)[0]) for c in channels}
  print(
    f"{'channel':28s} {'IP predicted':>14s} {'across demos':>14s} {'causal (walks)':>15s}"
    "   [N·s per rad]"
  )
  for c in channels:
    print(f"{c:28s} {pred[c]:14.0f} {across[c]:14.0f} {causal[c]:15.0f}")
  os.makedirs(os.path.dirname(args.out), exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(
      dict(
        predicted=pred,
        across_demos=across,
        causal=causal,
        causal_points={c: dict(zip(map(str, offsets), v)) for c, v in causal_pts.items()},
        strides=len(demos),
        config=vars(args),
      ),
      f,
      indent=1,
    )
  print("wrote", args.out)


if __name__ == "__main__":
  main()
