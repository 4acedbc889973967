"""Choose MPIP's cost weights on the training walkers (``mpipjax.paper.select``; ``--help``
lists the flags). Needs the run's fitted IP (``mpipjax reproduce`` writes it to
``<run_dir>/parts/ip.npz``).

    python experiments/select_mpc.py --config configs/table1_sim.toml --row mpip_knee \\
        --grid control_mahalanobis=0,0.1,1
"""

import sys

from mpipjax.paper import select

if __name__ == "__main__":
  sys.exit(select.main(sys.argv[1:]))
