"""Closed-loop strides per second with the MPIP controller: one walker on one MuJoCo thread, a batch
in threads, the MJX engine. The benchmark is ``mpipjax.bench.closed_loop`` (``--help`` lists its
flags); this script only calls its ``main``.

    python experiments/bench_closed_loop.py --walkers 8 --threads 2 --duration 10
    python experiments/bench_closed_loop.py --walkers 16 --mjx-walkers 2048 --duration 6   # GPU

The same as ``mpipjax bench closed_loop -- ARGS``.
"""

import sys

from mpipjax.bench import closed_loop

if __name__ == "__main__":
  sys.exit(closed_loop.main(sys.argv[1:]))
