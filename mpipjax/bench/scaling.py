"""Scaling over devices: MPIP closed-loop controller throughput and sweep settings per second.

For 1, 2, 4 (, 8) devices of one host, the batch is split with ``jax.sharding``
(``mpipjax.parallel.sharded_vmap``) and measured:

* MPIP strides/s: walkers' MPIP controllers (filter update + MPC every tick) replaying a
  recorded walk for `ticks` control ticks (the controller side of the closed loop; one stride =
  `ticks_per_stride` ticks);
* sweep settings/s: ``mpipjax.paper.sweep.evaluate_group`` over a batch of traced settings.

Every sharded result is checked against the one-device result. Scaling efficiency =
rate(k) / (k rate(1)). On a GPU host the devices are the GPUs; on CPU, host devices can be
forced (they share the same cores, so efficiency there only shows the mechanism works):

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python experiments/bench_scaling.py
    XLA_FLAGS=--xla_force_host_platform_device_count=4 mpipjax bench scaling   # the same

Writes experiments/results/bench_scaling_<backend>_<n>dev.json (under the current directory) or
--out.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import config as config_lib
from mpipjax import controllers, enkf, mpc, parallel, synthetic, xla_flags
from mpipjax.basis import BasisConfig
from mpipjax.bench import result_path
from mpipjax.costs import CostConfig
from mpipjax.paper import sweep
from mpipjax.primitives import FitConfig, fit


def _driver():
  try:
    return subprocess.run(
      ["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
      capture_output=True,
      text=True,
      timeout=20,
    ).stdout.strip()
  except (OSError, subprocess.SubprocessError):
    return ""


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench scaling",
    description=__doc__,
    formatter_class=argparse.RawTextHelpFormatter,
  )
  ap.add_argument("--walkers", type=int, default=256, help="MPIP controllers in the batch")
  ap.add_argument("--ticks", type=int, default=100)
  ap.add_argument("--ticks-per-stride", type=float, default=50.0)
  ap.add_argument("--settings", type=int, default=64, help="traced sweep settings")
  ap.add_argument("--out", default=None)
  return ap


def main(argv=None):
  args = parser().parse_args(argv)
  xla_flags.configure()  # before JAX starts: the MJX engine's CPU scheduler flag

  devices = jax.devices()
  counts = [k for k in (1, 2, 4, 8) if k <= len(devices)]
  model = fit(synthetic.cyclic_demos(30, seed=0), FitConfig(basis=BasisConfig("vonmises", 10)))
  cost = CostConfig(
    knee_channels=("knee_force",),
    muscle_channels=("muscle_force",),
    prosthesis_ankle=None,
    control=("ankle_offset",),
  )
  mcfg = mpc.MPCConfig(cost=cost, n_candidates=8, iterations=50)
  ctrl = controllers.mpip(
    model,
    mcfg,
    None,
    enkf.FilterConfig(update="sqrt"),
    None,
    controllers.ControllerConfig(control_rate=50.0),
  )
  obs, _ = synthetic.stream(3, seed=3)
  obs = np.where([g == "observed" for g in model.layout.groups], obs, np.nan)
  seq = jnp.asarray(obs[: 2 * args.ticks : 2], jnp.float32)
  mask = jnp.isfinite(seq)

  def walker(key):
    def body(state, inp):
      state, cmd, _ = ctrl.step(state, *inp)
      return state, cmd[0]

    return jax.lax.scan(body, ctrl.init(key), (seq, mask))[1]

  keys = jax.random.split(jax.random.PRNGKey(0), args.walkers)
  cfg = config_lib.load(
    None,
    [
      "sweep.n_basis=[8]",
      "sweep.control_every=[1]",
      f"sweep.noise_scale={list(np.linspace(0.5, 4.0, args.settings).round(4))}",
      "sweep.signal_horizon=[0.2]",
      "filter.initial_phase_std=0.05",
      "mpc.n_candidates=4",
      "mpc.iterations=20",
      "demos.n_demos=40",
    ],
  )
  demos = sweep._load_demos(cfg)
  group, traced = sweep.shape_groups(cfg)[0], sweep.traced_grid(cfg)

  res = dict(
    backend=jax.default_backend(),
    device=str(devices[0].device_kind),
    n_devices=len(devices),
    driver=_driver(),
    jax=jax.__version__,
    walkers=args.walkers,
    ticks=args.ticks,
    settings=len(traced),
    rows=[],
  )
  ref_cmd = ref_sweep = None
  for k in counts:
    mesh = parallel.batch_mesh(devices[:k])
    run = parallel.sharded_vmap(walker, mesh)
    jax.block_until_ready(run(keys))
    t0 = time.perf_counter()
    cmds = np.asarray(jax.block_until_ready(run(keys)))
    t_mpip = time.perf_counter() - t0
    sweep.evaluate_group(cfg, demos, group, traced, mesh)  # compile
    t0 = time.perf_counter()
    sw, _ = sweep.evaluate_group(cfg, demos, group, traced, mesh)
    t_sweep = time.perf_counter() - t0
    if ref_cmd is None:
      ref_cmd, ref_sweep = cmds, sw
    row = dict(
      devices=k,
      mpip_strides_per_s=args.walkers * args.ticks / args.ticks_per_stride / t_mpip,
      mpip_ticks_per_s=args.walkers * args.ticks / t_mpip,
      sweep_settings_per_s=len(traced) / t_sweep,
      max_abs_diff_commands=float(np.max(np.abs(cmds - ref_cmd))),
      max_abs_diff_sweep=float(np.nanmax(np.abs(sw - ref_sweep))),
    )
    res["rows"].append(row)
  base = res["rows"][0]
  print(
    f"{res['backend']} ({res['device']}, {res['driver']}); {args.walkers} MPIP walkers x "
    f"{args.ticks} ticks; {len(traced)} sweep settings"
  )
  print(" devices | MPIP strides/s  eff. | sweep settings/s  eff. | max |diff| vs 1 device")
  for r in res["rows"]:
    k = r["devices"]
    r["mpip_efficiency"] = r["mpip_strides_per_s"] / (k * base["mpip_strides_per_s"])
    r["sweep_efficiency"] = r["sweep_settings_per_s"] / (k * base["sweep_settings_per_s"])
    print(
      f" {k:7d} | {r['mpip_strides_per_s']:14.1f} {r['mpip_efficiency']:5.2f} | "
      f"{r['sweep_settings_per_s']:16.2f} {r['sweep_efficiency']:5.2f} | "
      f"{r['max_abs_diff_commands']:.2e} / {r['max_abs_diff_sweep']:.2e}"
    )
  out = result_path(args.out, f"bench_scaling_{res['backend']}_{len(devices)}dev.json")
  with open(out, "w") as f:
    json.dump(res, f, indent=1)
  print("wrote", out)
