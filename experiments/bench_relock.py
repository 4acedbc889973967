"""Lock and re-lock of the frozen NumPy runtime: starts at 20 phases, bad stretches (stuck
sensors, gate-edge values, dt stalls and glitches, time gaps, outages; with and without
observe_command), garbage fuzz, and the ticks/s the lock monitor costs. The benchmark is
``mpipjax.bench.relock`` (``--help`` lists its flags); this script only calls its ``main``.

    python experiments/bench_relock.py            # full size
    python experiments/bench_relock.py --quick

The same as ``mpipjax bench relock -- ARGS``. Writes experiments/results/bench_relock.json.
"""

import sys

from mpipjax.bench import relock

if __name__ == "__main__":
  sys.exit(relock.main(sys.argv[1:]))
