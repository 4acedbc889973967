"""How many strides does the walker take to answer the control? From a Table 1 run's training
strides (``<run_dir>/demos.npz``) and IP (``parts/ip.npz``): each stride's prosthetic knee contact
impulse and six-group muscle impulse regressed on the first principal control-weight score of
the same stride and of the ``--lags`` strides before it (strides in walker order; a walker's
first strides see the previous walker's last, a small contamination). A per-stride IP sees only
lag 0; the sum over lags is what a sustained change of the curve does.

    python experiments/control_lag.py --config configs/table1_sim.toml
"""

import argparse
import json
import os

import jax
import numpy as np

from mpipjax.data import Demonstrations
from mpipjax.eval import store
from mpipjax.paper import table1


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("-c", "--config", default="configs/table1_sim.toml")
  ap.add_argument("--lags", type=int, default=3)
  ap.add_argument("--out", default="experiments/results/control_lag.json")
  a = ap.parse_args(argv)
  jax.config.update("jax_enable_x64", True)
  cfg = table1.load_config(a.config)
  parts = os.path.join(cfg.run_dir, "parts", "ip.npz")
  model, _ = store.load_ip(parts, store.stored_fingerprint(parts))
  demos = Demonstrations.load_npz(os.path.join(cfg.run_dir, "demos.npz"))
  names = demos.schema.names
  iu = model.layout.weight_indices([model.layout.index("prosthesis_offset")])
  cov = np.asarray(model.weight_cov, np.float64)[np.ix_(iu, iu)]
  vals, vecs = np.linalg.eigh(cov)
  w = np.asarray(model.demo_weights, np.float64)[:, iu]
  score = (w - w.mean(0)) @ vecs[:, -1]  # the first principal direction (unit weight vector)
  dt = 1.0 / demos.sample_rate
  knee = names.index("knee_contact_vertical_r")
  groups = [i for i, n in enumerate(names) if n.startswith("group_") and n.endswith("_r")]
  loads = {
    "knee_contact_impulse_r": np.array(
      [np.clip(t[:, knee], 0, None).sum() * dt for t in demos.trajectories]
    ),
    "muscle_impulse_r": np.array([t[:, groups].sum() * dt for t in demos.trajectories]),
  }
  k = a.lags
  out = dict(run_dir=cfg.run_dir, strides=len(score), lags=k, coefficients={})
  for name, y in loads.items():
    x = np.stack([np.ones(len(y) - k)] + [score[k - j : len(y) - j] for j in range(k + 1)], 1)
    b = np.linalg.lstsq(x, y[k:], rcond=None)[0][1:]
    out["coefficients"][name] = dict(
      by_lag=[float(v) for v in b], sum=float(b.sum()), sum_over_lag0=float(b.sum() / b[0])
    )
    print(
      f"{name}: per unit score, lag 0..{k}: {np.round(b, 1)}; sum {b.sum():.1f} "
      f"({b.sum() / b[0]:.2f}x lag 0)"
    )
  with open(a.out, "w") as f:
    json.dump(out, f, indent=1)
  print(f"-> {a.out}")


if __name__ == "__main__":
  main()
