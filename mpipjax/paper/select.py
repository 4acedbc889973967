"""Choose MPIP's cost weights on training walkers, never on the evaluation's.

Each setting of a grid over ``[mpc.cost.weights]`` (e.g. the control-Mahalanobis and
control-change weights) walks its own copy of ``[yardstick]``'s training walkers (their own
seed, the same starts for every setting) in one closed-loop run: the MPIP controller's numbers
are state (``controllers.with_mpc_params``), so the grid is one program. Each setting's change of
the row's measure against the quasi-passive curve on the same walkers is reported per walker
(mean and t interval over walkers, %), with its falls; the setting to put in the config is the
best admissible one (no more falls than quasi-passive).

    python experiments/select_mpc.py --config configs/table1_sim.toml --row mpip_knee \\
        --grid control_mahalanobis=0,0.1,1 --grid control_change=0.1
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import config as config_lib
from mpipjax.biomech import stats
from mpipjax.eval import best_curve, closed_loop, store
from mpipjax.paper import table1

# The [mpc.cost.weights] an MPIP row takes from the config (``table1.mpc_setup``).
TUNABLE = ("control_change", "control_mahalanobis")
# The measure (``best_curve.walker_measures``) each MPIP row's cost acts on.
ROW_MEASURES = {
  "mpip_knee": "knee",
  "mpip_muscle": "muscle",
  "mpip_intact_knee": "intact_knee",
  "mpip_medial_knee": "medial_knee",
  "mpip_knee_increase": "knee",
}


def settings(grid: Mapping[str, Sequence[float]]) -> list[dict[str, float]]:
  """Every combination of the grid's values, as ``{weight name: value}`` dicts.

  Raises:
    ValueError: on a name that is not a field of ``[mpc.cost.weights]`` or an empty list.
  """
  # the row's own term stays at weight 1 (``table1.mpc_setup``): the others are what a row tunes
  fields = set(TUNABLE)
  for k, v in grid.items():
    if k not in fields:
      raise ValueError(
        f"grid: {k!r} is not a weight an MPIP row takes from [mpc.cost.weights]; valid: "
        f"{sorted(fields)}"
      )
    if not len(v):
      raise ValueError(f"grid: {k!r} has no values")
  keys = list(grid)
  return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def _with_weights(cfg: config_lib.Config, weights: Mapping[str, float]) -> config_lib.Config:
  w = dataclasses.replace(cfg.mpc.cost.weights, **{k: float(v) for k, v in weights.items()})
  return dataclasses.replace(
    cfg, mpc=dataclasses.replace(cfg.mpc, cost=dataclasses.replace(cfg.mpc.cost, weights=w))
  )


def select(cfg: config_lib.Config, model, row: str, grid: Mapping[str, Sequence[float]]) -> dict:
  """Walk every setting of ``grid`` for MPIP row ``row`` on the training walkers (see the
  module docstring); a JSON-able dict with one entry per setting and the best one."""
  if row not in ROW_MEASURES:
    raise ValueError(f"row: expected one of {list(ROW_MEASURES)}, got {row!r}")
  combos = settings(grid)
  measure = ROW_MEASURES[row]
  # the row's MPC builds on this model (its channel among the IP's) before anything walks
  params = [table1.mpc_setup(model, _with_weights(cfg, c), row)[1] for c in combos]
  training = best_curve.TrainingWalkers(cfg)
  n = len(training.walkers.states)
  qp = training.measure(
    best_curve.curve(best_curve.quasi_passive_shape(cfg.demos.quasi_passive), training.bounds)[None]
  )
  ref = qp[measure]["stride"][0]
  ref_falls = int(qp["fell"][0].sum())
  stacked = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), n, axis=0), *params)
  rate = 1.0 / (training.walkers.control_dt * cfg.eval.prosthesis_every)
  ctrl = table1.build_controllers(
    model, cfg, rate, float(training.walkers.tm.sensors.total_weight), names=[row]
  )[row]
  tiled = closed_loop.tile_walkers(training.walkers, len(combos))
  run = closed_loop.run(row, ctrl, tiled, training.cl, model=model, mpc_params=stacked)
  m = best_curve.walker_measures(run, training.knee)
  vals = m[measure]["stride"].reshape(len(combos), n)
  fell = np.asarray(run.fell, bool).reshape(len(combos), n)
  out: list[dict] = []
  for c, v, f in zip(combos, vals, fell):
    ok = np.isfinite(v) & np.isfinite(ref)
    pct = 100.0 * (v[ok] / ref[ok] - 1.0)
    ci = stats.mean_ci(pct) if len(pct) > 1 else None
    out.append(
      dict(
        weights=c,
        percent=float(np.mean(pct)) if len(pct) else float("nan"),
        ci=[ci.ci_low, ci.ci_high] if ci else None,
        walkers=int(ok.sum()),
        falls=int(f.sum()),
        admissible=bool(f.sum() <= ref_falls),
      )
    )
  sign = -1.0 if row == "mpip_knee_increase" else 1.0  # the increase row wants a rise
  admissible = [r for r in out if r["admissible"] and np.isfinite(r["percent"])]
  best = min(admissible, key=lambda r: sign * float(r["percent"])) if admissible else None
  return dict(
    row=row,
    measure=measure,
    per="stride",
    training=dict(
      walkers=cfg.yardstick.walkers, duration=cfg.yardstick.duration, seed=cfg.yardstick.seed
    ),
    reference_falls=ref_falls,
    settings=out,
    best=best,
  )


def _grid(items: Sequence[str]) -> dict[str, list[float]]:
  grid = {}
  for item in items:
    key, sep, values = item.partition("=")
    if not sep:
      raise ValueError(f"--grid: expected NAME=V1,V2,..., got {item!r}")
    try:
      grid[key.strip()] = [float(v) for v in values.split(",") if v.strip()]
    except ValueError as e:
      raise ValueError(f"--grid: {item!r}: values must be numbers") from e
  return grid


def main(argv=None) -> int:
  import argparse

  ap = argparse.ArgumentParser(prog="select_mpc", description=__doc__.split("\n\n")[0])
  ap.add_argument("-c", "--config", default=None)
  ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
  ap.add_argument("--row", default="mpip_knee", choices=sorted(ROW_MEASURES))
  ap.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2")
  ap.add_argument("--out", default=None, help="JSON (default <run_dir>/select_<row>.json)")
  ap.add_argument(
    "--ip",
    default=None,
    help="an IP part file (ip.npz) to use as is, whatever config it was made with (default: "
    "<run_dir>/parts/ip.npz, which must be this config's)",
  )
  a = ap.parse_args(argv)
  jax.config.update("jax_enable_x64", True)
  try:
    cfg = table1.load_config(a.config, a.set)
    grid = _grid(a.grid) or {"control_mahalanobis": [0.0, 0.1, 1.0]}
    if a.ip:
      model, _ = store.load_ip(a.ip, store.stored_fingerprint(a.ip))
    else:
      path = os.path.join(cfg.run_dir, "parts", "ip.npz")
      model, _ = store.load_ip(path, store.ip_fingerprint(cfg))
    res = select(cfg, model, a.row, grid)
  except (ValueError, FileNotFoundError) as e:
    print(f"select_mpc: error: {e} (run 'mpipjax reproduce' first for the IP)", file=sys.stderr)
    return 2
  out = a.out or os.path.join(cfg.run_dir, f"select_{a.row}.json")
  with open(out, "w") as f:
    json.dump(res, f, indent=1)
  for r in res["settings"]:
    ci = "" if r["ci"] is None else f" [{r['ci'][0]:+.2f}, {r['ci'][1]:+.2f}]"
    print(f"{r['weights']}: {r['percent']:+.2f}%{ci} vs quasi-passive, falls {r['falls']}")
  print(f"best: {res['best']} -> {out}")
  return 0
