"""Control ticks per second of the frozen NumPy runtime on one CPU core, against the paper's ~15 Hz
and the jitted JAX MPIP controller. The benchmark is ``mpipjax.bench.runtime`` (``--help`` lists its
flags); this script only calls its ``main``.

    python experiments/bench_runtime.py                  # all models x settings, 1000 ticks
    python experiments/bench_runtime.py --ticks 300 --settings device

The same as ``mpipjax bench runtime -- ARGS``.
"""

import sys

from mpipjax.bench import runtime

if __name__ == "__main__":
  sys.exit(runtime.main(sys.argv[1:]))
