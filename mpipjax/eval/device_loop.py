"""The exported controller in closed loop: the frozen NumPy runtime (``mpipjax.export.runtime``)
walks the simulated amputee walkers, so that what is evaluated is the file a prosthesis runs.

One :class:`~mpipjax.export.runtime.DeviceController` per walker, loaded from the file, reads that
walker's observed sensors at every prosthesis tick (the MuJoCo engine calls them from the host,
``sim.prosthesis.HostProsthesis``) and its command sets the spring's offset. The walk is recorded
and cut into strides as every Table 1 row (``closed_loop.run_host``), and the same walkers walk
the passive prosthesis (zero offset) as the baseline, so the exported controller's metrics are
Table 1's, paired and walker-level (:func:`evaluate`).

The runtime's estimate of each latent channel now (``DeviceController.predicted_channels``) is
logged at every tick and compared with the simulator's value: a normalised RMSE of 1 is what
predicting the channel's mean would score, so an estimate above 1 is flagged.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from typing import NamedTuple

import numpy as np

from mpipjax import config as config_lib
from mpipjax import controllers
from mpipjax.eval import closed_loop, report
from mpipjax.eval import results as results_lib
from mpipjax.export.runtime import DeviceController
from mpipjax.sim import sensors as sensors_lib
from mpipjax.sim.prosthesis import HostProsthesis

SENSOR_NAMES = tuple(c[0] for c in sensors_lib.OBSERVED)  # what the engine hands a controller
CONTROL = "prosthesis_offset"
# The paired columns reported (Table 1's cost measures and the walking they come with).
REPORTED = (
  "knee_cost_impulse",
  "knee_contact_impulse_l",
  "muscle_impulse_r",
  "prosthetic_torque_impulse",
  "walking_speed",
  "stride_time",
)
ESTIMATE_SKIP_S = 1.0  # the estimates' first second (the filter locking on) is not scored


class DeviceRun(NamedTuple):
  """The exported controller's walk: the run, and the runtime's latent estimates.

  Attributes:
    run: the recording (``closed_loop.ClosedLoopRun``).
    estimates: ``(n, ticks, L)`` each walker's runtime estimate of the latent channels
      ``latent`` after each tick.
    latent: the latent channels estimated that the simulator also records.
    counters: the runtimes' event counters summed over walkers.
  """

  run: closed_loop.ClosedLoopRun
  estimates: np.ndarray
  latent: tuple[str, ...]
  counters: dict


def check_compatible(ctl: DeviceController, control_rate: float) -> None:
  """Raise ``ValueError`` unless the exported controller can drive these walkers: it reads only
  channels the walkers' sensors give, commands the prosthesis offset, and runs at the walkers'
  prosthesis rate."""
  missing = [n for n in ctl.observed if n not in SENSOR_NAMES]
  if missing:
    raise ValueError(
      f"controller: reads {missing}, which the simulated walkers do not give (they give "
      f"{list(SENSOR_NAMES)}); export from a config trained on the simulated world"
    )
  if tuple(ctl.control) != (CONTROL,):
    raise ValueError(
      f"controller: commands {list(ctl.control)}; the simulated prosthesis takes [{CONTROL!r}]"
    )
  if not np.isclose(ctl.control_rate, control_rate, rtol=1e-9):
    raise ValueError(
      f"controller: exported for a {ctl.control_rate:g} Hz control rate, but these walkers' "
      f"prosthesis ticks at {control_rate:g} Hz (eval.prosthesis_every); export and evaluate "
      "with one config"
    )


def walk(
  ctl: DeviceController,
  walkers: closed_loop.Walkers,
  config: closed_loop.ClosedLoopConfig,
  progress: bool = True,
  name: str = "exported",
) -> DeviceRun:
  """Walk every walker with its own copy of `ctl` (reset to its prior) in the MuJoCo engine."""
  rate = 1.0 / (walkers.control_dt * config.prosthesis_every)
  check_compatible(ctl, rate)
  n = len(walkers.states)
  runtimes = [copy.deepcopy(ctl) for _ in range(n)]
  for r in runtimes:
    r.reset()
    r.reset_counters()
  cols = np.array([SENSOR_NAMES.index(c) for c in ctl.observed])
  estimates: list[np.ndarray] = []

  def step(observed: np.ndarray) -> np.ndarray:
    x = observed[:, cols]
    out = np.empty(n)
    est = np.empty((n, ctl.n_channels))
    for i, r in enumerate(runtimes):
      out[i] = r.step(x[i])[0]
      est[i] = r.predicted_channels()
    estimates.append(est)
    return out

  run = closed_loop.run_host(
    name, HostProsthesis(step, config.prosthesis_every), walkers, config, progress
  )
  counters: dict = {}
  for r in runtimes:
    for k, v in r.counters.items():
      counters[k] = counters.get(k, 0) + int(v)
  names, _ = results_lib.derived_values(run)
  latent = tuple(c for c, g in zip(ctl.names, ctl.groups) if g == "latent" and c in names)
  idx = [ctl.names.index(c) for c in latent]
  est = np.stack(estimates, 1)[:, :, idx] if estimates else np.zeros((n, 0, len(latent)))
  return DeviceRun(run, est, latent, counters)


def estimate_nrmse(dev: DeviceRun, every: int) -> dict[str, float]:
  """Per latent channel, the RMSE of the runtime's estimate against the simulator's value over
  the walkers' living ticks after :data:`ESTIMATE_SKIP_S`, over the value's sd there (1 =
  predicting its mean)."""
  run = dev.run
  channels, values = results_lib.derived_values(run)
  names = list(channels)
  ticks = dev.estimates.shape[1]
  # tick j reads the state after control step j * every - 1 (the engine's recording index)
  k = np.maximum(np.arange(ticks) * every - 1, 0)
  t = (k + 1) * run.dt
  out = {}
  for j, c in enumerate(dev.latent):
    truth = values[:, k, names.index(c)]
    alive = (t[None, :] < run.time_alive[:, None]) & (t[None, :] >= ESTIMATE_SKIP_S)
    if alive.sum() < 2:
      out[c] = float("nan")
      continue
    err = dev.estimates[:, :, j][alive] - truth[alive]
    sd = float(truth[alive].std())
    out[c] = float(np.sqrt(np.mean(err**2)) / sd) if sd > 0 else float("nan")
  return out


def evaluate(cfg: config_lib.Config, path: str, out_dir: str, progress: bool = True) -> dict:
  """`path`'s exported controller and the passive prosthesis on the config's evaluation walkers
  (``[eval]``; MuJoCo engine): Table 1's metrics for both (``table1.md`` / ``table1.csv`` in
  `out_dir`), the walker-level paired differences against passive per stride and per second,
  falls, the runtimes' counters and the latent estimates' normalised RMSE.

  Raises:
    ControllerFileError: `path` is not a valid controller file.
    ValueError: the controller cannot drive these walkers (:func:`check_compatible`).
  """
  ctl = DeviceController.load(path)
  cl = closed_loop.config_for(cfg)
  engine_note = None
  if cl.engine != "mujoco":
    engine_note = f"eval.engine {cl.engine!r} -> 'mujoco' (the NumPy runtime runs on the host)"
    cl = dataclasses.replace(cl, engine="mujoco")
  walkers = closed_loop.make_walkers(cl)
  rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
  check_compatible(ctl, rate)  # before any walking
  dev = walk(ctl, walkers, cl, progress)
  layout = closed_loop.sensor_layout(1.0 / walkers.control_dt)
  ctrl_cfg = controllers.ControllerConfig(control=(CONTROL,), control_rate=rate)
  passive = controllers.passive(layout, cfg.eval.passive_offset, ctrl_cfg)
  base_run = closed_loop.run("passive", passive, walkers, cl, progress=progress)
  res = {
    "passive": results_lib.controller_result(cfg, None, "passive", base_run),  # type: ignore[arg-type]
    "exported": results_lib.controller_result(cfg, None, "exported", dev.run),  # type: ignore[arg-type]
  }
  os.makedirs(out_dir, exist_ok=True)
  table_cfg = dataclasses.replace(
    cfg, out_dir=os.path.dirname(os.path.abspath(out_dir)), name=os.path.basename(out_dir)
  )
  summary = report.tabulate(table_cfg, res, {}, echo=False)
  row = next(r for r in summary["rows"] if r["controller"] == "exported")
  paired = {k: row["paired"]["passive"].get(k) for k in REPORTED if k in row["paired"]["passive"]}
  nrmse = estimate_nrmse(dev, cfg.eval.prosthesis_every)
  commands = dev.run.commands[np.isfinite(dev.run.commands)]
  return {
    "mode": "closed loop (simulated amputee walkers, the exported NumPy runtime)",
    "controller": os.path.abspath(path),
    "engine_note": engine_note,
    "walkers": int(cfg.eval.walkers),
    "duration_s": float(cfg.eval.duration),
    "control_rate_hz": rate,
    "falls": {name: int(np.asarray(r.fell).sum()) for name, r in res.items()},
    "strides": {name: int(np.asarray(r.metrics.valid).sum()) for name, r in res.items()},
    "paired_vs_passive": paired,
    "commands": {
      "mean": float(commands.mean()),
      "sd": float(commands.std()),
      "min": float(commands.min()),
      "max": float(commands.max()),
      "bounds": [float(ctl.command_lo[0]), float(ctl.command_hi[0])],
    },
    "estimate_nrmse": nrmse,
    "estimates_worse_than_mean": sorted(c for c, v in nrmse.items() if v > 1.0),
    "counters": dev.counters,
    "wall_s": float(dev.run.wall_s),
    "table": os.path.join(out_dir, "table1.md"),
  }
