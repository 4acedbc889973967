"""Best-fixed-curve search evaluations/s and demonstration strides/s: MuJoCo threads vs one MJX
program. The benchmark is ``mpipjax.bench.yardstick`` (``--help`` lists its flags); this script
only calls its ``main``.

    python experiments/bench_yardstick.py --population 4 --walkers 2 --duration 4     # CPU

The same as ``mpipjax bench yardstick -- ARGS``.
"""

import sys

from mpipjax.bench import yardstick

if __name__ == "__main__":
  sys.exit(yardstick.main(sys.argv[1:]))
