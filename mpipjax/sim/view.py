"""Open the walker model in the MuJoCo viewer, or save it as MJCF.

Usage::

    python -m mpipjax.sim.view --variant amputee            # interactive viewer (needs a display)
    python -m mpipjax.sim.view --variant intact --save intact.xml   # write XML, no viewer
    python -m mujoco.viewer --mjcf=intact.xml               # the saved XML opens in the stock viewer

The model starts standing (``initial_state``) with the muscles relaxed, so it collapses; pause
(space) to inspect it.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from mpipjax.sim.model import ModelConfig, build_model, initial_state, save_xml


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(
    prog="python -m mpipjax.sim.view", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--variant", default="amputee", choices=("amputee", "intact"))
  parser.add_argument("--side", default="r", choices=("r", "l"), help="prosthesis side")
  parser.add_argument("--3d", dest="three_d", action="store_true", help="3D root instead of planar")
  parser.add_argument("--stiffness", type=float, default=ModelConfig.ankle_stiffness)
  parser.add_argument("--save", metavar="PATH", help="write the MJCF to PATH and exit")
  args = parser.parse_args(argv)
  hint = (
    "save the model with --save PATH instead and open it where there is a display "
    "(python -m mujoco.viewer --mjcf=PATH)"
  )
  if (
    not args.save
    and sys.platform.startswith("linux")
    and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
  ):
    raise SystemExit(f"python -m mpipjax.sim.view: error: no display (DISPLAY is not set); {hint}")
  config = ModelConfig(
    variant=args.variant,
    prosthesis_side=args.side,
    planar=not args.three_d,
    ankle_stiffness=args.stiffness,
  )
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    if args.save:
      save_xml(config, args.save)
      print(f"wrote {args.save}")
      return
    import mujoco
    import mujoco.viewer

    model = build_model(config)
  data = mujoco.MjData(model)
  data.qpos[:], data.qvel[:] = initial_state(model, config)
  try:
    mujoco.viewer.launch(model, data)
  except Exception as e:  # GLFW / OpenGL failures of the viewer
    raise SystemExit(
      f"python -m mpipjax.sim.view: error: the viewer failed ({e}); {hint}"
    ) from None


if __name__ == "__main__":
  main()
