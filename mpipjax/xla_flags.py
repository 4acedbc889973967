"""Process-wide XLA settings mpipjax needs, applied when :mod:`mpipjax` is imported.

XLA CPU's concurrency-optimized scheduler deadlocks batched MJX programs: on a 2-core machine
(jax 0.10.2, mujoco-mjx 3.17) rollouts of 32 or more walkers never returned, every XLA thread
parked on a futex (see :mod:`mpipjax.sim.rollout`). With the scheduler off they run. The setting
is a process-wide flag that JAX reads once, when it starts its CPU backend; passed per program
(``jax.jit(..., compiler_options=...)``) it did not stop the hang. So importing mpipjax adds

    --xla_cpu_enable_concurrency_optimized_scheduler=false

to ``XLA_FLAGS``, unless ``XLA_FLAGS`` already sets that flag (either value: the user decides).
It takes effect only if JAX has not started a backend yet; :data:`SCHEDULER_OFF` says whether it
did, and :func:`mpipjax.sim.rollout.make_rollout` warns on CPU when it did not. The flag only
changes how XLA CPU orders independent operations, not what they compute.
"""

from __future__ import annotations

import os

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def _setting(flags: str) -> bool | None:
  """The scheduler flag's value in ``flags`` (an ``XLA_FLAGS`` string; the last setting wins,
  as in XLA; a bare flag means true), or None where it is not set."""
  value = None
  for token in flags.split():
    name, eq, v = token.partition("=")
    if name == CPU_SCHEDULER_FLAG:
      value = not eq or v.strip().lower() not in ("false", "0")
  return value


def with_cpu_scheduler_off(flags: str) -> str:
  """``flags`` with the CPU scheduler flag set to false, unless ``flags`` already sets it."""
  if _setting(flags) is not None:
    return flags
  return f"{flags.strip()} {CPU_SCHEDULER_FLAG}=false".strip()


def scheduler_off(flags: str) -> bool:
  """Whether ``flags`` turns the CPU scheduler off."""
  return _setting(flags) is False


def _backend_started() -> bool:
  try:
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())
  except (ImportError, AttributeError):  # an API we cannot see: assume the worst
    return True


def configure() -> bool:
  """Set the flag in ``os.environ["XLA_FLAGS"]``; returns whether it is in effect: the flag
  is off, and JAX had not started a backend or ``XLA_FLAGS`` already held the flag (set before
  the process started, as a user does in the shell)."""
  flags = os.environ.get("XLA_FLAGS", "")
  given = _setting(flags) is not None
  started = _backend_started()
  os.environ["XLA_FLAGS"] = with_cpu_scheduler_off(flags)
  return scheduler_off(os.environ["XLA_FLAGS"]) and (given or not started)


SCHEDULER_OFF = configure()
