"""The measurement of :mod:`mpipjax.bench.runtime` (see there), imported by its ``main`` once
the process is set up: BLAS and XLA on one thread and JAX on the CPU before NumPy and JAX load,
float64 before the library is imported."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import numpy as np

from mpipjax import controllers, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.bench import result_path
from mpipjax.costs import CostConfig
from mpipjax.data import Channel, Demonstrations, Schema
from mpipjax.export import freeze
from mpipjax.primitives import FitConfig, fit

PAPER_HZ = 15.0
# name -> (candidates, iterations, optimizer, cost weights; None: mpc.DEFAULT_COST)
_TABLE1_COST = {"knee_force_reduction": 1.0, "control_change": 0.1, "control_mahalanobis": 0.3}
SETTINGS = {
  "device": (8, 40, "adam", None),  # configs/device.toml
  "device_fista": (8, 40, "fista", None),
  "table1": (8, 5, "fista", _TABLE1_COST),  # configs/table1_sim.toml's mpip_knee row
  "table1_adam": (8, 50, "adam", _TABLE1_COST),  # the same row's solver until 2026-12-17
  "default": (32, 200, "adam", None),  # mpc.MPCConfig()
}


MODELS = ("synthetic", "table1", "table1_full")


def make_model(name: str):
  if name not in MODELS:
    raise ValueError(f"model: expected one of {MODELS}, got {name!r}")
  if name == "synthetic":
    return fit(synthetic.cyclic_demos(20, seed=0), FitConfig(basis=BasisConfig("vonmises", 8)))
  # 14 channels like the Table 1 IP: the synthetic ones plus noisy, scaled copies
  # (left-side forces and thighs, velocities, a second knee). "table1_full": as many demos as
  # Table 1's IP has strides (~2,400), so the filter has its ensemble of one member per stride.
  base = synthetic.cyclic_demos(2400 if name == "table1_full" else 40, seed=0)
  extra = [
    ("heel_force_l", "observed", "N", 0),
    ("toe_force_l", "observed", "N", 1),
    ("thigh_angle_l", "observed", "rad", 2),
    ("thigh_velocity_r", "observed", "rad/s", 2),
    ("thigh_velocity_l", "observed", "rad/s", 2),
    ("ankle_velocity", "observed", "rad/s", 3),
    ("knee_force_l", "latent", "N", 4),
  ]
  schema = Schema(base.schema.channels + tuple(Channel(n, g, u) for n, g, u, _ in extra))
  rng = np.random.default_rng(1)
  trajs = []
  for t in base.trajectories:
    cols = [
      np.roll(t[:, j], len(t) // 2) * 0.9 + rng.normal(0, 0.01 * np.abs(t[:, j]).max(), len(t))
      for *_, j in extra
    ]
    trajs.append(np.concatenate([t, np.stack(cols, 1)], 1))
  return fit(
    Demonstrations(schema, tuple(trajs), base.sample_rate),
    FitConfig(basis=BasisConfig("vonmises", 10)),
  )


def stream_for(model, ticks: int):
  half = 50  # half a stride of synthetic.stream (100 samples per stride)
  raw, _ = synthetic.stream(ticks // 100 + 3, seed=3)
  obs = raw[2 * half : 2 * half + ticks]  # from a heel strike, where the filter's prior starts
  d = model.layout.n_channels
  full = np.full((ticks, d), np.nan)
  full[:, : obs.shape[1]] = obs
  # the extra channels as in make_model's demonstrations: 0.9 x a base channel half a stride
  # back (copies in phase contradict the model: the lock monitor then unlocks and the runtime
  # sends its safe command without solving the MPC)
  for j in range(obs.shape[1], d):
    full[:, j] = 0.9 * raw[half : half + ticks, [0, 1, 2, 2, 2, 3, 4][j - obs.shape[1]]]
  mask = np.array([g == "observed" for g in model.layout.groups])
  return full, np.broadcast_to(mask, full.shape).copy()


def blocks(fn, n_ticks: int, n_blocks: int):
  """Wall and CPU seconds per tick of `n_blocks` blocks of `n_ticks // n_blocks` calls of
  `fn(t)`. CPU time is the process's (all its threads): on a shared machine it counts the work
  done, not the time other processes held the core."""
  per = max(n_ticks // n_blocks, 1)
  wall, cpu = [], []
  t = 0
  for _ in range(n_blocks):
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(per):
      fn(t)
      t += 1
    wall.append((time.perf_counter() - t0) / per)
    cpu.append((time.process_time() - c0) / per)
  return np.array(wall), np.array(cpu)


def bench(model_name: str, setting: str, ticks: int, n_blocks: int) -> dict:
  model = make_model(model_name)
  k, iters, optimizer, cost = SETTINGS[setting]
  cfg = mpc.MPCConfig(cost=CostConfig(), n_candidates=k, iterations=iters, optimizer=optimizer)
  fc = enkf.FilterConfig(update="sqrt")
  fp = enkf.default_params(model, phase_process_noise=0.0)
  mp = mpc.default_params(model, cfg, cost)
  key = jax.random.PRNGKey(0)
  obs, mask = stream_for(model, ticks)

  ctl = freeze(model, fc, fp, cfg, mp, key=key).controller()
  for t in range(20):  # warm up
    ctl.step(obs[t], mask[t])
  ctl.reset()
  np_times, np_cpu = blocks(lambda t: ctl.step(obs[t], mask[t]), ticks, n_blocks)
  np_commands = []
  ctl.reset()
  for t in range(min(ticks, 200)):
    np_commands.append(ctl.step(obs[t], mask[t]))

  jctl = controllers.mpip(model, cfg, mp, fc, fp)
  step = jax.jit(jctl.step)
  state = jctl.init(key)
  # one vector per tick already on the device (indexing a device array in the timed tick is an
  # eager op per index, which cost more than the tick; the NumPy side indexes NumPy rows)
  o_j = [jax.device_put(x) for x in obs]
  m_j = [jax.device_put(x) for x in mask]
  t0 = time.perf_counter()
  jax.block_until_ready(step(state, o_j[0], m_j[0]))
  compile_s = time.perf_counter() - t0
  box = [state]
  jax_commands = []

  def jax_tick(t):
    box[0], cmd, _ = step(box[0], o_j[t], m_j[t])
    cmd.block_until_ready()
    return cmd

  for t in range(min(ticks, 200)):
    jax_commands.append(np.asarray(jax_tick(t)))
  box[0] = jctl.init(key)
  step_times, _ = blocks(jax_tick, min(ticks, 400), max(n_blocks // 2, 2))

  # the online controller (controllers.online): the same step with its state packed into one
  # buffer per dtype, so that three arrays cross per tick instead of ~25
  on = controllers.online(jctl, key)
  t0 = time.perf_counter()
  jax.block_until_ready(on.step(on.pack(state), o_j[0], m_j[0]))
  compile_s += time.perf_counter() - t0
  packed = [on.init()]

  def online_tick(t):
    packed[0], cmd = on.step(packed[0], o_j[t], m_j[t])
    cmd.block_until_ready()
    return cmd

  online_commands = [np.asarray(online_tick(t)) for t in range(min(ticks, 200))]
  packed[0] = on.init()
  jax_times, jax_cpu = blocks(online_tick, min(ticks, 400), max(n_blocks // 2, 2))
  if not np.array_equal(np.array(online_commands), np.array(jax_commands)):
    raise AssertionError("controllers.online: commands differ from the jitted step's")
  diff = float(np.abs(np.array(np_commands) - np.array(jax_commands)).max())

  np_hz = 1.0 / float(np.median(np_times))
  jax_hz = 1.0 / float(np.median(jax_times))
  step_hz = 1.0 / float(np.median(step_times))
  np_cpu_hz = 1.0 / float(np.median(np_cpu))
  jax_cpu_hz = 1.0 / float(np.median(jax_cpu))
  return {
    "model": model_name,
    "setting": setting,
    "ensemble": int(ctl.n_members),
    "weights": int(ctl.n_state - 2),
    "channels": int(ctl.n_channels),
    "candidates": k,
    "iterations": iters,
    "optimizer": optimizer,
    "cost_weights": dict(cost or mpc.DEFAULT_COST),
    "numpy_ticks_per_s": np_hz,
    "numpy_ms_per_tick": {
      "median": 1e3 / np_hz,
      "min": 1e3 * float(np_times.min()),
      "max": 1e3 * float(np_times.max()),
    },
    "jax_ticks_per_s": jax_hz,
    "jax_ms_per_tick": {
      "median": 1e3 / jax_hz,
      "min": 1e3 * float(jax_times.min()),
      "max": 1e3 * float(jax_times.max()),
    },
    "jax_step_ticks_per_s": step_hz,
    "jax_online_vs_step": jax_hz / step_hz,
    "numpy_ticks_per_cpu_s": np_cpu_hz,
    "jax_ticks_per_cpu_s": jax_cpu_hz,
    "numpy_vs_jax_cpu": np_cpu_hz / jax_cpu_hz,
    "jax_compile_s": compile_s,
    "numpy_vs_paper_15hz": np_hz / PAPER_HZ,
    "numpy_vs_jax": np_hz / jax_hz,
    "max_abs_command_difference": diff,
    "meets_1khz_wall": np_hz >= 1000.0,
    "meets_1khz_cpu": np_cpu_hz >= 1000.0,
  }


def run(args: argparse.Namespace) -> None:
  """The measurement of ``mpipjax.bench.runtime.main``'s parsed flags, in a process whose
  environment it has set up (one thread, CPU, float64)."""
  if hasattr(os, "sched_setaffinity"):
    core = args.core if args.core is not None else min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
  load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
  rows = []
  for m in args.models.split(","):
    for s in args.settings.split(","):
      r = bench(m, s, args.ticks, args.blocks)
      rows.append(r)
      print(
        f"{m:9s} {s:12s} E={r['ensemble']:3d} W={r['weights']:3d} K={r['candidates']:3d} "
        f"T={r['iterations']:3d} | NumPy {r['numpy_ticks_per_s']:7.0f} ticks/s "
        f"({r['numpy_ms_per_tick']['median']:.3f} ms), {r['numpy_ticks_per_cpu_s']:7.0f} "
        f"per CPU-s | JAX online {r['jax_ticks_per_s']:6.0f} ticks/s "
        f"(jitted step {r['jax_step_ticks_per_s']:6.0f}), "
        f"{r['jax_ticks_per_cpu_s']:6.0f} per CPU-s | NumPy/paper "
        f"{r['numpy_vs_paper_15hz']:5.0f}x | NumPy/JAX {r['numpy_vs_jax']:4.2f}x wall, "
        f"{r['numpy_vs_jax_cpu']:4.2f}x CPU | max |cmd diff| "
        f"{r['max_abs_command_difference']:.1e}",
        flush=True,
      )
  load = os.getloadavg() if hasattr(os, "getloadavg") else None
  print(f"load average at the end {load}", flush=True)
  out = {
    "what": "control ticks per second, one CPU core: frozen NumPy runtime vs the JAX MPIP "
    "controller called one tick at a time (controllers.online; jax_step_ticks_per_s: its jitted "
    "step with the whole state as arguments) (float64, identical settings)",
    "paper_hz": PAPER_HZ,
    "goal_hz": 1000.0,
    "machine": {
      "platform": platform.platform(),
      "processor": platform.processor(),
      "python": platform.python_version(),
      "numpy": np.__version__,
      "jax": jax.__version__,
      "cpu_count": os.cpu_count(),
      "load_average_at_start": load_start,
      "load_average_at_end": load,
    },
    "ticks": args.ticks,
    "blocks": args.blocks,
    "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
    "rows": rows,
  }
  path = result_path(args.out, "bench_runtime.json")
  with open(path, "w") as f:
    json.dump(out, f, indent=2)
  print(f"-> {path}")
