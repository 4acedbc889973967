"""Training demonstrations from the ``[demos]`` section: synthetic strides, walker walks, a file.

demos = demonstrations.from_config(cfg, out="runs/x/demos.npz")
demos = data.select_channels(demos, cfg.ip.channels)   # what the IP models
"""

from __future__ import annotations

import os

from mpipjax.config import Config
from mpipjax.data import Demonstrations, load_demonstrations


def from_config(cfg: Config, out: str | None = None, source: str | None = None) -> Demonstrations:
  """The demonstrations ``cfg.demos`` describes (`source` overrides ``cfg.demos.source``).

  ``"walker"`` walks ``cfg.walker`` in ``cfg.world`` with the training prosthesis (plain MuJoCo
  threads, ``mpipjax.sim.demos``; its excitation ``cfg.demos.excitation``), its knee loads the simulator's or estimated by inverse
  dynamics (``cfg.demos.knee_load``); ``"synthetic"`` makes gait-like strides; ``"file"`` reads
  ``cfg.demos.path``. With `out`, the demonstrations are also written there (NPZ).
  """
  d = cfg.demos
  source = source or d.source
  if d.knee_load != "simulator" and source != "walker":
    raise ValueError(
      f"demos.knee_load: {d.knee_load!r} needs walker demonstrations, got source {source!r}"
    )
  if source == "file":
    demos = load_demonstrations(d.path, "demos.path")
  elif source == "synthetic":
    from mpipjax import synthetic

    demos = synthetic.cyclic_demos(
      d.n_demos, seed=d.seed, mean_length=d.mean_length, offset=d.random_offset, noise=d.noise
    )
  elif source == "walker":
    from mpipjax.sim import demos as walks

    return walks.simulate(
      walks.SimulateConfig(
        params=cfg.walker.params,
        walkers=d.walkers,
        duration=d.duration,
        quasi_passive=d.quasi_passive,
        random_offset=d.random_offset,
        random_knots=d.random_knots,
        excitation=d.excitation,
        shape=d.shape,
        seed=d.seed,
        threads=cfg.threads,
        world=cfg.world,
        knee_load=d.knee_load,
        engine=d.engine,
        noise=cfg.walker.noise(),
        out=out,
      )
    )
  else:
    raise ValueError(f"demos.source: expected 'synthetic', 'walker' or 'file', got {source!r}")
  if out is not None:
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    demos.save_npz(out)
  return demos
