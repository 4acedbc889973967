"""The simulated world: the MyoLeg26 amputee / intact walker in MuJoCo and MJX.

* ``model`` builds the model; ``world`` adds the walker's sensors and start states;
* ``sensors`` reads the observed and latent channels;
* ``walker`` is the reflex walker, ``prosthesis`` what sets the ankle spring's offset;
* ``step`` is one walker's control step, the rollout config and the fall criterion, run by the
  two ``engines`` (plain MuJoCo in threads, MJX);
* ``continuation`` blends the intact walker into the amputee one for tuning;
* ``demos`` records demonstrations; ``tracked_motion`` is a joint-tracking reference motion.
"""

from mpipjax.sim.model import (
  PAPER_MUSCLE_GROUPS,
  SIDES,
  ModelConfig,
  ModelLayout,
  build_model,
  build_spec,
  initial_state,
  layout,
  save_xml,
)

__all__ = [
  "PAPER_MUSCLE_GROUPS",
  "SIDES",
  "ModelConfig",
  "ModelLayout",
  "build_model",
  "build_spec",
  "initial_state",
  "layout",
  "save_xml",
]
