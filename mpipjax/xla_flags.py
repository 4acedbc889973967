"""The process-wide XLA setting the MJX engine needs on CPU, applied where an engine starts.

XLA CPU's concurrency-optimized scheduler deadlocks batched MJX programs: on a 2-core machine
(jax 0.10.2, mujoco-mjx 3.17) rollouts of 32 or more walkers never returned, every XLA thread
parked on a futex (see :mod:`mpipjax.sim.engines.mjx`). With the scheduler off they run. The setting
is a process-wide flag that JAX reads once, when it starts its CPU backend; passed per program
(``jax.jit(..., compiler_options=...)``) it did not stop the hang. Importing mpipjax changes no
setting: :func:`configure` adds

    --xla_cpu_enable_concurrency_optimized_scheduler=false

to ``XLA_FLAGS`` unless ``XLA_FLAGS`` already sets that flag (either value: the user decides).
It takes effect only before JAX starts a backend, so the ``mpipjax`` command and the benchmarks
(``mpipjax.bench``, as their ``main`` starts) call it first thing, and
:class:`mpipjax.sim.engines.MjxEngine` calls it and warns on
CPU when it came too late. A Python user who runs the MJX engine on CPU calls
``mpipjax.xla_flags.configure()`` before anything else uses JAX (or sets ``XLA_FLAGS`` in the
shell). The flag only changes how XLA CPU orders independent operations, not what they
compute.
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
  """Turn the CPU scheduler off for this process, if it is not too late; returns whether it is
  off in effect.

  ``XLA_FLAGS`` already setting the flag (either value, in the shell or by an earlier call) is
  left as it is: the user decides. Otherwise the flag is added, which takes effect only while
  JAX has not started a backend; once it has, nothing is changed and this returns False.
  """
  flags = os.environ.get("XLA_FLAGS", "")
  if _setting(flags) is not None:
    return scheduler_off(flags)
  if _backend_started():
    return False
  os.environ["XLA_FLAGS"] = with_cpu_scheduler_off(flags)
  return True
