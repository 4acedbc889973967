"""The reflex walker's tuner: CMA-ES (evosax) in stages, each from the last good solution.

    cfg = TuneConfig(start="mpipjax/data/walker_intact.json", out_dir="runs/tune",
                     stages=("intact", "cont:0.5", "amputee"))
    mpipjax.tune.run(cfg)

Modules:

* `mpipjax.tune.config`: ``TuneConfig`` and its cost section (standard library and
  `mpipjax.config_checks` only, so that a config reader imports it without JAX or MuJoCo);
* `mpipjax.tune.cost`: the rollout cost as named terms of a rollout summary times weights;
* `mpipjax.tune.stages`: the stages (which model, which search vector), the start sets;
* `mpipjax.tune.evaluate`: a generation's rollouts and their summary and cost;
* `mpipjax.tune.cmaes`: the CMA-ES loop of a stage and the staged, resumable run;
* `mpipjax.tune.bar`: a tuned walker against the issue's bars.
* `mpipjax.tune.screen`: which multipliers a set's robustness hinges on (one-at-a-time
  variants' falls on common starts, exact McNemar tests).

Importing this package imports only `mpipjax.tune.config`; ``run`` and ``run_stage`` (of
`mpipjax.tune.cmaes`) load the rest (JAX, MuJoCo, evosax) on first use.
"""

from __future__ import annotations

from mpipjax.tune.config import TuneConfig, TuneCostConfig, TuneCostWeights, parse_stage

__all__ = [
  "TuneConfig",
  "TuneCostConfig",
  "TuneCostWeights",
  "parse_stage",
  "run",
  "run_stage",
]

_LAZY = {"run": "cmaes", "run_stage": "cmaes"}


def __getattr__(name: str):
  if name in _LAZY:
    import importlib

    return getattr(importlib.import_module(f"mpipjax.tune.{_LAZY[name]}"), name)
  raise AttributeError(f"module 'mpipjax.tune' has no attribute {name!r}")
