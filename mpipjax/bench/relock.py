"""Lock and re-lock of the frozen NumPy runtime: starts anywhere in the stride, bad stretches
(stuck sensors, values at the sensor gate's edge, dt stalls and glitches, time gaps, outages;
each with and without ``observe_command``), garbage fuzz, and the ticks/s the lock monitor costs.

A case passes when the phase error is below 0.02 cycles from at most 2 strides after the stretch
ends (or after the start) to the end of the run (4 strides after it), the filter reports itself
locked at the end, and every command while it reported itself unlocked is the safe command. The
walk is the synthetic one (``mpipjax.synthetic.stream``, 100 samples per stride, one tick per
sample); during a stretch the person keeps walking.

Exports: "device" (configs/device.toml's basis, filter and MPC on 20 synthetic strides) and
"table1" (the 14-channel Table-1-sized model of ``mpipjax.bench.runtime``, E = 40, with Table
1's MPC: FISTA 8 x 5, knee reduction, control change 0.1, control Mahalanobis 0.3;
``initial_phase_std = 0.25`` as Table 1). Fuzz: random NaN, inf, huge, denormal,
out-of-range and missing values and dt (NumPy generator, seeded), ``--fuzz-ticks`` per scenario.

    mpipjax bench relock                      # full size (about 10 minutes on one core)
    python experiments/bench_relock.py --quick
Writes experiments/results/bench_relock.json (under the current directory) or --out.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mpipjax import bench

LENGTH = 100  # samples (ticks) per stride of the synthetic walk
TOLERANCE = 0.02  # cycles
WITHIN_STRIDES = 2
STARTS = tuple(np.round(np.arange(20) / 20, 3))
# the base channel of each extra channel of bench.runtime's Table-1-sized model
_EXTRA_SOURCES = (0, 1, 2, 2, 2, 3, 4)
STRETCHES = ("stuck", "gate_edge", "dt_stall", "dt_glitch", "time_gap", "outage")


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench relock",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  ap.add_argument("--exports", default="device,table1")
  ap.add_argument("--stretch-ticks", type=int, default=5000, help="stuck, glitch, outage length")
  ap.add_argument("--stretch-starts", type=int, default=3, help="phases each stretch starts at")
  ap.add_argument("--fuzz-ticks", type=int, default=10000)
  ap.add_argument("--timing-ticks", type=int, default=2000)
  ap.add_argument("--quick", action="store_true", help="short stretches, 1000 fuzz ticks")
  ap.add_argument("--out", default=None, help="default experiments/results/bench_relock.json")
  return ap


def make_export(name: str, observe_command: bool = False, relock: bool = True):
  """The frozen controller of export `name` (see the module docstring)."""
  import jax

  from mpipjax import enkf, mpc, synthetic
  from mpipjax.basis import BasisConfig
  from mpipjax.bench import _runtime
  from mpipjax.export import freeze
  from mpipjax.primitives import FitConfig, fit

  with jax.enable_x64(True):
    weights = {"knee_force_reduction": 1.0, "control_change": 0.1}
    if name == "device":
      model = fit(synthetic.cyclic_demos(20, seed=0), FitConfig(basis=BasisConfig("vonmises", 10)))
      cfg = mpc.MPCConfig(n_candidates=8, iterations=40)
    else:  # Table 1's MPC: its knee row's solver and weights (bench.runtime's "table1")
      model = _runtime.make_model("table1")
      k, iters, optimizer, table1_weights = _runtime.SETTINGS["table1"]
      weights = table1_weights or weights
      cfg = mpc.MPCConfig(n_candidates=k, iterations=iters, optimizer=optimizer)
    fp = enkf.default_params(model, phase_process_noise=0.0, initial_phase_std=0.25)
    return freeze(
      model,
      enkf.FilterConfig(update="sqrt"),
      fp,
      cfg,
      mpc.default_params(model, cfg, weights),
      observe_command=observe_command,
      relock=relock,
    )


def walk(n_channels: int, n_ticks: int, start: float, seed: int = 3):
  """`(sensors (T, D), true phase (T,))` of the synthetic walk from phase `start`."""
  from mpipjax import synthetic

  half = LENGTH // 2
  raw, raw_phase = synthetic.stream(n_ticks // LENGTH + 3, seed=seed, length=LENGTH)
  k = int(round(start * (LENGTH - 1))) + LENGTH - 1  # a stride in (the stream's period: L - 1)
  obs, phase = raw[k : k + n_ticks], raw_phase[k : k + n_ticks]
  if n_channels > obs.shape[1]:  # the Table-1-sized model's extra channels: as its demos,
    full = np.full((len(obs), n_channels), np.nan)  # 0.9 x a base channel half a stride back
    full[:, : obs.shape[1]] = obs
    for j in range(obs.shape[1], n_channels):
      full[:, j] = 0.9 * raw[k - half : k - half + n_ticks, _EXTRA_SOURCES[j - obs.shape[1]]]
    obs = full
  return obs, phase


def _phase_error(a, b):
  return np.abs((np.asarray(a) - np.asarray(b) + 0.5) % 1.0 - 0.5)


def run_case(ctl, kind: str, start: float, stretch_ticks: int) -> dict:
  """One case: lock from `start` (kind "start"), or lock, a bad stretch of `kind`, recovery."""
  rng = np.random.default_rng(int(1000 * start) + 17)
  lead = 0 if kind == "start" else 3 * LENGTH
  length = {"dt_stall": 100, "time_gap": 1, "gate_edge": min(stretch_ticks, 1000)}.get(
    kind, 0 if kind == "start" else stretch_ticks
  )
  tail = 2 * WITHIN_STRIDES * LENGTH
  n = lead + length + tail
  gap = 0
  if kind == "time_gap":  # the walk goes on for 37.3 strides while the controller sleeps
    gap = int(37.3 * LENGTH)
  obs, phase = walk(ctl.n_channels, n + gap, start)
  if gap:
    keep = np.r_[np.arange(lead + 1), np.arange(lead + 1 + gap, n + gap)]
    obs, phase = obs[keep], phase[keep]
  sensors = obs[:, ctl.observed_index].copy()
  end = lead + length
  ctl.reset()
  ctl.reset_counters()
  err = np.zeros(n)
  locked = np.zeros(n, bool)
  safe_ok = True
  finite_ok = True
  span = ctl.sensor_hi - ctl.sensor_lo
  edge = np.where(np.isfinite(span), ctl.sensor_hi - 1e-6 * np.abs(span), 1e300)
  for t in range(n):
    y, mask, dt = sensors[t], None, None
    if lead <= t < end:
      if kind == "stuck":
        y = sensors[lead]
      elif kind == "gate_edge":
        y = edge[ctl.observed_index]
      elif kind == "dt_stall":
        dt = 0.0
      elif kind == "dt_glitch":
        dt = float(rng.choice([0.0, 0.3, 3.0, 40.0, -1.0, np.nan, 1e6, 1.0]))
      elif kind == "time_gap":
        dt = float(gap + 1)
      elif kind == "outage":
        mask = np.zeros(len(y), bool)
    command = ctl.step(y, mask, dt)
    d = ctl.diagnostics()
    locked[t] = d["locked"]
    if not d["locked"] and not np.array_equal(command, ctl.safe_command):
      safe_ok = False
    if not (np.all(np.isfinite(command)) and np.all(command >= ctl.command_lo)):
      finite_ok = False
    if not np.all(command <= ctl.command_hi):
      finite_ok = False
    err[t] = _phase_error(ctl.phase, phase[t])
    # time gaps count as unlocked whatever the monitor says: the true phase jumped
  bad = np.flatnonzero(err[end:] >= TOLERANCE)
  relock_ticks = int(bad[-1] + 1) if bad.size else 0
  return {
    "kind": kind,
    "start": float(start),
    "stretch_ticks": int(length),
    "relock_ticks": relock_ticks,
    "relocked": bool(relock_ticks <= WITHIN_STRIDES * LENGTH and locked[-1]),
    "final_phase_error": float(err[-1]),
    "unlocked_ticks": int((~locked).sum()),
    "safe_command_while_unlocked": safe_ok,
    "finite_and_in_bounds": finite_ok,
    "counters": dict(ctl.counters),
  }


_GARBAGE = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 1e30, 0.0, 5e-324, -5e-324])


def fuzz(ctl, ticks: int, scenario: str, seed: int) -> dict:
  """Random garbage for `ticks` ticks: 0 NaN, 0 out of bounds, 0 unnamed exceptions."""
  rng = np.random.default_rng(seed)
  k = len(ctl.observed_index)
  obs, _ = walk(ctl.n_channels, ticks, 0.0, seed=seed)
  sensors = obs[:, ctl.observed_index]
  nan_commands = out_of_bounds = exceptions = 0
  ctl.reset()
  for t in range(ticks):
    y = sensors[t].copy()
    mask = rng.random(k) > 0.2
    dt = None
    if scenario in ("values", "all"):
      hit = rng.random(k) < 0.3
      y[hit] = rng.choice(_GARBAGE, hit.sum())
      wild = rng.random(k) < 0.2
      y[wild] = rng.uniform(-2000, 2000, wild.sum())
    if scenario in ("dt", "all"):
      dt = [None, 1.0, 0.0, np.nan, np.inf, -3.0, 3.0, 1e9][int(rng.integers(8))]
    if scenario == "outages" and (t // 700) % 2:
      mask[:] = False
    try:
      command = ctl.step(y, mask, dt)
    except Exception:  # noqa: BLE001  counted: the benchmark's claim is that there are none
      exceptions += 1
      continue
    nan_commands += int(not np.all(np.isfinite(command)))
    out_of_bounds += int(np.any(command < ctl.command_lo) or np.any(command > ctl.command_hi))
  return {
    "scenario": scenario,
    "ticks": ticks,
    "nan_commands": nan_commands,
    "out_of_bounds": out_of_bounds,
    "exceptions": exceptions,
    "counters": dict(ctl.counters),
  }


def ticks_per_second(frozen_on, frozen_off, ticks: int, blocks: int = 6) -> dict:
  """Clean-walk ticks/s with and without the lock monitor (interleaved blocks, medians)."""
  on, off = frozen_on.controller(), frozen_off.controller()
  obs, _ = walk(on.n_channels, ticks, 0.0)
  sensors = obs[:, on.observed_index]
  times: dict[str, list[float]] = {"relock": [], "no_relock": []}
  for _ in range(blocks):
    for name, ctl in (("relock", on), ("no_relock", off)):
      ctl.reset()
      t0 = time.perf_counter()
      for t in range(ticks):
        ctl.step(sensors[t])
      times[name].append(ticks / (time.perf_counter() - t0))
  a, b = float(np.median(times["relock"])), float(np.median(times["no_relock"]))
  return {"relock_ticks_per_s": a, "no_relock_ticks_per_s": b, "change": a / b - 1.0}


def main(argv=None):
  args = parser().parse_args(argv)
  import jax

  jax.config.update("jax_platforms", "cpu")
  if args.quick:
    args.stretch_ticks, args.fuzz_ticks, args.timing_ticks = 600, 1000, 500
  out = {"what": __doc__.split("\n\n")[0], "tolerance_cycles": TOLERANCE, "exports": {}}
  for name in args.exports.split(","):
    res: dict = {"cases": [], "fuzz": []}
    for observe_command in (False, True):
      ctl = make_export(name, observe_command).controller()
      kinds = [("start", s) for s in STARTS] if not observe_command else []
      for kind in STRETCHES:
        kinds += [(kind, s) for s in np.linspace(0.1, 0.8, args.stretch_starts)]
      for kind, s in kinds:
        r = dict(run_case(ctl, kind, float(s), args.stretch_ticks), observe_command=observe_command)
        res["cases"].append(r)
        print(
          f"{name:6s} {kind:9s} start {s:.2f} observe_command={observe_command!s:5s}: "
          f"error < {TOLERANCE} after {r['relock_ticks']:4d} ticks "
          f"({'ok' if r['relocked'] else 'FAILED'}), unlocked {r['unlocked_ticks']:5d} ticks, "
          f"safe command while unlocked {r['safe_command_while_unlocked']}",
          flush=True,
        )
      for i, scenario in enumerate(("values", "dt", "outages", "all")):
        f = dict(fuzz(ctl, args.fuzz_ticks, scenario, seed=i), observe_command=observe_command)
        res["fuzz"].append(f)
        print(
          f"{name:6s} fuzz {scenario:7s} observe_command={observe_command!s:5s}: {f['ticks']} "
          f"ticks, {f['nan_commands']} NaN, {f['out_of_bounds']} out of bounds, "
          f"{f['exceptions']} exceptions",
          flush=True,
        )
    cases = res["cases"]
    res["relocked_fraction"] = float(np.mean([c["relocked"] for c in cases]))
    res["safe_command_fraction"] = float(np.mean([c["safe_command_while_unlocked"] for c in cases]))
    res["timing"] = ticks_per_second(
      make_export(name), make_export(name, relock=False), args.timing_ticks
    )
    print(
      f"{name}: re-locked in {100 * res['relocked_fraction']:.0f}% of {len(cases)} cases; "
      f"ticks/s {res['timing']['relock_ticks_per_s']:.0f} with the lock monitor vs "
      f"{res['timing']['no_relock_ticks_per_s']:.0f} without "
      f"({100 * res['timing']['change']:+.1f}%)",
      flush=True,
    )
    out["exports"][name] = res
  path = bench.result_path(args.out, "bench_relock.json")
  with open(path, "w") as fh:
    json.dump(out, fh, indent=1)
    fh.write("\n")
  print(f"bench relock: -> {path}")
  return 0
