"""Walker-tuning candidate evaluations per second: plain-MuJoCo threads vs one MJX program. The
benchmark is ``mpipjax.bench.tune_walker`` (``--help`` lists its flags); this script only calls its
``main``.

    python experiments/bench_tune_walker.py --popsize 8 --rollouts 2 --duration 2        # CPU

The same as ``mpipjax bench tune_walker -- ARGS``.
"""

import sys

from mpipjax.bench import tune_walker

if __name__ == "__main__":
  sys.exit(tune_walker.main(sys.argv[1:]))
