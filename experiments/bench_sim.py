"""Physics throughput of the walker: plain MuJoCo (1 thread) vs batched MJX rollouts. The benchmark
is ``mpipjax.bench.sim`` (``--help`` lists its flags); this script only calls its ``main``.

    python experiments/bench_sim.py            # (a) MuJoCo 1 thread + (b) MJX on this CPU
    python experiments/bench_sim.py --gpu      # (a) + (c) MJX on the GPU at 1024/4096/16384
    python experiments/bench_sim.py --gpu --x64 --walkers 1024 4096   # float64 MJX physics

The same as ``mpipjax bench sim -- ARGS``.
"""

import sys

from mpipjax.bench import sim

if __name__ == "__main__":
  sys.exit(sim.main(sys.argv[1:]))
