"""Filter throughput: the paper's equations in NumPy vs our jitted filter, one and vmapped. The
benchmark is ``mpipjax.bench.enkf`` (``--help`` lists its flags); this script only calls its
``main``.

    python experiments/bench_enkf.py            # CPU: batch 1024
    python experiments/bench_enkf.py --batch 1024 16384   # e.g. on a GPU

The same as ``mpipjax bench enkf -- ARGS``.
"""

import sys

from mpipjax.bench import enkf

if __name__ == "__main__":
  sys.exit(enkf.main(sys.argv[1:]))
