"""The reflex walker's tuner: CMA-ES (evosax) in stages, each from the last good solution.

Modules:

* `mpipjax.tune.config`: ``TuneConfig`` and its cost section (standard library only, so that a
  config reader imports it without JAX or MuJoCo);
* `mpipjax.tune.cost`: the rollout cost as named terms of a rollout summary times weights.
"""

from __future__ import annotations

from mpipjax.tune.config import TuneConfig, TuneCostConfig, TuneCostWeights, parse_stage

__all__ = [
  "TuneConfig",
  "TuneCostConfig",
  "TuneCostWeights",
  "parse_stage",
]
