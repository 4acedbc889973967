"""The README's worked example of gait-lab data in (configs/gaitlab_example.toml).

python experiments/import_example.py write runs/gaitlab_example/trials
    C3D trials of a synthetic session (mpipjax.gaitlab.example.write_session), and one
    held-out trial in runs/gaitlab_example/trials_heldout/
python experiments/import_example.py forecast --config configs/gaitlab_example.toml
    imports the held-out trial with the same config, filters the first 40% of its first
    stride with the trained IP and draws the knee-force forecast
    (runs/gaitlab_example/forecast.png)
"""

from __future__ import annotations

import argparse
import json
import os

from mpipjax import xla_flags

xla_flags.configure()

from mpipjax import checkpoint  # noqa: E402
from mpipjax import config as config_lib  # noqa: E402
from mpipjax.gaitlab import example, importer  # noqa: E402


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  sub = ap.add_subparsers(dest="what", required=True)
  w = sub.add_parser("write", help="write the example C3D trials")
  w.add_argument("folder")
  w.add_argument("--trials", type=int, default=4)
  w.add_argument("--strides", type=int, default=8)
  w.add_argument("--seed", type=int, default=0)
  f = sub.add_parser("forecast", help="forecast a held-out stride with the trained IP")
  f.add_argument("--config", required=True)
  f.add_argument("--heldout", help="held-out trial (default <run dir>/trials_heldout)")
  f.add_argument("--checkpoint", help="default <run dir>/checkpoint")
  f.add_argument("--observe", type=float, default=0.4, help="fraction of the stride seen")
  f.add_argument("--out", help="figure (default <run dir>/forecast.png)")
  args = ap.parse_args(argv)
  if args.what == "write":
    paths = example.write_session(args.folder, args.trials, args.strides, args.seed)
    held = os.path.join(os.path.dirname(os.path.abspath(args.folder)), "trials_heldout")
    paths += example.write_session(held, 1, 3, seed=args.seed + 1000)
    print("\n".join(f"wrote {p}" for p in paths))
    return 0
  import jax

  cfg = config_lib.load(args.config)
  held = args.heldout or os.path.join(cfg.run_dir, "trials_heldout")
  demos, _ = importer.import_demonstrations([held], cfg.gaitlab)
  with jax.enable_x64(bool(cfg.x64)):
    model = checkpoint.load_model(args.checkpoint or os.path.join(cfg.run_dir, "checkpoint")).model
    out = args.out or os.path.join(cfg.run_dir, "forecast.png")
    rmse = example.forecast_figure(model, demos.trajectories[0], out, args.observe, cfg=cfg)
  print(json.dumps(rmse, indent=2))
  print(f"forecast: -> {out}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
