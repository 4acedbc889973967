"""The ``mpipjax`` command line.

    mpipjax simulate --config configs/tiny.toml --synthetic --out runs/tiny/demos.npz
    mpipjax train    --config configs/tiny.toml --demos runs/tiny/demos.npz --out runs/tiny/ckpt
    mpipjax export   --config configs/tiny.toml --checkpoint runs/tiny/ckpt \\
                     --out runs/tiny/controller.npz
    mpipjax evaluate --config configs/tiny.toml --controller runs/tiny/controller.npz \\
                     --out runs/tiny/eval
    mpipjax import   --config configs/gaitlab_example.toml runs/gaitlab_example/trials \\
                     --out runs/gaitlab_example/demos.npz
    mpipjax config show --config configs/tiny.toml [--keys]
    mpipjax bench runtime -- --ticks 2000
    mpipjax reproduce                 (the paper's Table 1: mpipjax.paper.table1)
    mpipjax sweep --config configs/sweep.toml    (mpipjax.paper.sweep)

Every subcommand but ``bench`` reads one config tree (``mpipjax.config.Config``): ``--config
FILE`` (TOML, or a resolved ``config.json``) and any number of ``--set section.key=value``
overrides, and writes the resolved config next to its results (``<result>.config.json``, or
``config.json`` inside a result folder). The steps of one pipeline (simulate, train, export,
evaluate) share one config.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import sys
import time

from mpipjax import bench, xla_flags
from mpipjax import config as config_lib


class Progress:
  """Prints `label: i/n (p%)` to stderr about every 10 % (and at the end)."""

  def __init__(self, label: str, total: int, stream=None, quiet: bool = False):
    self.label, self.total = label, max(int(total), 1)
    self.stream = stream or sys.stderr
    self.quiet = quiet
    self.t0 = time.perf_counter()
    self._next = 0.1

  def update(self, done: int) -> None:
    frac = done / self.total
    if self.quiet or (frac < self._next and done < self.total):
      return
    self._next = (int(frac * 10) + 1) / 10
    dt = time.perf_counter() - self.t0
    print(
      f"{self.label}: {done}/{self.total} ({100 * frac:.0f}%, {dt:.1f} s)",
      file=self.stream,
      flush=True,
    )


def _default_out(cfg, *parts):
  return os.path.join(cfg.run_dir, *parts)


def _config_path_for(result: str) -> str:
  """`runs/x/demos.npz` -> `runs/x/demos.config.json`; a folder gets `folder.config.json`."""
  result = os.path.normpath(result)
  stem = os.path.splitext(result)[0] if not os.path.isdir(result) else result
  return stem + ".config.json"


def _sha256_file(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


def _precision(args, cfg):
  """JAX's float precision for the command: ``x64`` of the config, for the commands that compute
  with JAX (train, export, sweep, closed-loop evaluate), set for the command alone."""
  jax_command = args.command in ("train", "export", "sweep") or (
    args.command == "evaluate" and cfg.eval.mode == "closed_loop"
  )
  if not jax_command:
    return contextlib.nullcontext()
  import jax

  return jax.enable_x64(bool(cfg.x64))


def _write_json(path: str, obj) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    json.dump(obj, f, indent=2)
    f.write("\n")


def _json_safe(obj):
  """`obj` with non-finite floats as the strings "inf", "-inf", "nan" (JSON has no such
  numbers; e.g. ``export.sensor_gate = inf`` in a config stored in a file's header)."""
  if isinstance(obj, float) and not math.isfinite(obj):
    return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
  if isinstance(obj, dict):
    return {k: _json_safe(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [_json_safe(v) for v in obj]
  return obj


def _differences(a, b, prefix: str = "") -> list[str]:
  """Dotted keys where two JSON trees differ, `key: a vs b`."""
  if isinstance(a, dict) and isinstance(b, dict):
    out = []
    for k in sorted(set(a) & set(b)):  # a key one version lacks is no difference
      out += _differences(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
    return out
  return [] if a == b else [f"{prefix}: {a!r} vs {b!r}"]


def _check_checkpoint_matches(cfg, ck, ckpt_path: str) -> None:
  """Refuse a checkpoint fitted with other ``[ip]`` settings than `cfg`'s (another config's
  checkpoint: its basis and channels would silently replace this config's)."""
  mine = config_lib.to_dict(cfg)["ip"]
  theirs = (ck.config or {}).get("ip")
  diffs = [] if theirs is None else _differences(theirs, mine, "ip")
  model = ck.model
  basis = cfg.ip.fit.basis
  if model.layout.n_basis != basis.n_basis:
    diffs.append(f"ip.fit.basis.n_basis: {model.layout.n_basis} vs {basis.n_basis}")
  if model.basis.kind != basis.kind:
    diffs.append(f"ip.fit.basis.kind: {model.basis.kind!r} vs {basis.kind!r}")
  if cfg.ip.channels and tuple(model.layout.names) != tuple(cfg.ip.channels):
    diffs.append(f"ip.channels: {list(model.layout.names)} vs {list(cfg.ip.channels)}")
  if diffs:
    shown = "; ".join(dict.fromkeys(diffs))
    raise ValueError(
      f"--checkpoint: {ckpt_path!r} was fitted with other [ip] settings than this config "
      f"(checkpoint vs config: {shown}); export it with the config it was trained with "
      f"(e.g. {_config_path_for(ckpt_path)}) or train again"
    )


def _check_finite_model(model, demos_path: str) -> None:
  """Refuse a fit with a non-finite array (e.g. a channel of 1e300: its covariance overflows)."""
  import numpy as np

  from mpipjax import checkpoint

  bad = [k for k, a in checkpoint.model_arrays(model).items() if not np.all(np.isfinite(a))]
  if bad:
    names, b = model.layout.names, model.layout.n_basis
    w = np.asarray(model.weight_cov)
    rows = ~np.isfinite(w).all(axis=1) if w.ndim == 2 else np.zeros(0, bool)
    chans = sorted({names[i // b] for i in np.flatnonzero(rows)})
    where = f" (channels {chans})" if chans else ""
    raise ValueError(
      f"--demos: the fit of {demos_path!r} is not finite in {bad}{where}; check the "
      "demonstrations' values and units (no checkpoint written)"
    )


def _check_finite_metrics(result: dict, what: str) -> None:
  """A metric that came out NaN or infinite is an error, not a result."""
  bad = []

  def walk(obj, key):
    if isinstance(obj, bool):
      return
    if isinstance(obj, float) and not math.isfinite(obj):
      bad.append(key)
    elif isinstance(obj, dict):
      for k, v in obj.items():
        walk(v, f"{key}.{k}" if key else str(k))

  walk(result, "")
  if bad:
    raise ValueError(f"{what}: non-finite metrics {bad}; check the settings (nothing written)")


# ---- subcommands -----------------------------------------------------------------------------


def cmd_simulate(args, cfg) -> int:
  from mpipjax import demonstrations

  out = args.out or _default_out(cfg, "demos.npz")
  if not out.endswith(".npz"):  # NumPy would append it: print and record the path written
    out += ".npz"
  os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
  source = "synthetic" if args.synthetic else cfg.demos.source
  if source == "file":
    raise ValueError(
      "demos.source: 'file' reads demonstrations; simulate makes them ('synthetic' or 'walker')"
    )
  if source == "walker":
    d = cfg.demos
    print(
      f"simulate (walker): {d.walkers} walkers x {d.duration:g} s ...", file=sys.stderr, flush=True
    )
  t0 = time.perf_counter()
  demos = demonstrations.from_config(cfg, out=out, source=source)
  config_lib.save_resolved(cfg, _config_path_for(out))
  print(
    f"simulate ({source}): {len(demos)} demonstrations, {len(demos.schema)} channels at "
    f"{demos.sample_rate:g} Hz -> {out} ({time.perf_counter() - t0:.1f} s)"
  )
  return 0


def cmd_train(args, cfg) -> int:
  from mpipjax import checkpoint
  from mpipjax.data import load_demonstrations, select_channels
  from mpipjax.primitives import fit, reconstruction_report

  if args.demos:
    demos_path = args.demos
  elif cfg.demos.source == "file":
    demos_path = cfg.demos.path
  else:
    demos_path = _default_out(cfg, "demos.npz")
  out = args.out or _default_out(cfg, "checkpoint")
  what = (
    "--demos"
    if args.demos
    else "demos.path"
    if cfg.demos.source == "file"
    else "--demos (not given: the run's default)"
  )
  demos = select_channels(load_demonstrations(demos_path, what), cfg.ip.channels)
  t0 = time.perf_counter()
  print(
    f"train: fitting {cfg.ip.fit.basis.kind} x {cfg.ip.fit.basis.n_basis} basis to {len(demos)} "
    f"demonstrations ...",
    file=sys.stderr,
    flush=True,
  )
  model = fit(demos, cfg.ip.fit)
  _check_finite_model(model, demos_path)
  report = reconstruction_report(model)
  meta = {
    "demos": os.path.abspath(demos_path),
    "demos_sha256": _sha256_file(demos_path),
    "n_demos": len(demos),
    "lengths": demos.lengths.tolist(),
    "reconstruction_rmse": report,
    "fit_seconds": time.perf_counter() - t0,
    "command": sys.argv,
  }
  checkpoint.save_model(
    out, model, config=config_lib.to_dict(cfg), metadata=meta, overwrite=args.overwrite
  )
  config_lib.save_resolved(cfg, _config_path_for(out))
  print("train: RMS reconstruction error per channel")
  for name, unit in zip(model.layout.names, model.layout.units):
    print(f"  {name:24s} {report[name]:10.4g} {unit}")
  print(f"train: checkpoint -> {out}")
  return 0


# The smallest initial phase spread from which the exported filter finds the phase of a walk
# started anywhere in the stride (with the runtime's re-lock; experiments/bench_relock.py).
MIN_INITIAL_PHASE_STD = 0.05


def build_controller(cfg, model, metadata=None):
  """`export.freeze` of a model with the config's filter, MPC, cost and export settings."""
  import jax

  from mpipjax.export import freeze

  if (
    model.layout.cyclic
    and cfg.export.relock
    and cfg.filter.initial_phase_std < (MIN_INITIAL_PHASE_STD)
  ):
    raise ValueError(
      f"filter.initial_phase_std: {cfg.filter.initial_phase_std:g} cannot find the phase of a "
      f"walk started mid-stride (all members start at one phase); export with at least "
      f"{MIN_INITIAL_PHASE_STD:g} (e.g. 0.25)"
    )
  filter_config, filter_params = cfg.filter.build(model)
  mpc_config, mpc_params = cfg.mpc.build(model)
  e = cfg.export
  return freeze(
    model,
    filter_config,
    filter_params,
    mpc_config,
    mpc_params,
    key=jax.random.PRNGKey(cfg.filter.seed),
    observed=e.observed or None,
    control_rate=e.control_rate,
    sensor_gate=e.sensor_gate,
    command_margin=e.command_margin,
    observe_command=e.observe_command,
    metadata=metadata,
    relock=e.relock,
  )


def cmd_export(args, cfg) -> int:
  from mpipjax import checkpoint

  ckpt_path = args.checkpoint or _default_out(cfg, "checkpoint")
  out = args.out or _default_out(cfg, "controller.npz")
  ck = checkpoint.load_model(ckpt_path)
  _check_checkpoint_matches(cfg, ck, ckpt_path)
  meta = _json_safe(
    {
      "checkpoint": os.path.abspath(ckpt_path),
      "checkpoint_step": ck.step,
      "training": ck.metadata,
      "config": config_lib.to_dict(cfg),
    }
  )
  frozen = build_controller(cfg, ck.model, meta)
  os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
  frozen.save(out)
  config_lib.save_resolved(cfg, _config_path_for(out))
  h = frozen.header
  print(f"export: {out} ({os.path.getsize(out) / 1024:.1f} KiB, sha256 {_sha256_file(out)[:16]})")
  print(f"  reads   {h['observed']}")
  print(
    f"  returns {h['control']} in [{h['bounds']['command_lo']}, {h['bounds']['command_hi']}] "
    f"{h['bounds']['command_units']}"
  )
  print(
    f"  filter  {h['filter']['ensemble_size']} members, sqrt update; MPC "
    f"{h['mpc']['n_candidates']} candidates x {h['mpc']['iterations']} "
    f"{h['mpc']['optimizer']} iterations"
  )
  return 0


def evaluate_stream(controller_path: str, cfg, quiet: bool = False) -> dict:
  """Open-loop evaluation of a frozen controller on a held-out synthetic walk.

  The NumPy runtime reads the stream's sensors (with the configured dropouts and NaN glitches)
  tick by tick; its phase, its estimates of the latent channels and its commands are compared
  with the stream's truth. The stream does not react to the commands (no closed loop): the
  command statistics describe what the controller would send.
  """
  import numpy as np

  from mpipjax import synthetic
  from mpipjax.export.runtime import DeviceController

  ctl = DeviceController.load(controller_path)
  e = cfg.eval
  obs, phase = synthetic.stream(
    e.n_cycles, seed=e.seed, length=e.length, offset=e.offset, noise=e.noise
  )
  if obs.shape[1] != ctl.n_channels:
    raise SystemExit(
      f"error: the synthetic stream has {obs.shape[1]} channels, the controller "
      f"{ctl.n_channels} ({list(ctl.names)}); evaluate it in its own world"
    )
  observed = list(e.observed) or list(ctl.observed)
  for n in observed:
    if n not in ctl.observed:
      raise SystemExit(
        f"error: eval.observed: {n!r} is not read by this controller; it reads {list(ctl.observed)}"
      )
  rng = np.random.default_rng(e.seed + 1)
  t_count = obs.shape[0]
  cols = [ctl.names.index(n) for n in ctl.observed]
  sensors = obs[:, cols].copy()
  mask = np.array([n in observed for n in ctl.observed])[None].repeat(t_count, 0)
  mask &= rng.random(mask.shape) >= e.dropout
  sensors[rng.random(sensors.shape) < e.nan_rate] = np.nan
  ctl.reset()
  commands = np.zeros((t_count, len(ctl.control)))
  est_phase = np.zeros(t_count)
  est = np.zeros((t_count, ctl.n_channels))
  progress = Progress("evaluate", t_count, quiet=quiet)
  t0 = time.perf_counter()
  tick_times = np.zeros(t_count)
  for t in range(t_count):
    s = time.perf_counter()
    commands[t] = ctl.step(sensors[t], mask[t])  # one sample per tick
    tick_times[t] = time.perf_counter() - s
    est_phase[t] = ctl.phase
    est[t] = ctl.predicted_channels()
    progress.update(t + 1)
  wall = time.perf_counter() - t0
  phase_err = (est_phase - phase + 0.5) % 1.0 - 0.5
  skip = min(e.length // 2, t_count // 2)  # the first half stride: the filter locks on
  out = {
    "mode": "stream (open loop, synthetic)",
    "controller": os.path.abspath(controller_path),
    "ticks": t_count,
    "phase_rmse": float(np.sqrt(np.mean(phase_err[skip:] ** 2))),
    "channel_rmse": {},
    "commands": {},
    "counters": dict(ctl.counters),
    "ticks_per_second": t_count / wall,
    "tick_ms": {
      "mean": 1e3 * float(tick_times.mean()),
      "p99": 1e3 * float(np.percentile(tick_times, 99)),
      "max": 1e3 * float(tick_times.max()),
    },
  }
  for d, (name, group, unit) in enumerate(zip(ctl.names, ctl.groups, ctl.units)):
    err = est[skip:, d] - obs[skip:, d]
    out["channel_rmse"][name] = {
      "group": group,
      "unit": unit,
      "rmse": float(np.sqrt(np.mean(err**2))),
      "signal_sd": float(obs[skip:, d].std()),
    }
  lo, hi = ctl.command_lo, ctl.command_hi
  for j, name in enumerate(ctl.control):
    c = commands[:, j]
    human = obs[:, ctl.names.index(name)]
    out["commands"][name] = {
      "mean": float(c.mean()),
      "sd": float(c.std()),
      "min": float(c.min()),
      "max": float(c.max()),
      "bounds": [float(lo[j]), float(hi[j])],
      "in_bounds": bool(np.all((c >= lo[j]) & (c <= hi[j]))),
      "finite": bool(np.all(np.isfinite(c))),
      "mean_change_from_stream_control": float(np.mean(c - human)),
      "mean_abs_step": float(np.mean(np.abs(np.diff(c)))),
    }
  return out


def evaluate_closed_loop(cfg, checkpoint_path: str, out_dir: str, quiet: bool = False) -> dict:
  """Closed loop on the simulated amputee walkers (``mpipjax.eval.closed_loop``), imported on use.

  The walkers are driven by the JAX twin of the exported controller: ``controllers.mpip`` built
  from the checkpoint with the config's filter, MPC and cost settings (the frozen NumPy runtime
  reproduces it; tests/test_export.py), at the walkers' prosthesis rate.
  """
  import numpy as np

  try:
    from mpipjax.eval import closed_loop
  except ImportError as err:
    raise SystemExit(
      f"error: the closed-loop evaluation (mpipjax.eval.closed_loop) is not available "
      f"({err}); use eval.mode='stream'"
    ) from None
  from mpipjax import checkpoint, controllers
  from mpipjax.eval import results

  model = checkpoint.load_model(checkpoint_path).model
  e = cfg.eval
  cl = closed_loop.config_for(cfg)
  walkers = closed_loop.make_walkers(cl)
  rate = 1.0 / (walkers.control_dt * e.prosthesis_every)
  mpc_config, mpc_params = cfg.mpc.build(model)
  filter_config, filter_params = cfg.filter.build(model)
  ctl = controllers.mpip(
    model,
    mpc_config,
    mpc_params,
    filter_config,
    filter_params,
    controllers.ControllerConfig(control_rate=rate, observe_command=cfg.export.observe_command),
  )
  latent = [n for n, g in zip(model.layout.names, model.layout.groups) if g == "latent"]
  run = closed_loop.run("mpip", ctl, walkers, cl, model=model, latent=latent, progress=not quiet)
  commands = run.commands[np.isfinite(run.commands)]
  names, values = results.derived_values(run)  # muscle_groups_{r,l} as Table 1 computes them
  return {
    "mode": "closed loop (simulated amputee walkers, JAX twin of the exported controller)",
    "checkpoint": os.path.abspath(checkpoint_path),
    "walkers": int(e.walkers),
    "duration_s": float(e.duration),
    "control_rate_hz": rate,
    "time_alive_s": np.asarray(run.time_alive).tolist(),
    "falls": int(np.sum(run.fell)),
    "strides": int(np.sum(np.asarray(run.strides.valid))),
    "commands": {
      "mean": float(commands.mean()),
      "sd": float(commands.std()),
      "min": float(commands.min()),
      "max": float(commands.max()),
    },
    "forecast_nrmse": closed_loop.forecast_nrmse(run, 1.0, names, values),
    "wall_s": float(run.wall_s),
  }


def cmd_evaluate(args, cfg) -> int:
  controller = args.controller or _default_out(cfg, "controller.npz")
  out_dir = args.out or _default_out(cfg, "evaluation")
  twin = cfg.eval.mode == "closed_loop" and args.checkpoint and not args.controller
  if not twin and not os.path.isfile(controller):
    raise ValueError(
      f"--controller: no controller file at {controller!r}; write one with `mpipjax export` "
      "(with the same --config) or name it with --controller"
    )
  os.makedirs(out_dir, exist_ok=True)
  config_lib.save_resolved(cfg, os.path.join(out_dir, "config.json"))
  if twin:
    result = evaluate_closed_loop(cfg, args.checkpoint, out_dir, quiet=args.quiet)
  elif cfg.eval.mode == "closed_loop":
    from mpipjax.eval import device_loop

    result = device_loop.evaluate(cfg, controller, out_dir, progress=not args.quiet)
  else:
    result = evaluate_stream(controller, cfg, quiet=args.quiet)
    _check_finite_metrics(result, "evaluate")
  _write_json(os.path.join(out_dir, "evaluation.json"), result)
  if twin:
    print(
      f"evaluate ({result['mode']}): {result['strides']} strides, {result['falls']} falls, "
      f"commands {result['commands']}, forecast NRMSE {result['forecast_nrmse']}"
    )
  elif cfg.eval.mode == "closed_loop":
    _print_device_evaluation(result)
  else:
    print(
      f"evaluate ({result['mode']}): {result['ticks']} ticks, phase RMSE "
      f"{result['phase_rmse']:.4f}, {result['ticks_per_second']:.0f} ticks/s "
      f"(p99 {result['tick_ms']['p99']:.2f} ms)"
    )
    for name, r in result["channel_rmse"].items():
      print(
        f"  {name:24s} {r['group']:9s} RMSE {r['rmse']:10.4g} {r['unit']:5s} "
        f"(signal sd {r['signal_sd']:.4g})"
      )
    for name, c in result["commands"].items():
      print(
        f"  command {name}: mean {c['mean']:.4g} sd {c['sd']:.4g} range [{c['min']:.4g}, "
        f"{c['max']:.4g}] within bounds {c['in_bounds']}"
      )
    print(f"  counters {result['counters']}")
  print(f"evaluate: -> {os.path.join(out_dir, 'evaluation.json')}")
  return 0


def _print_device_evaluation(result: dict) -> None:
  """A few lines: falls and strides, each paired change against passive with its CI."""
  f, n = result["falls"], result["strides"]
  print(
    f"evaluate ({result['mode']}): {result['walkers']} walkers x {result['duration_s']:.0f} s; "
    f"exported {n['exported']} strides, {f['exported']} fell; passive {n['passive']} strides, "
    f"{f['passive']} fell"
  )
  if result.get("engine_note"):
    print(f"  note: {result['engine_note']}")
  for key, pair in result["paired_vs_passive"].items():
    if not pair or not pair.get("per_stride"):
      continue
    ci = pair["per_stride"]
    line = (
      f"  {key:26s} {ci['percent']:+6.1f}% vs passive per stride "
      f"[{100 * ci['ci_low'] / ci['baseline_mean']:+.1f}, "
      f"{100 * ci['ci_high'] / ci['baseline_mean']:+.1f}] ({ci['n']} walkers)"
    )
    if pair.get("per_second"):
      line += f"; per second {pair['per_second']['percent']:+.1f}%"
    print(line)
  c = result["commands"]
  print(
    f"  command mean {c['mean']:.4g} sd {c['sd']:.4g} in [{c['min']:.4g}, {c['max']:.4g}] "
    f"(bounds {c['bounds']}); counters {result['counters']}"
  )
  for name, v in result["estimate_nrmse"].items():
    flag = "  <- worse than predicting the mean" if v > 1.0 else ""
    print(f"  estimate of {name}: NRMSE {v:.2f}{flag}")
  if result["estimates_worse_than_mean"]:
    print(
      "warning: the controller's estimates of "
      f"{', '.join(result['estimates_worse_than_mean'])} are worse than their mean (NRMSE > 1)",
      file=sys.stderr,
    )
  print(f"  Table 1 for these two rows: {result['table']}")


def cmd_bench(args, cfg) -> int:
  """A benchmark of ``mpipjax.bench`` by name; the arguments after NAME (and ``--``) are its own."""
  if args.name is None:
    raise SystemExit(f"error: name a benchmark; available: {bench.names()}")
  if args.name not in bench.BENCHMARKS:
    raise SystemExit(f"error: no benchmark {args.name!r}; available: {bench.names()}")
  return int(bench.main(args.name)([a for a in args.rest if a != "--"]) or 0)


def cmd_sweep(args, cfg) -> int:
  """Resumable sweeps of filter / MPC settings (``mpipjax.paper.sweep``; values in ``[sweep]``)."""
  from mpipjax.paper import sweep

  path = sweep.run(cfg)
  print(f"sweep: -> {path}")
  return 0


def cmd_reproduce(args, cfg) -> int:
  """The paper's simulation experiment: ``mpipjax.paper.table1`` (Table 1, Figs. 4-5)."""
  from mpipjax.data import load_demonstrations
  from mpipjax.paper import table1

  demos = load_demonstrations(args.demos, "--demos") if args.demos else None
  table1.run(cfg, demos, resume=args.resume)
  return 0


def cmd_best_curve(args, cfg) -> int:
  """The best fixed curve of a cost on ``[yardstick]``'s training walkers
  (``mpipjax.eval.best_curve``), written where ``reproduce --resume`` finds it."""
  import os

  from mpipjax.paper import table1

  name = f"best_fixed_{args.cost}"
  path = args.out or os.path.join(cfg.run_dir, "parts", f"{name}.json")
  found = table1.best_fixed_curve(cfg, name, path, resume=args.resume)
  shape = ", ".join(f"{k} {v:+.3f}" for k, v in found["shape"].items())
  print(
    f"best-curve {args.cost}: {found['training_percent']:+.2f}% vs quasi-passive per "
    f"{found['per']} on the training walkers ({shape}) -> {path}"
  )
  return 0


def cmd_import(args, cfg) -> int:
  """Gait-lab trials into a demonstrations NPZ (``mpipjax.gaitlab``, ``[gaitlab]``)."""
  from mpipjax.gaitlab import importer

  out = args.out or _default_out(cfg, "demos.npz")
  if not out.endswith(".npz"):
    raise ValueError(f"--out: expected a file name ending in .npz, got {out!r}")
  demos, summaries = importer.import_demonstrations(args.inputs, cfg.gaitlab)
  os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
  demos.save_npz(out)
  config_lib.save_resolved(cfg, _config_path_for(out))
  s = cfg.gaitlab.strides
  for t in summaries:
    line = f"  {t.source}: {t.samples} samples at {t.rate:g} Hz"
    if t.segmented_by != "demonstrations":
      line += f", {t.heel_strikes} {s.side} heel strikes (from {t.segmented_by})"
    line += f", {t.strides} strides"
    if t.left_out:
      line += f" ({t.left_out} outside {s.min_stride:g}-{s.max_stride:g} s left out)"
    print(line)
  names = ", ".join(f"{c.name} ({c.group}, {c.unit or '-'})" for c in demos.schema.channels)
  print(
    f"import: {len(demos)} strides of {len(demos.schema)} channels at {demos.sample_rate:g} Hz "
    f"-> {out}\n  channels: {names}"
  )
  return 0


def cmd_config_show(args, cfg) -> int:
  """The resolved config as TOML, or (``--keys``) every key with its meaning."""
  from mpipjax import config_text

  print(config_text.format_keys(cfg) if args.keys else config_text.to_toml(cfg), end="")
  return 0


def _version() -> str:
  from importlib import metadata

  try:
    return metadata.version("mpipjax")
  except metadata.PackageNotFoundError:  # run from a source tree that was never installed
    return "unknown (not installed)"


# ---- parser ----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
  common = argparse.ArgumentParser(add_help=False)
  common.add_argument(
    "-c",
    "--config",
    help="TOML config (configs/*.toml) or a resolved config.json; default: the built-in defaults",
  )
  common.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="KEY=VALUE",
    help="override a config value, e.g. --set fit.basis.n_basis=12 (repeatable; later wins)",
  )
  ap = argparse.ArgumentParser(
    prog="mpipjax", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  ap.add_argument("--version", action="version", version=f"mpipjax {_version()}")
  sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

  p = sub.add_parser(
    "import",
    parents=[common],
    help="gait-lab trials (C3D, .mot/.sto, CSV) into demonstrations (NPZ)",
    description="Read gait-lab trials (C3D through ezc3d, OpenSim .mot/.sto, CSV), map their "
    "signals onto the demonstrations' channels ([[gaitlab.channels]]), add the knee load by "
    "inverse dynamics where configured ([gaitlab.inverse_dynamics]), cut strides at heel "
    "strikes ([gaitlab.strides]) and write the demonstrations NPZ that train --demos reads.",
  )
  p.add_argument(
    "inputs",
    nargs="+",
    metavar="INPUT",
    help="a trial file, files of one trial joined with '+' (ik.mot+grf.mot), or a folder (one "
    "trial per file; a folder with meta.json: demonstrations CSVs)",
  )
  p.add_argument("--out", help="demonstrations NPZ (default OUT_DIR/NAME/demos.npz)")
  p.set_defaults(fn=cmd_import)

  p = sub.add_parser(
    "config",
    help="show the resolved config or every key with its meaning",
    description="Show the config tree: 'mpipjax config show [--config F] [--set K=V] [--keys]'.",
  )
  config_sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
  q = config_sub.add_parser(
    "show",
    parents=[common],
    help="print the resolved config (TOML)",
    description="Print the resolved config as TOML (the defaults, --config and --set applied; "
    "keys whose value is none as comments), or with --keys every key, its type, value and "
    "meaning (from the config classes' docstrings).",
  )
  q.add_argument("--keys", action="store_true", help="every key with its type and meaning")
  q.set_defaults(fn=cmd_config_show)

  p = sub.add_parser(
    "simulate",
    parents=[common],
    help="make demonstrations (NPZ)",
    description="Make training demonstrations: the MuJoCo amputee walker "
    "(sim.backend='mujoco') or synthetic gait-like strides.",
  )
  p.add_argument(
    "--synthetic",
    action="store_true",
    help="synthetic strides (mpipjax.synthetic) whatever sim.backend says",
  )
  p.add_argument("--out", help="demonstrations NPZ (default OUT_DIR/NAME/demos.npz)")
  p.set_defaults(fn=cmd_simulate)

  p = sub.add_parser(
    "train",
    parents=[common],
    help="fit an IP and checkpoint it",
    description="Fit an interaction primitive to a demonstrations NPZ "
    "([fit], [fit.basis]) and save it as an orbax checkpoint.",
  )
  p.add_argument("--demos", help="demonstrations NPZ (default OUT_DIR/NAME/demos.npz)")
  p.add_argument("--out", help="checkpoint directory (default OUT_DIR/NAME/checkpoint)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint step")
  p.set_defaults(fn=cmd_train)

  p = sub.add_parser(
    "export",
    parents=[common],
    help="freeze a checkpoint for the device",
    description="Freeze a checkpoint with the [filter], [mpc], [cost] and "
    "[export] settings into a versioned controller .npz for the NumPy runtime.",
  )
  p.add_argument("--checkpoint", help="checkpoint directory (default OUT_DIR/NAME/checkpoint)")
  p.add_argument("--out", help="controller file (default OUT_DIR/NAME/controller.npz)")
  p.set_defaults(fn=cmd_export)

  p = sub.add_parser(
    "evaluate",
    parents=[common],
    help="evaluate an exported controller",
    description="Evaluate an exported controller: eval.mode='stream' runs it "
    "open loop on a held-out synthetic walk (phase, latent-channel estimates, "
    "command statistics, safety counters, tick times); 'closed_loop' drives the "
    "simulated amputee walkers with the exported file itself (the NumPy runtime, one per "
    "walker, MuJoCo engine; mpipjax.eval.device_loop) and the passive prosthesis on the same "
    "walkers, and reports Table 1's metrics paired against passive. With --checkpoint and no "
    "--controller, closed loop walks the JAX twin built from the checkpoint instead.",
  )
  p.add_argument(
    "--controller", help="exported controller file (default OUT_DIR/NAME/controller.npz)"
  )
  p.add_argument(
    "--checkpoint",
    help="closed loop only: walk the JAX twin built from this checkpoint instead of a file",
  )
  p.add_argument("--out", help="result folder (default OUT_DIR/NAME/evaluation)")
  p.add_argument("--quiet", action="store_true", help="no progress lines")
  p.set_defaults(fn=cmd_evaluate)

  p = sub.add_parser(
    "sweep",
    parents=[common],
    help="sweep filter / MPC settings",
    description="Sweep filter and MPC settings on held-out strides "
    "(mpipjax.paper.sweep; resumable from its orbax checkpoint): [sweep] holds the values "
    "visited, [demos], [ip], [filter] and [mpc] the fixed settings.",
  )
  p.set_defaults(fn=cmd_sweep)

  p = sub.add_parser(
    "reproduce",
    parents=[common],
    help="the paper's Table 1 experiment",
    description="Run the paper's simulation experiment (mpipjax.paper.table1: "
    "demonstrations, fit, closed-loop evaluation of every controller, Table 1, "
    "Figs. 4-5). Without --config: mpipjax.paper.table1.default_config(), the settings "
    "configs/table1_sim.toml writes out.",
  )
  p.add_argument(
    "--demos", help="demonstrations NPZ to fit instead of walking the training prosthesis"
  )
  p.add_argument(
    "--resume",
    action="store_true",
    help="reuse the IP and the finished controllers in <out_dir>/parts/ (same "
    "config only); walk only the missing controllers",
  )
  p.set_defaults(fn=cmd_reproduce)

  p = sub.add_parser(
    "best-curve",
    parents=[common],
    help="search the best fixed offset curve of a cost",
    description="Search the fixed offset curve over the stride phase that minimises a cost "
    "(prosthetic knee, intact knee or muscle impulse, or a 3D walker's medial knee impulse; per "
    "stride or per second: "
    "[yardstick].per) by CMA-ES on [yardstick]'s training walkers (mpipjax.eval.best_curve). "
    "The result goes to <out_dir>/<name>/parts/best_fixed_<cost>.json, where "
    "'reproduce --resume' takes it for its best_fixed_<cost> row.",
  )
  p.add_argument("--cost", required=True, choices=["knee", "muscle", "intact_knee", "medial_knee"])
  p.add_argument(
    "--out", help="result JSON (default <out_dir>/<name>/parts/best_fixed_<cost>.json)"
  )
  p.add_argument(
    "--resume", action="store_true", help="keep a finished result of the same settings"
  )
  p.set_defaults(fn=cmd_best_curve)

  p = sub.add_parser(
    "bench",
    help="run a benchmark (mpipjax.bench)",
    description="Run a benchmark of mpipjax.bench (experiments/bench_NAME.py runs the same).\n"
    "Arguments after NAME (or after --) go to the benchmark; mpipjax bench NAME -- --help\n"
    "lists them. Results go to experiments/results/ of the current directory (or --out).\n\n"
    + "\n".join(f"  {n:12s} {bench.BENCHMARKS[n]}" for n in bench.names()),
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("name", nargs="?", help=f"benchmark name: {', '.join(bench.names())}")
  p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the benchmark")
  p.set_defaults(fn=cmd_bench, config=None, set=[])
  return ap


def main(argv=None) -> int:
  """Entry point of the ``mpipjax`` command. Returns the exit status."""
  # Before anything starts JAX: the MJX engine's CPU scheduler flag (mpipjax.xla_flags).
  xla_flags.configure()
  ap = build_parser()
  args = ap.parse_args(argv)
  try:
    if args.command == "bench":  # the benchmarks parse their own arguments
      cfg = None
    elif args.command in ("reproduce", "best-curve") and args.config is None:
      from mpipjax.paper import table1

      cfg = table1.load_config(None, args.set)
    else:
      cfg = config_lib.load(args.config, args.set)
    with _precision(args, cfg) if cfg is not None else contextlib.nullcontext():
      return int(args.fn(args, cfg) or 0)
  except (ValueError, OSError) as e:  # bad configs, files, checkpoints: one line, no traceback
    print(f"mpipjax {args.command}: error: {_one_line(e)}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(f"mpipjax {args.command}: interrupted", file=sys.stderr)
    return 130
  except Exception as e:  # noqa: BLE001  a bug or an input no check foresaw: still one line
    if os.environ.get("MPIPJAX_TRACEBACK"):
      raise
    print(
      f"mpipjax {args.command}: error: {type(e).__name__}: {_one_line(e)} (unexpected; "
      "MPIPJAX_TRACEBACK=1 shows the traceback)",
      file=sys.stderr,
    )
    return 1


def _one_line(e: BaseException) -> str:
  return " ".join(str(e).split()) or type(e).__name__


if __name__ == "__main__":
  sys.exit(main())
