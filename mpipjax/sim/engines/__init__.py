"""Two engines behind one interface: plain MuJoCo in threads (CPUs) and MJX (GPUs).

Both take a :class:`~mpipjax.sim.world.World` and a :class:`~mpipjax.sim.step.RolloutConfig` and
run the same control step (:mod:`mpipjax.sim.step`) with the same fall criterion::

    engine = engines.make("mujoco" | "mjx", world, rollout_config)
    result = engine.run(params, states, prosthesis=..., channels=True, progress=printer)

``prosthesis`` is one of :mod:`mpipjax.sim.prosthesis`'s kinds; ``result`` a
:class:`~mpipjax.sim.step.RolloutResult`. The MuJoCo engine alone keeps per-step logs
(``log=True``, for demonstrations).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from mpipjax.sim.engines.mjx import MjxEngine
from mpipjax.sim.engines.mujoco import (
  PER_WALKER_BYTES,
  ChannelReader,
  MujocoEngine,
  state_bytes_per_walker,
)
from mpipjax.sim.step import RolloutConfig
from mpipjax.sim.world import World

__all__ = [
  "ENGINES",
  "ChannelReader",
  "MjxEngine",
  "MujocoEngine",
  "PER_WALKER_BYTES",
  "count_printer",
  "make",
  "progress_printer",
  "state_bytes_per_walker",
]

ENGINES = {"mujoco": MujocoEngine, "mjx": MjxEngine}


def make(
  name: str, world: World, rollout_config: RolloutConfig = RolloutConfig(), **kwargs
) -> MujocoEngine | MjxEngine:
  """The engine ``name`` ("mujoco" or "mjx") on ``world``; ``kwargs`` go to its constructor."""
  if name not in ENGINES:
    raise ValueError(f"engine: expected one of {sorted(ENGINES)}, got {name!r}")
  return ENGINES[name](world, rollout_config, **kwargs)


def count_printer(label: str, total: int, unit: str = "walkers", every_s: float = 5.0):
  """A ``progress(done)`` callback that prints a bar to stderr every ``every_s`` wall seconds
  (and at the end): items done of ``total``, seconds so far and an estimate of those left."""
  t0 = time.perf_counter()
  last = [t0]

  def progress(done: int):
    now = time.perf_counter()
    end = done >= total
    if now - last[0] > every_s or end:
      last[0] = now
      bar = "#" * int(30 * min(done / max(total, 1), 1.0))
      left = (now - t0) / done * (total - done) if done else float("nan")
      print(
        f"\r  {label:<22s} [{bar:<30s}] {done}/{total} {unit}, {now - t0:5.0f} s"
        + ("" if end or not done else f", ~{left:.0f} s left"),
        end="",
        file=sys.stderr,
        flush=True,
      )
      if end:
        print(file=sys.stderr)

  return progress


def progress_printer(label: str, duration: float, every_s: float = 5.0):
  """A ``progress(t, alive)`` callback for an engine's ``run`` that prints a bar to stderr every
  ``every_s`` wall seconds (and at the end): simulated time and walkers still walking."""
  t0 = time.perf_counter()
  last = [t0]

  def progress(t, alive):
    now = time.perf_counter()
    done = t >= duration - 1e-9
    if now - last[0] > every_s or done:
      last[0] = now
      bar = "#" * int(30 * min(t / duration, 1.0))
      print(
        f"\r  {label:<22s} [{bar:<30s}] {t:5.1f}/{duration:.0f} s sim, "
        f"{int(np.sum(alive))}/{len(alive)} walking, {now - t0:5.0f} s",
        end="",
        file=sys.stderr,
        flush=True,
      )
      if done:
        print(file=sys.stderr)

  return progress
