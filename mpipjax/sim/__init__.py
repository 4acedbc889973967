"""The simulated world: the MyoLeg26 amputee / intact walker in MuJoCo and MJX.

``model`` builds the model; ``sensors`` reads observed and latent channels; ``rollout`` runs
batched closed-loop rollouts. (``walker`` and ``demos`` live beside them.)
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
