"""MPC solve speed and accuracy (SciPy SLSQP vs our solver, one problem and vmapped) and the rate of
a full MPIP tick. The benchmark is ``mpipjax.bench.mpc`` (``--help`` lists its flags); this script
only calls its ``main``.

    python experiments/bench_mpc.py           # ~2-4 min on 2 CPU cores
    python experiments/bench_mpc.py --quick   # ~1 min

The same as ``mpipjax bench mpc -- ARGS``.
"""

import sys

from mpipjax.bench import mpc

if __name__ == "__main__":
  sys.exit(mpc.main(sys.argv[1:]))
