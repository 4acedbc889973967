"""Physics throughput of the walker: plain MuJoCo (1 thread) vs batched MJX rollouts.

    mpipjax bench sim                          # (a) MuJoCo 1 thread + (b) MJX on this CPU
    python experiments/bench_sim.py            # the same
    python experiments/bench_sim.py --gpu      # (a) + (c) MJX on the GPU at 1024/4096/16384
    python experiments/bench_sim.py --gpu --walkers 1024 4096          # other batch sizes
    python experiments/bench_sim.py --gpu --world 3d   # the 3D world (bench_sim_3d_<backend>_x64)

Each MJX measurement is the MJX engine (:class:`mpipjax.sim.engines.MjxEngine`, float64 physics:
the reflex walker falls in float32) walking the committed amputee walker from perturbed starts
with a passive prosthesis: physics, the reflex walker, sensors, fall detection and every channel
recorded at 100 Hz, timed over whole chunks after a warm-up chunk (compile + first chunk
reported separately; one compile per batch size). Steps/s counts walker-steps (walkers x physics
steps) per wall second. The baseline is plain MuJoCo on one thread stepping the same model
(constant excitations, reset to standing when it falls).

Results go to ``experiments/results/bench_sim_<backend>.json`` and ``.csv`` (under the current
directory, or in ``--out-dir``) with the device name, versions and the resolved settings. The
issue's goal: 10,000 strides (~5.5 M steps) in < 1 min on one H100, i.e. >= 92k steps/s.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

from mpipjax import xla_flags
from mpipjax.bench import RESULTS

GOAL_STEPS_PER_S = 5.5e6 / 60.0


# The 3D world's walker for --world 3d: the tuner's latest 3D set (committed with its provenance).
START_3D = os.path.join("experiments", "results", "tune3d", "walker_frontal_1_torsion.json")


def _world_and_params(kind: str, start: str | None):
  """The benchmarked world's ``ModelConfig`` and walker: the committed planar amputee, or a 3D
  set (``model.WALKING_3D``, as it was tuned) for ``kind == "3d"``."""
  from mpipjax.sim import demos, walker
  from mpipjax.tune import stages

  if kind == "planar":
    if start is not None:
      raise ValueError(
        f"--start: only with --world 3d (the planar world walks 'amputee'), got {start!r}"
      )
    params, meta = walker.load_params("amputee")
  else:
    path = start or START_3D
    params = stages.load_start(path)
    with open(path) as f:
      meta = json.load(f)
    if meta.get("model") != "amputee_3d":
      raise ValueError(f"--start: {path!r} is not a 3D walker set (model {meta.get('model')!r})")
  return demos.model_config_for(meta), params, meta


def bench_mujoco(seconds: float, cfg=None) -> dict:
  import mujoco

  from mpipjax.sim import model as M

  cfg = M.ModelConfig() if cfg is None else cfg
  m = M.build_model(cfg)
  lay = M.layout(m, cfg)
  q0, v0 = M.initial_state(m, cfg)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = q0, v0
  muscles = list(lay.muscle_ctrl)
  n, resets = 0, 0
  t0 = time.perf_counter()
  while time.perf_counter() - t0 < seconds:
    for _ in range(500):
      d.ctrl[muscles] = 0.1
      mujoco.mj_step(m, d)
      if d.qpos[lay.root_z_qpos] < 0.6:
        d.qpos[:], d.qvel[:], d.act[:] = q0, v0, 0.0
        resets += 1
    n += 500
  el = time.perf_counter() - t0
  return dict(
    kind="mujoco_1thread", walkers=1, steps=n, seconds=el, steps_per_s=n / el, resets=resets
  )


_PARTIAL: list[dict] = []
_WRITE = None


def _give_up(B, timeout_s):
  print(
    f"  MJX B={B}: no result after {timeout_s:.0f} s (hung or too slow); writing what was "
    "measured and exiting",
    flush=True,
  )
  if _WRITE is not None:
    _WRITE(
      _PARTIAL + [dict(kind="timeout", walkers=B, steps=0, seconds=timeout_s, steps_per_s=0.0)]
    )
  os._exit(3)


def bench_mjx(
  walkers: list[int],
  chunk_steps: int,
  chunks: int,
  timeout_s: float = 600.0,
  kind: str = "planar",
  start: str | None = None,
) -> list[dict]:
  """Time the MJX engine for each batch size (one compile per size, sequential)."""
  from mpipjax.sim import engines, step, walker, world

  cfg, params, meta = _world_and_params(kind, start)
  w = world.make_world(cfg)
  dt = float(w.model.opt.timestep)
  chunk_s = chunk_steps * dt
  rc = step.RolloutConfig(duration=(chunks + 1) * chunk_s, control_dt=meta["control_dt"])
  out = []
  deadline = time.perf_counter() + timeout_s
  for B in walkers:
    # watchdog: the MJX part gets timeout_s in all; a batch size still running at the deadline
    # ends the run with what was measured (a hung XLA execution cannot be interrupted otherwise)
    left = max(deadline - time.perf_counter(), 1.0)
    timer = threading.Timer(left, _give_up, args=(B, left))
    timer.daemon = True
    timer.start()
    batched = walker.tile_params(params, B)
    states = world.initial_states(w, batched, np.random.default_rng(0), B, joint_sd=0.02)
    engine = engines.MjxEngine(w, rc, chunk_seconds=chunk_s)
    res = engine.run(batched, states, channels=True)
    compile_s, timed = res.chunk_s[0], res.chunk_s[1:]
    el = float(np.sum(timed))
    steps = B * engine.chunk * engine.nsub * len(timed)
    assert res.channels is not None and np.all(np.isfinite(res.channels)), "non-finite recording"
    r = dict(
      kind=f"mjx_{__import__('jax').default_backend()}",
      walkers=B,
      steps=steps,
      seconds=el,
      steps_per_s=steps / el,
      compile_and_first_chunk_s=compile_s,
      chunk_steps=engine.chunk * engine.nsub,
      chunks=len(timed),
      fallen_fraction=float(np.mean(res.fell)),
    )
    print(
      f"  MJX B={B}: {r['steps_per_s']:,.0f} steps/s (compile + first chunk {compile_s:.1f} s)",
      flush=True,
    )
    out.append(r)
    _PARTIAL.append(r)
    timer.cancel()
  return out


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(prog="mpipjax bench sim", description=(__doc__ or "").split("\n")[0])
  ap.add_argument("--gpu", action="store_true", help="run (c) on the GPU instead of (b) on the CPU")
  ap.add_argument("--walkers", type=int, nargs="*", help="override the batch sizes")
  ap.add_argument(
    "--world",
    choices=("planar", "3d"),
    default="planar",
    help="the planar amputee, or the 3D world (model.WALKING_3D) with a 3D walker set",
  )
  ap.add_argument("--start", default=None, help=f"--world 3d: the 3D set (default {START_3D})")
  ap.add_argument("--mujoco-seconds", type=float, default=5.0)
  ap.add_argument("--chunk-steps", type=int, default=None)
  ap.add_argument("--chunks", type=int, default=None)
  ap.add_argument(
    "--timeout",
    type=float,
    default=None,
    help="seconds for the whole MJX part (default 215 on GPU, so that --gpu ends in "
    "< 4 min); at the deadline partial results are written and the run exits",
  )
  ap.add_argument(
    "--out-dir",
    default=RESULTS,
    help="folder of bench_sim_<backend>_x64.json and .csv (default experiments/results)",
  )
  return ap


def main(argv=None):
  argv = sys.argv[1:] if argv is None else list(argv)
  args = parser().parse_args(argv)
  xla_flags.configure()  # before JAX starts: the MJX engine's CPU scheduler flag
  import jax
  import mujoco

  if not args.gpu:  # JAX on the CPU unless JAX_PLATFORMS says otherwise (read at jax's import)
    jax.config.update("jax_platforms", os.environ.setdefault("JAX_PLATFORMS", "cpu"))

  backend = jax.default_backend()
  if args.gpu and backend != "gpu":
    sys.exit(f"--gpu: JAX backend is {backend!r}, no GPU found")
  # CPU: 64 walkers intermittently deadlocked in XLA CPU here (see sim.engines.mjx's docstring)
  walkers = args.walkers or ([1024, 4096, 16384] if args.gpu else [16, 32])
  timeout_s = args.timeout or (215.0 if args.gpu else 1200.0)
  chunk_steps = args.chunk_steps or (250 if args.gpu else 100)
  chunks = args.chunks or (2 if args.gpu else 1)
  device = jax.devices()[0].device_kind
  print(f"backend {backend} ({device}), {os.cpu_count()} CPU cores", flush=True)

  print("(a) plain MuJoCo, one thread", flush=True)
  cfg, _, _ = _world_and_params(args.world, args.start)  # bad --start fails before timing
  # the planar baseline steps the default model, as the committed rows did (visual meshes: the
  # same dynamics); the 3D one the set's world
  res = [bench_mujoco(args.mujoco_seconds, None if args.world == "planar" else cfg)]
  base = res[0]["steps_per_s"]
  print(f"  MuJoCo: {base:,.0f} steps/s", flush=True)
  print(f"({'c' if args.gpu else 'b'}) MJX rollouts on {backend}", flush=True)
  meta = dict(
    backend=backend,
    device=device,
    cpu_count=os.cpu_count(),
    platform=platform.platform(),
    jax=jax.__version__,
    mujoco=mujoco.__version__,
    timestep=0.002,
    model="amputee planar" if args.world == "planar" else "amputee 3D (model.WALKING_3D)",
    start=(args.start or START_3D) if args.world == "3d" else "amputee",
    mjx_dtype="float64",
    argv=argv,
    time=time.strftime("%Y-%m-%d %H:%M:%S"),
  )
  global _WRITE
  _WRITE = lambda mjx_res: write(res + mjx_res, base, meta, args.out_dir)
  res += bench_mjx(walkers, chunk_steps, chunks, timeout_s, args.world, args.start)
  write(res, base, meta, args.out_dir)


def write(res, base, meta, out_dir=RESULTS):
  for r in res:
    r["ratio_vs_mujoco_1thread"] = r["steps_per_s"] / base
    r["seconds_for_5.5M_steps"] = 5.5e6 / r["steps_per_s"] if r["steps_per_s"] > 0 else float("inf")
  print("\nkind               walkers      steps/s   x MuJoCo-1T   s per 5.5M steps")
  for r in res:
    print(
      f"{r['kind']:<18} {r['walkers']:>7} {r['steps_per_s']:>12,.0f} {r['ratio_vs_mujoco_1thread']:>12.2f}"
      f" {r['seconds_for_5.5M_steps']:>18.1f}"
    )
  best = max(r["steps_per_s"] for r in res)
  print(
    f"goal (5.5M steps < 60 s): {'met' if best >= GOAL_STEPS_PER_S else 'not met'} "
    f"(best {best:,.0f} steps/s, need {GOAL_STEPS_PER_S:,.0f})"
  )
  Path(out_dir).mkdir(parents=True, exist_ok=True)
  world = "" if meta["model"] == "amputee planar" else "_3d"
  stem = Path(out_dir) / f"bench_sim{world}_{meta['backend']}_x64"
  stem.with_suffix(".json").write_text(json.dumps(dict(meta=meta, results=res), indent=2))
  with open(stem.with_suffix(".csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=sorted({k for r in res for k in r}))
    w.writeheader()
    w.writerows(res)
  print(f"wrote {stem}.json, {stem}.csv", flush=True)
