"""The paper's simulation experiment (Table 1, Figs. 4-5); see mpipjax/paper/table1.py.

    python experiments/table1_sim.py --config configs/table1_sim.toml        # CPU, < 10 min
    python experiments/table1_sim.py --config configs/table1_sim_large.toml  # >= 10k strides

The same as ``mpipjax reproduce``.
"""

import sys

from mpipjax.cli import main

if __name__ == "__main__":
  sys.exit(main(["reproduce", *sys.argv[1:]]))
