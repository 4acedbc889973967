"""Control ticks per second of the frozen NumPy runtime (filter update + MPC) on one CPU core,
against the paper's ~15 Hz on the prosthesis' embedded computer and against the JAX MPIP
controller called one tick at a time (the same settings, so the same commands): as an online
controller (``controllers.online``: its state packed into one buffer per dtype, three arrays
crossing per tick; the headline JAX figure) and as its plain jitted step (the whole state, ~25
arrays, as arguments and results; ``jax_step_ticks_per_s``).

Models: "synthetic" (the 7-channel synthetic strides, 20 demos, 8 von Mises bases: E = 20,
W = 56), "table1" (14 channels like the Table 1 IP, 40 demos, 10 bases: E = 40, W = 140) and
"table1_full" (the same with 2,400 demos: E = 2,400, one member per stride as Table 1's filter;
not in the default list: ``--models table1_full``).
MPC settings: "device" (8 candidates x 40 Adam iterations, configs/device.toml), "device_fista"
(the same with mpc's optimizer "fista"), "table1" (configs/table1_sim.toml's MPIP knee row: 8
candidates x 5 FISTA iterations and the Newton polish, knee-force reduction with control-change
0.1 and control-Mahalanobis 0.3), "table1_adam" (that row's solver until 2026-12-17: 8 x 50 Adam
iterations) and "default" (mpc.MPCConfig(): 32 x 200 Adam).

Single core: BLAS/OpenMP threads are set to 1 before NumPy loads, the process is pinned to one
core, and XLA's CPU client is limited to one thread. Each figure is the median over repeated
blocks of ticks, as wall time and as CPU time of the process (on a shared machine the wall time
also counts other processes' turns on the core; the CPU time counts only this work).

With more candidates than `2 + E` starts the MPC adds random starts: the frozen runtime draws
them once (at freeze time), the JAX controller every tick, so their commands then differ by
the solver's tolerance (the "default" rows); otherwise they agree to rounding.

    mpipjax bench runtime                                # all models x settings, 1000 ticks
    python experiments/bench_runtime.py                  # the same
    python experiments/bench_runtime.py --ticks 300 --settings device
Writes experiments/results/bench_runtime.json (under the current directory) or --out.

The single-thread settings take effect only before NumPy and JAX load: called in a process that
has loaded either (the ``mpipjax`` command has), :func:`main` runs the benchmark in a fresh
Python process (``python -m mpipjax.bench.runtime``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

# The process environment measured in, set before NumPy and JAX load (a variable already set is
# left as it is): BLAS/OpenMP and XLA's CPU client on one thread, JAX on the CPU.
ENVIRONMENT = {
  "OMP_NUM_THREADS": "1",
  "OPENBLAS_NUM_THREADS": "1",
  "MKL_NUM_THREADS": "1",
  "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
  "JAX_PLATFORMS": "cpu",
}


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench runtime",
    description=__doc__,
    formatter_class=argparse.RawTextHelpFormatter,
  )
  ap.add_argument("--ticks", type=int, default=1000)
  ap.add_argument("--blocks", type=int, default=10)
  ap.add_argument("--models", default="synthetic,table1")
  ap.add_argument("--settings", default="device,device_fista,table1,table1_adam,default")
  ap.add_argument(
    "--core", type=int, default=None, help="CPU core to pin to (default: the first allowed)"
  )
  ap.add_argument("--out", default=None, help="default experiments/results/bench_runtime.json")
  return ap


def main(argv=None):
  argv = sys.argv[1:] if argv is None else list(argv)
  args = parser().parse_args(argv)
  if "numpy" in sys.modules or "jax" in sys.modules:
    return _in_fresh_process(argv)
  for name, value in ENVIRONMENT.items():
    os.environ.setdefault(name, value)
  import jax

  jax.config.update("jax_enable_x64", True)  # before the library is imported

  from mpipjax.bench import _runtime

  _runtime.run(args)


def _in_fresh_process(argv: list[str]) -> int:
  """This benchmark with `argv` in a new Python process (NumPy or JAX is loaded in this one);
  returns its exit status."""
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
  cmd = [sys.executable, "-m", "mpipjax.bench.runtime", *argv]
  print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
  return subprocess.call(cmd, env=env)


if __name__ == "__main__":
  sys.exit(main())
