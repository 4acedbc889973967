"""How the training prosthesis's excitation spreads the IP's control-weight variance (issue #20).

Walks the committed amputee walker with each excitation of the training prosthesis
(``[demos] excitation``: ``"offset"``, the paper's per-stride random offset, and ``"shape"``, a
random push-off shape per stride at the ``config.ShapeExcitation`` defaults), fits the IP of
``configs/table1_sim.toml`` (its channels and fit) on each, and reports the clean strides, the
walkers that fell, and the principal-direction variance fractions of the control weights
(``sim.demos.control_variance_fractions``). CPU, MuJoCo engine, a few minutes on 2 cores.

    python experiments/excitation_variance.py [--walkers 16] [--duration 30] [--out PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from mpipjax import config, primitives  # noqa: E402
from mpipjax import data as data_lib  # noqa: E402
from mpipjax.sim import demos as walks  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def measure(
  excitation: str, walkers: int, duration: float, seed: int, threads: int | None, demos_dir: str
) -> dict:
  """One excitation's walk: strides, falls, and the fitted IP's control-weight spectrum (the
  demonstrations and their sidecar go to `demos_dir`)."""
  cfg = config.load(os.path.join(ROOT, "configs", "table1_sim.toml"))
  sim = walks.SimulateConfig(
    params=cfg.walker.params,
    walkers=walkers,
    duration=duration,
    quasi_passive=cfg.demos.quasi_passive,
    random_offset=cfg.demos.random_offset,
    excitation=excitation,
    shape=cfg.demos.shape,
    seed=seed,
    threads=threads,
    world=cfg.world,
    out=os.path.join(demos_dir, f"demos_{excitation}.npz"),
  )
  t0 = time.time()
  demos = walks.simulate(sim)
  wall = time.time() - t0
  with open(os.path.join(demos_dir, f"demos_{excitation}.json")) as f:
    time_alive = json.load(f)["time_alive"]
  model = primitives.fit(data_lib.select_channels(demos, cfg.ip.channels), cfg.ip.fit)
  spectrum = walks.control_variance_fractions(model)
  return dict(
    excitation=walks.excitation_summary(sim, cfg.world.offset_bounds),
    strides=len(demos),
    falls=int(np.sum(np.asarray(time_alive) < duration)),
    time_alive=np.round(time_alive, 2).tolist(),
    top_fraction=spectrum["fractions"][0],
    fractions=[round(f, 4) for f in spectrum["fractions"]],
    uniform_shift=round(spectrum["uniform_shift"], 4),
    wall_s=round(wall, 1),
  )


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--walkers", type=int, default=16)
  ap.add_argument("--duration", type=float, default=30.0)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--threads", type=int, default=None)
  ap.add_argument("--demos-dir", default=None, help="keep the demonstrations here (default: none)")
  ap.add_argument(
    "--out", default=os.path.join(ROOT, "experiments", "results", "excitation_variance.json")
  )
  args = ap.parse_args()
  out = dict(
    walkers=args.walkers,
    duration=args.duration,
    seed=args.seed,
    walker="amputee",
    basis=dataclasses.asdict(config.load(os.path.join(ROOT, "configs", "table1_sim.toml")).ip.fit)[
      "basis"
    ],
  )
  with tempfile.TemporaryDirectory() as tmp:
    where = args.demos_dir or tmp
    os.makedirs(where, exist_ok=True)
    out["results"] = {
      e: measure(e, args.walkers, args.duration, args.seed, args.threads, where)
      for e in ("offset", "shape")
    }
  for e, r in out["results"].items():
    print(
      f"{e:6s} strides {r['strides']:4d}  falls {r['falls']:2d}/{args.walkers}  "
      f"top {r['top_fraction']:.3f}  uniform shift {r['uniform_shift']:.3f}  "
      f"fractions {r['fractions'][:5]}"
    )
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(out, f, indent=1)
    f.write("\n")


if __name__ == "__main__":
  main()
