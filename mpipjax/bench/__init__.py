"""The benchmarks: one module ``mpipjax.bench.<name>`` per benchmark, each with ``main(argv)``.

    mpipjax bench runtime -- --ticks 300        # the command line
    python experiments/bench_runtime.py --ticks 300   # the same: a thin script over main
    mpipjax.bench.main("runtime")(["--ticks", "300"])   # from Python

``main(argv)`` parses the benchmark's own flags (``--help`` lists them and exits before anything
runs), prints what it measures and writes its result files. They go under
``experiments/results/`` of the current directory (:data:`RESULTS`: the repository's results
folder when run from its root, as the scripts did) or where ``--out`` (``sim``: ``--out-dir``)
says.

Importing this package or a benchmark module changes no setting: what a benchmark needs of the
process (the XLA CPU flag of :mod:`mpipjax.xla_flags`, single-threaded BLAS, float64, the CPU
platform) it sets when its ``main`` starts; ``runtime``, whose thread settings must precede
NumPy, runs itself in a fresh Python process when NumPy or JAX is loaded already (as in the
``mpipjax`` command). This package imports only the standard library; a benchmark module is
imported when :func:`main` asks for it.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Sequence
from typing import Any

# name -> what it measures (the module mpipjax.bench.<name> holds its main)
BENCHMARKS = {
  "closed_loop": "closed-loop strides/s with the MPIP controller: one walker, MuJoCo threads, MJX",
  "enkf": "filter steps/s: the paper's NumPy loop vs our jitted filter, one and vmapped",
  "mpc": "MPC solve time and accuracy: SciPy SLSQP vs our solver, one and vmapped; MPIP tick",
  "relock": "lock and re-lock of the frozen runtime after bad stretches; garbage fuzz; ticks/s",
  "runtime": "control ticks/s of the frozen NumPy runtime on one CPU core vs jitted JAX",
  "scaling": "MPIP controllers and sweep settings per second over 1, 2, 4 (, 8) devices",
  "sim": "walker physics steps/s: plain MuJoCo on one thread vs batched MJX rollouts",
  "tune_walker": "walker-tuning candidate evaluations/s: MuJoCo threads vs one MJX program",
  "yardstick": "best-fixed-curve search evaluations/s and demonstration strides/s: MuJoCo vs MJX",
}

# Where results go by default, relative to the current directory.
RESULTS = os.path.join("experiments", "results")


def names() -> list[str]:
  """The benchmarks' names, sorted."""
  return sorted(BENCHMARKS)


def main(name: str) -> Callable[[Sequence[str] | None], Any]:
  """The entry point ``main(argv=None)`` of benchmark `name` (its module is imported now).

  Raises:
    KeyError: no such benchmark (the message lists the names).
  """
  if name not in BENCHMARKS:
    raise KeyError(f"no benchmark {name!r}; available: {names()}")
  return importlib.import_module(f"mpipjax.bench.{name}").main


def result_path(out: str | None, filename: str) -> str:
  """`out` if given, else :data:`RESULTS`/`filename`; its folder is created."""
  path = out or os.path.join(RESULTS, filename)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  return path
