"""What makes up the knee contact-force peak of the simulated walker, per side.

The knee contact force (``sensors.py``) is the intersegmental reaction plus the compressive
forces of the muscles crossing the knee. This script takes each training stride's peak and
lists its terms at that instant, in body weights: the reaction, and the tension of each
knee-crossing muscle (its component along the shank, which the contact force adds, is smaller). Body weight is the stride-mean total vertical GRF. It also gives where in the
stride the peak falls, counted from the prosthetic heel strike. This tells whether a high peak
comes from the load the leg carries or from co-contraction.

    python experiments/knee_load_breakdown.py [--demos experiments/results/table1_sim/demos.npz]

Writes ``experiments/results/knee_load_breakdown.json``.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from mpipjax.data import Demonstrations

KNEE_MUSCLES = ("hamstrings", "bifemsh", "rectfem", "vasti", "gastroc")
HERE = os.path.dirname(os.path.abspath(__file__))


def breakdown(demos: Demonstrations) -> dict:
  names = list(demos.schema.names)
  col = names.index
  for c in ("grf_z_r", "grf_z_l"):
    if c not in names:
      raise ValueError(f"demos: needs channel {c!r} (simulated demonstrations); got {names}")
  weight = float(
    np.mean([np.mean(a[:, col("grf_z_r")] + a[:, col("grf_z_l")]) for a in demos.trajectories])
  )
  out = {"strides": len(demos), "body_weight_n": weight, "sides": {}}
  for side, label in (("r", "prosthetic"), ("l", "intact")):
    muscles = [m for m in KNEE_MUSCLES if f"force_{m}_{side}" in names]
    rows = []
    for a in demos.trajectories:
      contact = a[:, col(f"knee_contact_vertical_{side}")]
      t = int(np.argmax(contact))
      rows.append(
        [
          contact[t],
          a[t, col(f"knee_reaction_vertical_{side}")],
          100.0 * t / len(a),
          a[:, col(f"knee_reaction_vertical_{side}")].max(),
        ]
        + [a[t, col(f"force_{m}_{side}")] for m in muscles]
      )
    r = np.asarray(rows)
    out["sides"][side] = {
      "leg": label,
      "contact_peak_bw": float(r[:, 0].mean() / weight),
      "contact_peak_bw_sd": float(r[:, 0].std() / weight),
      "peak_at_percent_of_prosthetic_stride": float(r[:, 2].mean()),
      "reaction_at_contact_peak_bw": float(r[:, 1].mean() / weight),
      "reaction_peak_bw": float(r[:, 3].mean() / weight),
      "muscle_force_at_contact_peak_bw": {
        m: float(r[:, 4 + j].mean() / weight) for j, m in enumerate(muscles)
      },
    }
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument(
    "--demos",
    default=os.path.join(HERE, "results", "table1_sim", "demos.npz"),
    help="simulated training strides (mpipjax simulate / reproduce writes them)",
  )
  ap.add_argument("--out", default=os.path.join(HERE, "results", "knee_load_breakdown.json"))
  args = ap.parse_args(argv)
  res = breakdown(Demonstrations.load_npz(args.demos))
  res["demos"] = os.path.relpath(args.demos)
  print(f"{res['strides']} strides, body weight {res['body_weight_n']:.0f} N")
  for s in res["sides"].values():
    muscles = ", ".join(f"{m} {v:.2f}" for m, v in s["muscle_force_at_contact_peak_bw"].items())
    print(
      f"{s['leg']:>10} knee: contact peak {s['contact_peak_bw']:.2f} BW at "
      f"{s['peak_at_percent_of_prosthetic_stride']:.0f}% of the prosthetic stride; there the reaction "
      f"is {s['reaction_at_contact_peak_bw']:.2f} BW and the muscle tensions ({muscles}) BW; reaction peak "
      f"{s['reaction_peak_bw']:.2f} BW"
    )
  with open(args.out, "w") as f:
    json.dump(res, f, indent=1)
  print("wrote", args.out)


if __name__ == "__main__":
  main()
