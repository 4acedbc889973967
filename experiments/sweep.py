"""Sweep filter and MPC settings on held-out strides (see mpipjax/paper/sweep.py for what is measured).

    python experiments/sweep.py --config configs/sweep.toml
    python experiments/sweep.py --set sweep.n_basis=[8,12]        # synthetic strides, quick

The same as ``mpipjax sweep``. An interrupted sweep resumes from its orbax checkpoint in
out_dir/name without redoing finished shape groups. Results: sweep.csv (one row per setting and
metric) and sweep_summary.png there.
"""

import sys

from mpipjax.cli import main

if __name__ == "__main__":
  sys.exit(main(["sweep", *sys.argv[1:]]))
