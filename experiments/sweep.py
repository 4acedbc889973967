"""Sweep filter and MPC settings on held-out strides (see mpipjax/sweep.py for what is measured).

    python experiments/sweep.py --config configs/sweep.toml
    python experiments/sweep.py --set n_basis=[8,12]        # synthetic strides, quick

An interrupted sweep resumes from its orbax checkpoint in out_dir without redoing finished
shape groups. Results: out_dir/sweep.csv (one row per setting and metric), sweep_summary.png.
"""

from mpipjax.sweep import main

if __name__ == "__main__":
  main()
