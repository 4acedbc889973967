"""Scaling over devices: MPIP controller throughput and sweep settings per second on 1, 2, 4 (, 8)
devices. The benchmark is ``mpipjax.bench.scaling`` (``--help`` lists its flags); this script only
calls its ``main``.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python experiments/bench_scaling.py

The same as ``mpipjax bench scaling -- ARGS``.
"""

import sys

from mpipjax.bench import scaling

if __name__ == "__main__":
  sys.exit(scaling.main(sys.argv[1:]))
